"""mapping_node: owns the implicit map (keyframe ray database, bundle adjustment, semantic
fusion, meshes) and feeds the tracking node.

    mapping_node --ros-args --params-file params.yaml          (or python -m nis_slam_ros.mapping_node)

/nis_slam/keyframe messages are queued (at most ``keyframe_queue_size``, the oldest dropped and
counted) for a worker thread that does the mapping side of
:class:`nis_slam_core.slam.Slam`: non-keyframes' semantics go into the
:class:`~nis_slam_core.slam.FusionBuffer`; a keyframe gets their fused semantics, enters the
:class:`~nis_slam_core.mapping.Mapper` (the first one initialises the map) and triggers a
bundle-adjustment step, after which the map parameters (/nis_slam/map_update, versioned) and
the refined keyframe poses (/nis_slam/keyframe_poses) are published. Callbacks only queue,
so services and timers are answered while the worker optimises.

* /nis_slam/semantic_mesh (nis_slam_msgs/SemanticMesh) and /nis_slam/semantic_mesh_marker
  (visualization_msgs/Marker TRIANGLE_LIST), reliable + transient local, every
  ``mesh_period`` s when the map changed, and only while either has a subscriber.
* Services: ``services.save_map`` (nis_slam_msgs/SaveMap: ``map.npz`` checkpoint,
  ``mesh.ply``, ``semantic_mesh.ply``, ``keyframes.txt`` TUM into the requested directory),
  ``services.reset`` (nis_slam_msgs/Reset: drop the map; an empty KeyframePoses tells the
  tracking node to start a new one from its next frame), ``services.checkpoint``
  (std_srvs/Trigger: write a checkpoint now), ``services.render_view`` (nis_slam_msgs/RenderView,
  see below).
* Novel views (``services.render_view``, for AR clients): the latest published map version is
  rendered from the requested camera-to-world pose (map frame, OpenCV axes) and pinhole
  intrinsics (:func:`nis_slam_core.view_render.render_view`, in tiles): colour rgb8, depth
  32FC1 metres along the optical axis (0 = no surface), labels 16UC1 class ids (65535 = no
  surface). Rendering uses a private copy of the map in its own callback group, so keyframes
  keep being received and mapped meanwhile. Before the first keyframe, and for a request that
  is not a unit-quaternion pose, positive finite focal lengths and a size of 1 ..
  ``render_max_pixels`` pixels, the answer is ``success = false`` with the reason (bad
  requests are counted drops, ``bad_render_request``).
* Checkpoints: every ``checkpoint_every`` keyframes the whole mapper state (map parameters,
  Adam moments, ray database, keyframe poses, bounds; a pickle-free ``.npz``) is written
  atomically to ``checkpoint_dir/mapper_state.npz``; a mapping node started with such a
  file resumes from it (``resume``). Published map versions only grow, across resumes and
  resets, so the tracking node's "newest version wins" stays right.
"""

from __future__ import annotations

import io
import json
import os
import sys
import threading
import time
import zipfile
from collections import deque
from pathlib import Path

import numpy as np
import torch
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from nis_slam_core.config import SlamConfig, config_to_dict
from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mapping import FrameError, KeyframeInput, Mapper
from nis_slam_core.mesh import semantic_colored, write_ply
from nis_slam_core.model import ImplicitMap, MapSnapshot, save_checkpoint
from nis_slam_core.segmentation import load_label_map
from nis_slam_core.slam import FusionBuffer, Semantics2D, map_mesh, semantic_size
from nis_slam_core.view_render import ViewRenderOptions, render_view
from nis_slam_msgs.msg import KeyframePoses
from nis_slam_msgs.srv import RenderView, Reset, SaveMap

from . import conversions as cv
from .diagnostics import NodeDiagnostics  # issue 17
from .map_outputs import MapOutputs  # issue 17
from .node_config import (
    DEFAULT_LABEL_MAP,
    MappingNodeConfig,
    declare_node_config,
    map_bounds,
    node_options,
    qos_profile,
)
from .node_runtime import DropCounter, Latency, Worker, run_node, set_threads, status_message

NODE_NAME = "mapping_node"
STATE_FILE = "mapper_state.npz"
VERSION_FILE = "published_version.json"
STATE_FORMAT = "nis-slam-mapper-state/1"
#: Largest deviation of a render request's quaternion norm from 1.
QUATERNION_NORM_TOL = 1e-3


# --------------------------------------------------------------------------- mapper state files


def _atomic_write(path: Path, data: bytes) -> None:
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
    _atomic_write(Path(path), buf.getvalue())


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


# --------------------------------------------------------------------------- node


class MappingNode(Node):
    def __init__(self):
        super().__init__(NODE_NAME, **node_options())
        self.cfg, self.slam_cfg = declare_node_config(self, MappingNodeConfig)
        cfg, t = self.cfg, self.cfg.topics
        set_threads(cfg.threads)
        torch.manual_seed(self.slam_cfg.seed)
        self.class_names: list[str] | None = None
        self.class_colors: np.ndarray | None = None
        label_file = Path(cfg.label_map) if cfg.label_map else DEFAULT_LABEL_MAP
        if cfg.label_map or label_file.is_file():
            label_map = load_label_map(label_file)
            self.class_names, self.class_colors = list(label_map.names), label_map.colors
        self.started = time.monotonic()
        self.counter = DropCounter(self.get_logger())
        self.step_time = Latency()
        self.cond = threading.Condition()
        self.queue: deque = deque()
        self.busy = False
        self.lock = threading.Lock()  # the mapper and everything below
        self.mapper: Mapper | None = None
        self.fusion: FusionBuffer | None = None
        self.stamps: dict[int, int] = {}
        self.last_index = -1
        self.version_floor = 0  # a new mapper starts above every version published before
        self.published_version = -1
        self.checkpoint_version = -1
        self.resumed_from: int | None = None
        self.mesh_version = -1
        self.mesh_info: dict = {}
        self.render_time = Latency()
        self.view_source: tuple[MapSnapshot, int] | None = None  # (latest published map, classes)
        self.view_model: ImplicitMap | None = None  # the render copy: only the render service touches it
        self.view_model_version = -1
        self.bounds = map_bounds(cfg)
        self.checkpoint_dir = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
        if self.checkpoint_dir is not None:
            self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
            self.version_floor = self._read_published_version() + 1
            if cfg.resume and (self.checkpoint_dir / STATE_FILE).is_file():
                self._resume()

        self.map_pub = self.create_publisher(cv.MapUpdateMsg, t.map_update.name, qos_profile(t.map_update))
        self.poses_pub = self.create_publisher(KeyframePoses, t.keyframe_poses.name, qos_profile(t.keyframe_poses))
        self.mesh_pub = self.create_publisher(cv.SemanticMeshMsg, t.semantic_mesh.name, qos_profile(t.semantic_mesh))
        self.marker_pub = self.create_publisher(Marker, t.semantic_mesh_marker.name,
                                                qos_profile(t.semantic_mesh_marker))
        self.status_pub = self.create_publisher(String, t.status.name, qos_profile(t.status))
        self.diagnostics = NodeDiagnostics(self, cfg, NODE_NAME)  # issue 17: /diagnostics, watchdog
        self.map_outputs = MapOutputs(self, cfg, self.counter, self.lock, lambda: self.mapper,  # issue 17:
                                      self._mesh)  # occupancy grid, semantic cloud
        self.create_subscription(cv.KeyframeMsg, t.keyframe.name, self._on_keyframe, qos_profile(t.keyframe),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(SaveMap, cfg.services.save_map, self._save_map, callback_group=services)
        self.create_service(Reset, cfg.services.reset, self._reset, callback_group=services)
        self.create_service(Trigger, cfg.services.checkpoint, self._checkpoint_now, callback_group=services)
        self.create_service(RenderView, cfg.services.render_view, self._render_view,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(cfg.mesh_period, self._mesh_tick, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(cfg.status_period, self._publish_status, callback_group=MutuallyExclusiveCallbackGroup())
        self._last_log = time.monotonic()
        self.worker = Worker("mapping", self._step, self.get_logger(), self.counter)
        m, e = self.slam_cfg.mapping, self.slam_cfg.encoding
        checkpoints = f"{self.checkpoint_dir} every {cfg.checkpoint_every} keyframes" if self.checkpoint_dir else "off"
        self.get_logger().info(
            f"{m.iterations} BA iterations per keyframe ({m.first_frame_iterations} for the first), {e.kind} encoding "
            f"2^{e.log2_hashmap_size} x {e.n_levels} levels, checkpoints {checkpoints}")

    def start(self) -> None:
        if self.mapper is not None:  # resumed: tell the tracking node at once
            with self.lock:
                self._publish_map()
        self.worker.start()

    def shutdown(self) -> None:
        with self.cond:
            self.cond.notify_all()
        if not self.worker.stop(timeout=30.0):
            self.get_logger().warning("mapping step still running at shutdown")

    # ------------------------------------------------------------------ checkpoints
    def _read_published_version(self) -> int:
        path = self.checkpoint_dir / VERSION_FILE
        try:
            return int(json.loads(path.read_text())["published_version"])
        except FileNotFoundError:
            return -1
        except (ValueError, KeyError, TypeError) as exc:
            self.get_logger().warning(f"{path}: unreadable ({exc}); map versions restart")
            return -1

    def _resume(self) -> None:
        path = self.checkpoint_dir / STATE_FILE
        t0 = time.monotonic()
        try:
            mapper, stamps = load_mapper_state(path, self.slam_cfg)
        except (ValueError, KeyError, RuntimeError) as exc:
            bad = path.with_name(path.name + ".unusable")
            os.replace(path, bad)
            self.get_logger().error(f"cannot resume from {path}: {exc}; moved it to {bad}, starting a new map")
            return
        self.resumed_from = mapper.version
        self.checkpoint_version = mapper.version
        mapper.version = max(mapper.version, self.version_floor)
        self.mapper, self.stamps = mapper, stamps
        self.fusion = FusionBuffer(mapper.camera, self.slam_cfg.semantic)
        self.last_index = mapper.frame_indices[-1]
        self.get_logger().info(
            f"resumed from {path} in {time.monotonic() - t0:.2f} s: {len(mapper.frame_indices)} keyframes (last frame "
            f"{self.last_index}), checkpoint map v{self.resumed_from}, publishing as v{mapper.version}")

    def _write_checkpoint(self) -> None:
        """Mapper state to checkpoint_dir (lock held)."""
        t0 = time.monotonic()
        save_mapper_state(self.checkpoint_dir / STATE_FILE, self.mapper, self.stamps)
        self.checkpoint_version = self.mapper.version
        self.get_logger().info(f"checkpoint: map v{self.mapper.version}, {len(self.mapper.frame_indices)} keyframes "
                               f"in {time.monotonic() - t0:.2f} s")

    # ------------------------------------------------------------------ keyframes
    def _on_keyframe(self, msg) -> None:
        self.counter.count("received")
        with self.cond:
            if len(self.queue) >= self.cfg.keyframe_queue_size:
                old = self.queue.popleft()
                self.counter.drop("queue_overflow", f"mapping slower than the keyframes: {len(self.queue) + 1} queued, "
                                  f"frame {old.frame_index} dropped")
            self.queue.append(msg)
            self.cond.notify()

    def _step(self) -> None:
        with self.cond:
            if not self.queue:
                self.busy = False
                self.cond.wait(0.1)
                return
            msg = self.queue.popleft()
            self.busy = True
        with self.lock:
            self._process(msg)

    def _process(self, msg) -> None:
        try:
            kf = cv.msg_to_keyframe(msg)
        except cv.ConversionError as exc:
            self.counter.drop("bad_keyframe", f"frame {msg.frame_index}: {exc}")
            return
        if kf.index <= self.last_index:
            self.counter.drop("stale_keyframe", f"frame {kf.index} is not newer than frame {self.last_index} (already "
                              "mapped before a restart, or out of order)")
            return
        sem = None
        if kf.labels is not None:
            probs = kf.probabilities
            if probs is None:
                probs = Semantics2D.from_labels(kf.labels, kf.num_classes).probs
            sem = Semantics2D(probs, kf.confidence)
        if not kf.is_keyframe:
            self._add_semantic_frame(kf, sem)
            return
        n_classes = kf.num_classes or self.slam_cfg.semantic.n_classes
        if self.mapper is None:
            self.mapper = Mapper(self.slam_cfg, kf.intrinsics, n_classes, self.bounds)
            self.mapper.version = self.version_floor
            self.fusion = FusionBuffer(kf.intrinsics, self.slam_cfg.semantic)
            self.get_logger().info(f"new map from frame {kf.index}: camera {kf.intrinsics.width}x"
                                   f"{kf.intrinsics.height}, {n_classes} classes")
        elif kf.intrinsics != self.mapper.camera or n_classes != self.mapper.n_classes:
            self.counter.drop("camera_changed", f"frame {kf.index}: camera {kf.intrinsics} / {n_classes} classes, the "
                              f"map has {self.mapper.camera} / {self.mapper.n_classes}")
            return
        fused = None if sem is None else self.fusion.fuse(kf.pose, kf.depth, sem)
        first = self.mapper.model is None
        t0 = time.monotonic()
        try:
            self.mapper.add_keyframe(KeyframeInput(kf.index, kf.color, kf.depth, kf.pose,
                                                   None if sem is None else sem.probs, fused))
        except FrameError as exc:
            self.counter.drop("bad_keyframe", str(exc))
            if first:
                self.mapper = None
            return
        terms = None if first else self.mapper.optimize()
        seconds = time.monotonic() - t0
        self.step_time.add(seconds)
        self.fusion.clear()
        self.stamps[kf.index] = kf.stamp_ns
        self.last_index = kf.index
        self.counter.count("keyframes_mapped")
        n = len(self.mapper.frame_indices)
        if self.checkpoint_dir is not None and (first or n % self.cfg.checkpoint_every == 0):
            self._write_checkpoint()
        self._publish_map()
        loss = f", loss {float(terms.total.detach()):.4f}" if terms is not None else ""
        self.get_logger().info(
            f"keyframe {n} (frame {kf.index}{', fused' if fused is not None else ''}) mapped in {seconds:.2f} s{loss}: "
            f"map v{self.mapper.version}, {len(self.queue)} queued")

    def _add_semantic_frame(self, kf: cv.KeyframeData, sem: Semantics2D | None) -> None:
        if self.mapper is None:
            self.counter.drop("no_map_yet", f"semantic frame {kf.index} arrived before the first keyframe")
            return
        if sem is None:
            self.counter.drop("no_semantics", f"non-keyframe {kf.index} carries no semantics")
            return
        expected = semantic_size(self.mapper.camera, self.slam_cfg.semantic.downsample)
        if sem.probs.shape[1::-1] != expected or sem.probs.shape[2] != self.mapper.n_classes:
            self.counter.drop("semantic_size_mismatch", f"non-keyframe {kf.index}: semantics {sem.probs.shape}, the "
                              f"map keeps {expected} with {self.mapper.n_classes} classes")
            return
        self.fusion.add(kf.pose, kf.depth, sem)
        self.last_index = kf.index
        self.counter.count("semantic_frames")

    def _publish_map(self) -> None:
        """Map parameters and keyframe poses of the current version (lock held). The version
        is recorded on disk first, so a restarted node never publishes a smaller one."""
        m = self.mapper
        if self.checkpoint_dir is not None:
            _atomic_write(self.checkpoint_dir / VERSION_FILE,
                          json.dumps({"published_version": m.version}).encode())
        stamp = self.get_clock().now().nanoseconds
        snap = m.snapshot()
        self.view_source = (snap, m.n_classes)
        self.map_pub.publish(cv.snapshot_to_map_update(snap, self.slam_cfg.encoding.kind, stamp))
        poses = KeyframePoses(header=cv.make_header(stamp, cv.MAP_FRAME), map_version=m.version,
                              frame_indices=[int(i) for i in m.frame_indices],
                              poses=[cv.matrix_to_pose(p) for p in m.keyframe_poses()])
        self.poses_pub.publish(poses)
        self.published_version = m.version

    # ------------------------------------------------------------------ meshes
    def _mesh(self):
        """The map's semantic mesh (lock held); class names/colours when they fit the map."""
        voxel = self.cfg.mesh_voxel_size or None
        fits = self.class_names is not None and len(self.class_names) == self.mapper.n_classes
        if self.class_names is not None and not fits and not self.counter.events.get("label_map_mismatch"):
            self.counter.note("label_map_mismatch", f"label map has {len(self.class_names)} classes, the map "
                              f"{self.mapper.n_classes}: meshes carry class ids only")
        return map_mesh(self.mapper, self.class_names if fits else None, voxel, self.class_colors if fits else None)

    def _mesh_tick(self) -> None:
        want_mesh = self.mesh_pub.get_subscription_count() > 0
        want_marker = self.marker_pub.get_subscription_count() > 0
        if not (want_mesh or want_marker):
            return
        with self.lock:
            if self.mapper is None or self.mapper.model is None or self.mapper.version == self.mesh_version:
                return
            t0 = time.monotonic()
            mesh, version = self._mesh(), self.mapper.version
        stamp = self.get_clock().now().nanoseconds
        if want_mesh:
            self.mesh_pub.publish(cv.semantic_mesh_to_msg(mesh, version, stamp))
        if want_marker:
            self.marker_pub.publish(cv.semantic_mesh_to_marker_cdr(mesh, self.cfg.marker_color_by, stamp))
        self.mesh_version = version
        self.mesh_info = {"version": version, "vertices": mesh.num_vertices, "faces": mesh.num_faces,
                          "seconds": round(time.monotonic() - t0, 3)}
        self.counter.count("meshes")
        self.get_logger().info(f"semantic mesh of map v{version}: {mesh.num_vertices} vertices, {mesh.num_faces} "
                               f"faces in {self.mesh_info['seconds']:.2f} s")

    # ------------------------------------------------------------------ services
    def _save_map(self, request, response):
        out = Path(request.path)
        try:
            out.mkdir(parents=True, exist_ok=True)
            with self.lock:
                m = self.mapper
                if m is None or m.model is None:
                    response.success, response.message = False, "no map yet: no keyframe was mapped"
                    return response
                cam = m.camera
                save_checkpoint(out / "map.npz", m.model, m.version, extra={
                    "classes": self.class_names or [], "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy, cam.width,
                                                                      cam.height],
                    "frame_indices": [int(i) for i in m.frame_indices]})
                mesh = self._mesh()
                stamps = np.array([self.stamps.get(i, 0) for i in m.frame_indices], np.float64) / 1e9
                write_tum_trajectory(out / "keyframes.txt", Trajectory(stamps, m.keyframe_poses()))
                version, n = m.version, len(m.frame_indices)
            write_ply(out / "mesh.ply", mesh)
            write_ply(out / "semantic_mesh.ply", semantic_colored(mesh))
            response.success = True
            response.message = (f"map v{version} ({n} keyframes) and a mesh of {mesh.num_vertices} vertices, "
                                f"{mesh.num_faces} faces written to {out}")
        except (OSError, ValueError, RuntimeError) as exc:
            response.success, response.message = False, f"could not save to {out}: {exc}"
        self.get_logger().info(response.message)
        return response

    def _reset(self, request, response):
        with self.cond:
            dropped = len(self.queue)
            self.queue.clear()
        with self.lock:
            last = max(self.published_version, self.version_floor - 1)
            self.mapper, self.fusion = None, None
            self.view_source = None
            self.stamps.clear()
            self.version_floor = last + 2
            self.mesh_version = -1
            if self.checkpoint_dir is not None:
                (self.checkpoint_dir / STATE_FILE).unlink(missing_ok=True)
                _atomic_write(self.checkpoint_dir / VERSION_FILE,
                              json.dumps({"published_version": last + 1}).encode())
            header = cv.make_header(self.get_clock().now().nanoseconds, cv.MAP_FRAME)
            self.poses_pub.publish(KeyframePoses(header=header, map_version=last + 1))
            self.published_version = last + 1
        if dropped:
            self.counter.drop("reset", f"{dropped} queued keyframes of the old map", dropped)
        self.counter.count("resets")
        response.success = True
        response.message = f"map dropped (versions up to v{last + 1}); the next keyframe starts a new one"
        self.get_logger().info(response.message)
        return response

    def _checkpoint_now(self, request, response):
        if self.checkpoint_dir is None:
            response.success, response.message = False, "checkpoint_dir is not set"
            return response
        with self.lock:
            if self.mapper is None or self.mapper.model is None:
                response.success, response.message = False, "no map yet"
                return response
            try:
                self._write_checkpoint()
                response.success = True
                response.message = f"map v{self.mapper.version} written to {self.checkpoint_dir / STATE_FILE}"
            except OSError as exc:
                response.success, response.message = False, f"checkpoint failed: {exc}"
        return response

    def _render_view(self, request, response):
        self.counter.count("render_requests")
        try:
            pose, cam = self._render_request(request)
        except ValueError as exc:
            response.success, response.message = False, f"bad render request: {exc}"
            self.counter.drop("bad_render_request", response.message)
            return response
        t0 = time.monotonic()
        try:
            model = self._view_model()
            if model is None:
                response.success, response.message = False, "no map yet: no keyframe was mapped"
                return response
            view = render_view(model, pose, cam, ViewRenderOptions(ignore_label=cv.MSG_UNKNOWN_LABEL))
        except (ValueError, RuntimeError, MemoryError) as exc:
            response.success, response.message = False, f"rendering failed: {type(exc).__name__}: {exc}"
            self.counter.drop("render_failed", response.message)
            return response
        seconds = time.monotonic() - t0
        self.render_time.add(seconds)
        stamp = self.get_clock().now().nanoseconds
        color = np.clip(np.round(view.color * 255.0), 0, 255).astype(np.uint8)
        response.color = cv.rgb_to_image(color, stamp, cv.MAP_FRAME)
        response.depth = cv.depth_to_image(view.depth, stamp, cv.MAP_FRAME)
        response.labels = cv.labels_to_image(view.labels, stamp, cv.MAP_FRAME)
        response.success = True
        response.message = (f"{cam.width}x{cam.height} view of map v{self.view_model_version} rendered in "
                            f"{seconds:.2f} s, {100.0 * view.hit.mean():.1f} % of the pixels on a surface")
        self.counter.count("views_rendered")
        self.get_logger().info(response.message)
        return response

    def _render_request(self, request) -> tuple[np.ndarray, Intrinsics]:
        """([4,4] camera-to-world, Intrinsics) of a RenderView request; ValueError naming what
        is wrong."""
        q = request.pose.orientation
        norm = float(np.linalg.norm([q.x, q.y, q.z, q.w]))
        if not abs(norm - 1.0) <= QUATERNION_NORM_TOL:
            raise ValueError(f"pose orientation must be a unit quaternion, got norm {norm:.6g}")
        pose = cv.pose_to_matrix(request.pose)  # ConversionError (a ValueError) for a non-finite position
        try:
            cam = Intrinsics(request.fx, request.fy, request.cx, request.cy, request.width, request.height)
        except ValueError as exc:
            raise ValueError(f"intrinsics: {exc}") from None
        if cam.width * cam.height > self.cfg.render_max_pixels:
            raise ValueError(f"{cam.width}x{cam.height} pixels exceed render_max_pixels "
                             f"{self.cfg.render_max_pixels}")
        return pose, cam

    def _view_model(self) -> ImplicitMap | None:
        """The render copy loaded with the latest published map (None before the first
        keyframe); a new copy is built when the map's layout changes (e.g. a new map box after
        a reset)."""
        source = self.view_source
        if source is None:
            return None
        snap, n_classes = source
        model = self.view_model
        if model is None or not model.layout_matches(snap):
            model = ImplicitMap(self.slam_cfg, snap.bounds, n_classes)
            model.requires_grad_(False)
            model.eval()
            self.view_model, self.view_model_version = model, -1
        if self.view_model_version != snap.version:
            model.load_snapshot(snap)
            self.view_model_version = snap.version
        return model

    # ------------------------------------------------------------------ status
    def _publish_status(self) -> None:
        with self.cond:
            queued, busy = len(self.queue), self.busy
        m = self.mapper
        counts = self.counter.snapshot()
        fields = counts | {
            "queued": queued, "idle": not (busy or queued), "map_version": self.published_version,
            "keyframes": len(m.frame_indices) if m is not None else 0, "last_index": self.last_index,
            "resumed_from": self.resumed_from, "checkpoint_version": self.checkpoint_version,
            "mesh": self.mesh_info, "mapping_step": self.step_time.report(), "render": self.render_time.report(),
            "connected": self.map_pub.get_subscription_count() > 0,
        }
        fields |= self.map_outputs.status()  # issue 17
        self.status_pub.publish(status_message(NODE_NAME, self.started, fields))
        self.diagnostics.update(fields)  # issue 17
        now = time.monotonic()
        if now - self._last_log >= self.cfg.log_period:
            self._last_log = now
            e = counts["events"]
            self.get_logger().info(
                f"{e.get('keyframes_mapped', 0)} keyframes mapped of {e.get('received', 0)} messages, {queued} queued, "
                f"map v{self.published_version}, drops {counts['drops']}, step {self.step_time.report()}")


def main(argv: list[str] | None = None) -> int:
    # four executor threads: a long render, a mesh and a save can run while keyframes arrive
    return run_node(MappingNode, argv, executor_threads=4)


if __name__ == "__main__":
    sys.exit(main())
