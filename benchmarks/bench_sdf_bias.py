"""Bias of the learnt SDF at observed surface points, after mapping with ground-truth poses.

Maps the first frames of a sequence (a project synthetic room by default, generated into the
work folder or reused; or ``--sequence PATH`` with ground-truth poses) with the GT poses, as
the SLAM loop does (a keyframe and one mapping step every ``mapping.keyframe_every`` frames;
no pose refinement unless ``--optimize-poses``), then evaluates the map's signed distance
(metres) at the back-projected depth pixels of every frame up to the last keyframe (at GT
poses). On exact depth the true value there is 0, so the mean / median is the offset the SDF
tracker (``tracking.method: sdf``) aligns to. Figures are binned by depth and by the cosine of
the incidence angle (from the depth map's normals); points with |sdf| >= 0.99 truncation
(unmapped space) are counted, not averaged. ``online`` is the same for the frames after each
keyframe, evaluated against the map as it was right after that keyframe's mapping step (the
map the tracker sees for them).

The default mapping budget is ``bench_tracking.py``'s "small" one, so the figures describe
the map that benchmark's SDF tracker sees. Last line: one JSON object (SDF values in metres).

    .venv/bin/python benchmarks/bench_sdf_bias.py                       # ~1-2 min, 1 thread
    .venv/bin/python benchmarks/bench_sdf_bias.py --set loss.free_space=0
    .venv/bin/python benchmarks/bench_sdf_bias.py --sequence ../shared/data/tum_fr2_desk_first50/rgbd_dataset_freiburg2_desk --frames 30
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from nis_slam_core.config import SlamConfig, apply_overrides, config_from_dict, load_config  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.frames import sanitize_depth  # noqa: E402
from nis_slam_core.geometry import Intrinsics  # noqa: E402
from nis_slam_core.mapping import KeyframeInput, Mapper  # noqa: E402
from nis_slam_core.synthetic import generate_scene  # noqa: E402
from results_file import record_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BUDGETS = {  # as benchmarks/bench_tracking.py
    "paper": {},
    "small": {"mapping": {"first_frame_iterations": 100, "iterations": 15, "rays": 1024}},
}
DEPTH_BINS = (0.0, 1.0, 1.5, 2.0, 3.0, 5.0, 100.0)
COS_BINS = (0.0, 0.25, 0.5, 0.75, 1.0001)


def surface_points(depth: np.ndarray, cam: Intrinsics, pose: np.ndarray, stride: int):
    """Back-projected valid pixels on a ``stride`` grid: (world points [N,3], depth [N],
    |cos| of the incidence angle [N] or NaN where the depth map has no clean normal)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pc = np.stack([(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, depth], axis=-1)
    cos = np.full((h, w), np.nan)
    du = pc[1:-1, 2:] - pc[1:-1, :-2]
    dv = pc[2:, 1:-1] - pc[:-2, 1:-1]
    n = np.cross(du, dv)
    d0 = depth[1:-1, 1:-1]
    nb = np.stack([depth[1:-1, 2:], depth[1:-1, :-2], depth[2:, 1:-1], depth[:-2, 1:-1]])
    clean = (d0 > 0) & np.all(nb > 0, axis=0) & np.all(np.abs(nb - d0) < 0.05 * d0 + 0.01, axis=0)
    ray = pc[1:-1, 1:-1] / np.linalg.norm(pc[1:-1, 1:-1], axis=-1, keepdims=True).clip(1e-9)
    c = np.abs((n * ray).sum(-1)) / np.linalg.norm(n, axis=-1).clip(1e-12)
    cos[1:-1, 1:-1] = np.where(clean, c, np.nan)
    sel = np.zeros((h, w), bool)
    sel[stride // 2::stride, stride // 2::stride] = True
    sel &= depth > 0
    pts = pc[sel] @ pose[:3, :3].T + pose[:3, 3]
    return pts, depth[sel], cos[sel]


def bin_stats(values: np.ndarray, key: np.ndarray, edges, ok: np.ndarray) -> list[dict]:
    """Per bin [lo, hi) of ``key``: count, mean / median SDF (metres) of the mapped points."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inb = (key >= lo) & (key < hi)
        sel = inb & ok
        row = {"lo": lo, "hi": round(min(hi, 1.0) if edges is COS_BINS else hi, 2), "n": int(sel.sum()),
               "unmapped": int((inb & ~ok).sum())}
        if sel.any():
            row.update(mean_m=round(float(values[sel].mean()), 5), median_m=round(float(np.median(values[sel])), 5))
        rows.append(row)
    return rows


def summary(sdf_m: np.ndarray, depth: np.ndarray, cos: np.ndarray, trunc: float) -> dict:
    ok = np.abs(sdf_m) < 0.99 * trunc
    out = {"points": int(ok.sum()), "unmapped": int((~ok).sum())}
    if ok.any():
        out.update(mean_m=round(float(sdf_m[ok].mean()), 5), median_m=round(float(np.median(sdf_m[ok])), 5),
                   mean_abs_m=round(float(np.abs(sdf_m[ok]).mean()), 5))
    out["by_depth"] = bin_stats(sdf_m, depth, DEPTH_BINS, ok)
    has_cos = np.isfinite(cos)
    out["by_cos"] = bin_stats(sdf_m, np.where(has_cos, cos, -1.0), COS_BINS, ok & has_cos)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30, help="frames mapped and evaluated")
    p.add_argument("--size", default="320x240", help="synthetic scene image size WxH")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    p.add_argument("--scene-frames", type=int, default=150, help="frames of the generated synthetic scene")
    p.add_argument("--sequence", default=None, help="a dataset folder with GT poses instead of the synthetic room")
    p.add_argument("--config", default=None, help="YAML config (default: configs/<dataset kind>.yaml)")
    p.add_argument("--mapping-budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. loss.free_space=0")
    p.add_argument("--map-seed", type=int, default=None, help="the mapper's seed (config 'seed'; rays drawn)")
    p.add_argument("--optimize-poses", action="store_true",
                   help="let bundle adjustment refine the keyframe poses (as SLAM does); still evaluated at GT")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--stride", type=int, default=4, help="evaluate every stride-th pixel in u and v")
    p.add_argument("--work", default=str(ROOT / "out" / "bench_sdf_bias"))
    args = p.parse_args()
    if args.sequence:
        seq = open_sequence(args.sequence)
    else:
        width, height = (int(v) for v in args.size.lower().split("x"))
        scene = Path(args.work) / f"scene_s{args.seed}_{args.scene_frames}_{width}x{height}"
        if not (scene / "scene.yaml").is_file():
            generate_scene(scene, seed=args.seed, n_frames=args.scene_frames, width=width, height=height, overwrite=True)
        seq = open_sequence(scene, kind="synthetic")
    cfg = SlamConfig()
    cfg_path = Path(args.config) if args.config else ROOT / "configs" / f"{seq.kind}.yaml"
    if cfg_path.is_file():
        cfg = load_config(cfg_path, cfg)
    cfg = config_from_dict(BUDGETS[args.mapping_budget], cfg)
    cfg = apply_overrides(cfg, args.set)
    cfg.mapping.optimize_poses = args.optimize_poses
    if args.map_seed is not None:
        cfg.seed = args.map_seed
    cfg.threads = args.threads
    torch.set_num_threads(args.threads)
    torch.manual_seed(cfg.seed)

    n = min(args.frames, len(seq))
    frames = [i for i in range(n) if seq.poses_gt[i] is not None]
    every = cfg.mapping.keyframe_every
    keyframes = frames[::every]
    room = getattr(seq, "room_bounds", None)
    bounds = None if room is None else np.stack([room[0] - 0.5, room[1] + 0.5])
    mapper = Mapper(cfg, seq.intrinsics, cfg.semantic.n_classes, bounds=bounds)
    trunc = cfg.model.truncation

    def evaluate(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(SDF m, depth m, |cos|) at frame i's depth points, GT pose, the current map."""
        depth = sanitize_depth(seq[i].depth, cfg.render.far)
        pts, d, cos = surface_points(depth, seq.intrinsics, np.asarray(seq.poses_gt[i], np.float64), args.stride)
        with torch.no_grad():
            sdf = torch.cat([mapper.model.sdf(c) for c in torch.from_numpy(pts.astype(np.float32)).split(65536)])
        return sdf.numpy().astype(np.float64) * trunc, d, cos

    online = []  # the frames after each keyframe against the map the tracker would see then
    map_s = 0.0
    for j, i in enumerate(keyframes):
        f = seq[i]
        t0 = time.perf_counter()
        mapper.add_keyframe(KeyframeInput(i, f.color, f.depth, np.asarray(seq.poses_gt[i], np.float64)))
        mapper.optimize()
        map_s += time.perf_counter() - t0
        following = keyframes[j + 1] if j + 1 < len(keyframes) else i + every
        online += [evaluate(k) for k in frames if i < k < following]
    drift_t, drift_r = [], []  # bundle adjustment's departure from the GT poses it was given
    for i, est in zip(keyframes, mapper.keyframe_poses()):
        rel = np.linalg.inv(np.asarray(seq.poses_gt[i], np.float64)) @ est
        drift_t.append(float(np.linalg.norm(rel[:3, 3])))
        drift_r.append(float(np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))))

    groups: dict[str, list] = {"keyframes": [], "other_frames": []}
    evaluated = [i for i in frames if i <= keyframes[-1]]
    for i in evaluated:
        groups["keyframes" if i in keyframes else "other_frames"].append(evaluate(i))
    result: dict = {"sequence": seq.name if hasattr(seq, "name") else str(args.sequence), "frames": len(evaluated),
                    "keyframes": len(keyframes), "config": cfg_path.name, "mapping_budget": args.mapping_budget,
                    "set": args.set, "truncation_m": trunc}
    all_parts = [x for g in groups.values() for x in g]
    result["all"] = summary(*(np.concatenate([x[k] for x in all_parts]) for k in range(3)), trunc)
    for name, parts in [*groups.items(), ("online", online)]:
        if parts:
            result[name] = summary(*(np.concatenate([x[k] for x in parts]) for k in range(3)), trunc)
    result.update(optimize_poses=args.optimize_poses, keyframe_drift_mean_m=round(float(np.mean(drift_t)), 5),
                  keyframe_drift_max_m=round(float(np.max(drift_t)), 5),
                  keyframe_drift_max_deg=round(float(np.max(drift_r)), 4), mapping_s=round(map_s, 1), threads=args.threads, load_average_1min=round(os.getloadavg()[0], 2))

    def mm(row: dict, key: str) -> str:
        return f"{1e3 * row[key]:+8.2f}" if key in row else f"{'-':>8}"

    a = result["all"]
    print(f"SDF at observed depth points, mm (all {a['points']} mapped points, {a['unmapped']} unmapped): "
          f"mean {mm(a, 'mean_m')}  median {mm(a, 'median_m')}  mean|.| {mm(a, 'mean_abs_m')}")
    print(f"keyframe poses after mapping vs GT: mean {1e3 * result['keyframe_drift_mean_m']:.2f} mm, "
          f"max {1e3 * result['keyframe_drift_max_m']:.2f} mm / {result['keyframe_drift_max_deg']:.3f} deg")
    if "online" in result:
        o = result["online"]
        print(f"online (each keyframe's following frames, map as tracked then): mean {mm(o, 'mean_m')}  "
              f"median {mm(o, 'median_m')}  mean|.| {mm(o, 'mean_abs_m')}  ({o['unmapped']} unmapped)")
    for title, rows in (("depth m", a["by_depth"]), ("|cos|", a["by_cos"])):
        print(f"{title:>12} {'n':>8} {'mean':>8} {'median':>8}")
        for row in rows:
            print(f"{row['lo']:>5.2f}-{row['hi']:<6.2f} {row['n']:>8} {mm(row, 'mean_m')} {mm(row, 'median_m')}")
    print(json.dumps(result))
    record_result("sdf_bias", result, p, args, lab=["mapping budget below the shipped configs'"] if BUDGETS[args.mapping_budget] else [])


if __name__ == "__main__":
    main()
