"""Mapper state files: everything a mapper needs to continue mapping (map parameters, Adam
moments, ray database, keyframe poses, bounds) as one pickle-free ``.npz`` (arrays and a JSON
header), written atomically. The mapping node checkpoints with it and resumes from it."""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from .config import SlamConfig, config_to_dict
from .geometry import Intrinsics
from .mapping import KeyframeInput, Mapper
from .model import MapSnapshot

STATE_FORMAT = "nis-slam-mapper-state/1"
STATE_FILE = "mapper_state.npz"  # its name in a map folder and a checkpoint folder


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` through a temporary file and a rename (never half written)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _cat(parts: list[torch.Tensor | None], *tail: int) -> np.ndarray:
    """The present parts concatenated (float32), or an empty [0, *tail] array."""
    present = [p.numpy() for p in parts if p is not None]
    return np.concatenate(present).astype(np.float32) if present else np.zeros((0, *tail), np.float32)


def save_mapper_state(path: str | Path, mapper: Mapper, stamps: dict[int, int]) -> None:
    """Write everything :func:`load_mapper_state` needs to continue mapping, as one
    pickle-free ``.npz`` (arrays + a JSON header), replacing ``path`` atomically."""
    model, db = mapper.model, mapper.db
    if model is None:
        raise RuntimeError("no map to save yet")
    snap = model.snapshot(mapper.version)
    c = mapper.n_classes
    arrays: dict[str, np.ndarray] = {
        "model_data": snap.data, "bounds": snap.bounds,
        "db_len": np.array([len(u) for u in db.u], np.int64),
        "db_u": torch.cat(db.u).numpy(), "db_v": torch.cat(db.v).numpy(),
        "db_color": torch.cat(db.color).numpy(), "db_depth": torch.cat(db.depth).numpy(),
        "db_has_sem": np.array([s is not None for s in db.sem]), "db_sem": _cat(db.sem, c),
        "db_has_fused": np.array([f is not None for f in db.fused]), "db_fused": _cat(db.fused, c),
        "db_has_scale": np.array([k is not None for k in db.scale]),
        "db_scale": _cat(db.scale),
        "poses0": torch.stack(mapper.poses0).numpy(), "pose_delta": mapper.pose_delta.numpy(),
        "observed_min": mapper.observed_min, "observed_max": mapper.observed_max,
    }
    last = mapper.last_keyframe
    arrays |= {"last_color": last.color, "last_depth": last.depth, "last_pose": np.asarray(last.pose)}
    for name in ("sem_prob", "sem_fused"):
        if getattr(last, name) is not None:
            arrays["last_" + name] = getattr(last, name)
    steps = []
    for i, p in enumerate(mapper.optimizer.param_groups[0]["params"]):
        st = mapper.optimizer.state.get(p)
        steps.append(None if not st else float(st["step"]))
        if st:
            arrays[f"adam_{i}_exp_avg"] = st["exp_avg"].cpu().numpy()
            arrays[f"adam_{i}_exp_avg_sq"] = st["exp_avg_sq"].cpu().numpy()
    cam = mapper.camera
    meta = {
        "format": STATE_FORMAT, "version": mapper.version, "names": snap.names,
        "shapes": [list(s) for s in snap.shapes], "n_classes": c, "config": config_to_dict(mapper.cfg),
        "camera": [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height],
        "frame_indices": [int(i) for i in mapper.frame_indices],
        "stamps": [int(stamps.get(i, 0)) for i in mapper.frame_indices],
        "last_index": int(last.index), "adam_steps": steps,
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(Path(path), buf.getvalue())


def load_mapper_state(path: str | Path, cfg: SlamConfig) -> tuple[Mapper, dict[int, int]]:
    """(mapper, frame index -> stamp ns) from :func:`save_mapper_state`'s file (never
    unpickles). ``cfg`` must give the same map layout (ValueError otherwise)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        meta = json.loads(a.pop("meta").tobytes().decode())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a mapper state file ({exc})") from exc
    if meta.get("format") != STATE_FORMAT:
        raise ValueError(f"{path}: unknown format {meta.get('format')!r}")
    camera = Intrinsics(*meta["camera"][:4], int(meta["camera"][4]), int(meta["camera"][5]))
    n_classes = int(meta["n_classes"])
    mapper = Mapper(cfg, camera, n_classes, a["bounds"])
    mapper.create_model(a["poses0"][0])
    mapper.model.load_snapshot(MapSnapshot(meta["version"], meta["names"], [tuple(s) for s in meta["shapes"]],
                                           a["model_data"].astype(np.float32), a["bounds"]))
    params = mapper.optimizer.param_groups[0]["params"]
    if len(params) != len(meta["adam_steps"]):
        raise ValueError(f"{path}: optimiser state for {len(meta['adam_steps'])} tensors, the map has {len(params)}")
    for i, (p, step) in enumerate(zip(params, meta["adam_steps"])):
        if step is not None:
            m, v = torch.from_numpy(a[f"adam_{i}_exp_avg"]), torch.from_numpy(a[f"adam_{i}_exp_avg_sq"])
            if m.shape != p.shape or v.shape != p.shape:
                raise ValueError(f"{path}: optimiser state {i} has shape {tuple(m.shape)}, parameter {tuple(p.shape)}")
            mapper.optimizer.state[p] = {"step": torch.tensor(float(step), device=p.device), "exp_avg": m.to(p.device),
                                         "exp_avg_sq": v.to(p.device)}
    ends = np.cumsum(a["db_len"])
    starts = ends - a["db_len"]
    sem_rows = np.concatenate([[0], np.cumsum(np.where(a["db_has_sem"], a["db_len"], 0))])
    fused_rows = np.concatenate([[0], np.cumsum(np.where(a["db_has_fused"], a["db_len"], 0))])
    has_scale = a.get("db_has_scale", np.zeros(len(a["db_len"]), bool))  # absent: a state from before loss.sdf_distance
    scale_rows = np.concatenate([[0], np.cumsum(np.where(has_scale, a["db_len"], 0))])
    for k, (s, e) in enumerate(zip(starts, ends)):
        sem = torch.from_numpy(a["db_sem"][sem_rows[k]:sem_rows[k + 1]]) if a["db_has_sem"][k] else None
        fused = torch.from_numpy(a["db_fused"][fused_rows[k]:fused_rows[k + 1]]) if a["db_has_fused"][k] else None
        scale = torch.from_numpy(a["db_scale"][scale_rows[k]:scale_rows[k + 1]]) if has_scale[k] else None
        mapper.db.add(*(torch.from_numpy(a[n][s:e]) for n in ("db_u", "db_v", "db_color", "db_depth")), sem, fused,
                      scale)
    mapper.frame_indices = [int(i) for i in meta["frame_indices"]]
    mapper.poses0 = [torch.from_numpy(p).float() for p in a["poses0"]]
    mapper.pose_delta = torch.from_numpy(a["pose_delta"]).float()
    mapper.version = int(meta["version"])
    mapper.observed_min, mapper.observed_max = a["observed_min"], a["observed_max"]
    mapper.last_keyframe = KeyframeInput(int(meta["last_index"]), a["last_color"], a["last_depth"], a["last_pose"],
                                         a.get("last_sem_prob"), a.get("last_sem_fused"))
    if len(mapper.frame_indices) != len(mapper.poses0) or len(mapper.db.u) != len(mapper.poses0):
        raise ValueError(f"{path}: inconsistent keyframe counts")
    return mapper, dict(zip(mapper.frame_indices, (int(s) for s in meta["stamps"])))
