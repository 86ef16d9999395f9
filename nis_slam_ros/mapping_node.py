"""mapping_node: owns the implicit map (keyframe ray database, bundle adjustment, semantic
fusion, meshes) and feeds the tracking node.

    mapping_node --ros-args --params-file params.yaml          (or python -m nis_slam_ros.mapping_node)

/nis_slam/keyframe messages are queued
(:class:`~nis_slam_core.keyframe_first_queue.KeyframeFirstQueue`: at most
``keyframe_queue_size``, a full queue drops the oldest fusion view first, and keyframes alone
may fill ``keyframe_queue_size`` + ``slam.live.max_deferred_keyframes``; drops counted) for a
worker thread that does the mapping side of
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
  ``mapper_state.npz``, ``mesh.ply``, ``semantic_mesh.ply``, ``keyframes.txt`` TUM into the
  requested directory), ``services.load_map`` (nis_slam_msgs/LoadMap: drop the map and go on
  from a folder save_map wrote; the parameter ``load_map`` does so at start-up),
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

import json
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from nis_slam_core.backend import Keyframe, MappingBackEnd, MappingDrop, StepReport, View
from nis_slam_core.config import ConfigError
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.keyframe_first_queue import KeyframeFirstQueue
from nis_slam_core.map_folder import MAP_FILES, MESH_FILES, write_map_files, write_mesh_files
from nis_slam_core.mapper_state import STATE_FILE, atomic_write, load_mapper_state, save_mapper_state
from nis_slam_core.mapping import Mapper
from nis_slam_core.model import ImplicitMap, MapSnapshot
from nis_slam_core.segmentation import load_label_map
from nis_slam_core.semantics2d import Semantics2D
from nis_slam_core.slam import map_mesh
from nis_slam_core.view_render import ViewRenderOptions, render_view
from nis_slam_msgs.msg import KeyframePoses
from nis_slam_msgs.srv import LoadMap, RenderView, Reset, SaveMap

from . import conversions as cv
from .map_outputs import MapOutputs
from .node_config import (
    DEFAULT_LABEL_MAP,
    MappingNodeConfig,
    declare_node_config,
    map_bounds,
    node_options,
    qos_profile,
)
from .node_runtime import DropCounter, Latency, StatusReporter, Worker, lower_priority, run_node, set_threads

NODE_NAME = "mapping_node"
VERSION_FILE = "published_version.json"
#: Largest deviation of a render request's quaternion norm from 1.
QUATERNION_NORM_TOL = 1e-3


# --------------------------------------------------------------------------- mapper state files


# --------------------------------------------------------------------------- node


class MappingNode(Node):
    def __init__(self):
        super().__init__(NODE_NAME, **node_options())
        self.cfg, self.slam_cfg = declare_node_config(self, MappingNodeConfig)
        lower_priority(self.cfg.nice, self.get_logger())
        cfg, t = self.cfg, self.cfg.topics
        set_threads(cfg.threads)
        torch.manual_seed(self.slam_cfg.seed)
        self.class_names: list[str] | None = None
        self.class_colors: np.ndarray | None = None
        label_file = Path(cfg.label_map) if cfg.label_map else DEFAULT_LABEL_MAP
        if cfg.label_map or label_file.is_file():
            label_map = load_label_map(label_file)
            self.class_names, self.class_colors = list(label_map.names), label_map.colors
        self.counter = DropCounter(self.get_logger())
        self.step_time = Latency()
        self.cond = threading.Condition()
        self.queue: KeyframeFirstQueue = KeyframeFirstQueue(  # keyframe messages
            self.cfg.keyframe_queue_size, self.cfg.keyframe_queue_size + self.slam_cfg.live.max_deferred_keyframes)
        self.busy = False
        # bumped (under cond) whenever the map is dropped: messages the worker took from the
        # queue before that belong to the old map and are not mapped into the new one
        self.map_epoch = 0
        self.lock = threading.Lock()  # the mapper and everything below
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
        self.backend = MappingBackEnd(self.slam_cfg, self.bounds, self.version_floor)
        if self.checkpoint_dir is not None and cfg.resume and (self.checkpoint_dir / STATE_FILE).is_file():
            self._resume()
        if cfg.load_map and self.mapper is None:  # a bad folder: ConfigError, the node exits
            loaded = self._read_map(Path(cfg.load_map))
            with self.lock:
                self.get_logger().info(self._adopt(*loaded, Path(cfg.load_map)))
        self.live = self.slam_cfg.schedule == "live"
        self.seg_queue: deque = deque(maxlen=64)  # live: segmentations of queued keyframes and views

        self.map_pub = self.create_publisher(cv.MapUpdateMsg, t.map_update.name, qos_profile(t.map_update))
        self.poses_pub = self.create_publisher(KeyframePoses, t.keyframe_poses.name, qos_profile(t.keyframe_poses))
        self.mesh_pub = self.create_publisher(cv.SemanticMeshMsg, t.semantic_mesh.name, qos_profile(t.semantic_mesh))
        self.marker_pub = self.create_publisher(Marker, t.semantic_mesh_marker.name,
                                                qos_profile(t.semantic_mesh_marker))
        self.status = StatusReporter(self, cfg, NODE_NAME)  # status topic, /diagnostics + watchdog, progress log
        self.map_outputs = MapOutputs(self, cfg, self.counter, self.lock, lambda: self.mapper,
                                      self._mesh)  # occupancy grid, semantic cloud
        self.create_subscription(cv.KeyframeMsg, t.keyframe.name, self._on_keyframe, qos_profile(t.keyframe),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        if self.live:  # the segmentation node segments the keyframes and views: their semantics join them here
            self.seg_sub = self.create_subscription(
                cv.SegmentationMsg, t.segmentation.name, self._on_segmentation, qos_profile(t.segmentation),
                callback_group=MutuallyExclusiveCallbackGroup())
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(SaveMap, cfg.services.save_map, self._save_map, callback_group=services)
        self.create_service(LoadMap, cfg.services.load_map, self._load_map, callback_group=services)
        self.create_service(Reset, cfg.services.reset, self._reset, callback_group=services)
        self.create_service(Trigger, cfg.services.checkpoint, self._checkpoint_now, callback_group=services)
        self.create_service(RenderView, cfg.services.render_view, self._render_view,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(cfg.mesh_period, self._mesh_tick, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(cfg.status_period, self._publish_status, callback_group=MutuallyExclusiveCallbackGroup())
        self.worker = Worker("mapping", self._step, self.get_logger(), self.counter)
        m, e, lc = self.slam_cfg.mapping, self.slam_cfg.encoding, self.slam_cfg.live
        checkpoints = f"{self.checkpoint_dir} every {cfg.checkpoint_every} keyframes" if self.checkpoint_dir else "off"
        schedule = (f"live: {lc.iterations_per_version} BA iterations per map version ({lc.first_map_iterations} for "
                    f"the first map), resting after {lc.idle_iterations}" if self.live else
                    f"exact: {m.iterations} BA iterations per keyframe ({m.first_frame_iterations} for the first)")
        self.get_logger().info(f"{schedule}, {e.kind} encoding 2^{e.log2_hashmap_size} x {e.n_levels} levels, "
                               f"checkpoints {checkpoints}")

    @property
    def mapper(self) -> Mapper | None:
        """The back end's mapper (None before the first keyframe)."""
        return self.backend.mapper

    def start(self) -> None:
        if self.mapper is not None:  # resumed: tell the tracking node at once
            with self.lock:
                self._publish_map()
        self.worker.start()

    def shutdown(self) -> None:
        with self.cond:
            self.cond.notify_all()
        if not self.worker.stop(timeout=8.0):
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
        self.backend.restore(mapper, stamps)
        self.get_logger().info(
            f"resumed from {path} in {time.monotonic() - t0:.2f} s: {len(mapper.frame_indices)} keyframes (last frame "
            f"{self.backend.last_index}), checkpoint map v{self.resumed_from}, publishing as v{mapper.version}")

    def _write_checkpoint(self) -> None:
        """Mapper state to checkpoint_dir (lock held)."""
        t0 = time.monotonic()
        save_mapper_state(self.checkpoint_dir / STATE_FILE, self.mapper, self.backend.stamps)
        self.checkpoint_version = self.mapper.version
        self.get_logger().info(f"checkpoint: map v{self.mapper.version}, {len(self.mapper.frame_indices)} keyframes "
                               f"in {time.monotonic() - t0:.2f} s")

    # ------------------------------------------------------------------ keyframes
    def _on_keyframe(self, msg) -> None:
        self.counter.count("received")
        with self.cond:
            old = self.queue.push(msg, msg.is_keyframe)
            if old is not None:
                self.counter.drop("queue_overflow", f"mapping slower than the keyframes: {len(self.queue)} queued, "
                                  f"{'keyframe' if old.keyframe else 'fusion view'} {old.item.frame_index} dropped")
            self.cond.notify()

    def _on_segmentation(self, msg) -> None:
        self.counter.count("segmentations_received")
        with self.cond:
            self.seg_queue.append(msg)
            self.cond.notify()

    def _step(self) -> None:
        """Exact: map the next keyframe message. Live: take every queued message (cheap
        intake), then one slice of back-end work."""
        with self.cond:
            if not self.live:
                msgs = [self.queue.pop().item] if len(self.queue) else []
                segs = []
            else:
                msgs, segs = self.queue.take_all(), list(self.seg_queue)
                self.seg_queue.clear()
            if not msgs and not segs and not (self.live and self.backend.busy):
                self.busy = False
                self.cond.wait(0.1)
                return
            self.busy = True
            epoch = self.map_epoch
        with self.lock:
            if epoch != self.map_epoch:  # the map was dropped or replaced since they were taken
                if msgs:
                    self.counter.drop("reset", f"{len(msgs)} keyframes of the old map", len(msgs))
                msgs = []
            for msg in msgs:
                self._intake(msg)
            for msg in segs:
                self._join_semantics(msg)
            if self.live:
                t0 = time.monotonic()
                self.backend.expect_semantics = self.seg_sub.get_publisher_count() > 0  # a segmenter runs
                report = self.backend.step(time.monotonic())
                self._after(report, time.monotonic() - t0)

    def _join_semantics(self, msg) -> None:
        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            result, names = cv.msg_to_segmentation(msg)
        except cv.ConversionError as exc:
            self.counter.drop("bad_segmentation", f"segmentation @ {stamp} ns: {exc}")
            return
        m = self.mapper
        if m is None or len(names) != m.n_classes:
            self.counter.drop("semantics_unused", f"segmentation @ {stamp} ns: {len(names)} classes, no map with as "
                              "many")
            return
        probs = result.probabilities
        if probs is None:
            probs = Semantics2D.from_labels(result.labels, len(names)).probs
        try:
            joined = self.backend.add_semantics(stamp, Semantics2D(probs, result.confidence))
        except MappingDrop as drop:
            self.counter.drop(drop.reason, str(drop))
            return
        if joined:
            self.counter.count("semantics_joined")
        else:
            self.counter.drop("semantics_late", f"segmentation @ {stamp} ns: its keyframe or view was mapped without "
                              "it (live.semantic_wait) or is unknown")

    def _n_classes(self, kf: cv.KeyframeData) -> int:
        """The class count of a keyframe's map: its own, else the label map's (live keyframes
        come before their semantics), else slam.semantic.n_classes."""
        if kf.num_classes:
            return kf.num_classes
        if self.live and self.class_names is not None:
            return len(self.class_names)
        return self.slam_cfg.semantic.n_classes

    def _intake(self, msg) -> None:
        try:
            kf = cv.msg_to_keyframe(msg)
        except cv.ConversionError as exc:
            self.counter.drop("bad_keyframe", f"frame {msg.frame_index}: {exc}")
            return
        sem = None
        if kf.labels is not None:
            probs = kf.probabilities
            if probs is None:
                probs = Semantics2D.from_labels(kf.labels, kf.num_classes).probs
            sem = Semantics2D(probs, kf.confidence)
        now = time.monotonic()
        t0 = now
        try:
            if not kf.is_keyframe:
                self.backend.add_view(View(kf.index, kf.stamp_ns, kf.depth, kf.pose, sem, now))
                self.counter.count("semantic_frames")
                return
            first = not self.backend.has_map
            report = self.backend.add_keyframe(Keyframe(kf.index, kf.stamp_ns, kf.color, kf.depth, kf.pose, sem, now),
                                               kf.intrinsics, self._n_classes(kf))
        except MappingDrop as drop:
            self.counter.drop(drop.reason, str(drop))
            return
        if first:
            self.get_logger().info(f"new map from frame {kf.index}: camera {kf.intrinsics.width}x"
                                   f"{kf.intrinsics.height}, {self.mapper.n_classes} classes")
        self.counter.count("keyframes_received")
        if not self.live:
            self._after(report, time.monotonic() - t0)

    def _after(self, report: StepReport, seconds: float) -> None:
        """Count, log, checkpoint and publish what a back-end step did (lock held)."""
        for drop in report.dropped:
            self.counter.drop(drop.reason, str(drop))
        if not report.changed:
            return
        self.step_time.add(seconds)
        n = len(self.mapper.frame_indices)
        for number, done in enumerate(report.mapped, n - len(report.mapped) + 1):
            self.counter.count("keyframes_mapped")
            loss = f", loss {done.loss:.4f}" if done.loss is not None else ""
            self.get_logger().info(
                f"keyframe {number} (frame {done.index}{', fused' if done.fused else ''}"
                f"{'' if done.semantics else ', no semantics'}) mapped in {seconds:.2f} s{loss}: map "
                f"v{self.mapper.version}, {len(self.queue)} queued")
        self.counter.count("iterations", report.iterations)
        every, k = self.cfg.checkpoint_every, len(report.mapped)
        if self.checkpoint_dir is not None and k and (n == k or n // every > (n - k) // every):
            self._write_checkpoint()
        self._publish_map()

    def _publish_map(self) -> None:
        """Map parameters and keyframe poses of the current version (lock held). The version
        is recorded on disk first, so a restarted node never publishes a smaller one."""
        m = self.mapper
        if self.checkpoint_dir is not None:
            atomic_write(self.checkpoint_dir / VERSION_FILE,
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
    def _mesh(self, max_faces: int = 0):
        """The map's semantic mesh (lock held); class names/colours when they fit the map;
        ``max_faces`` > 0: at most about that many faces (a coarser grid when needed)."""
        voxel = self.cfg.mesh_voxel_size or None
        fits = self.class_names is not None and len(self.class_names) == self.mapper.n_classes
        if self.class_names is not None and not fits and not self.counter.events.get("label_map_mismatch"):
            self.counter.note("label_map_mismatch", f"label map has {len(self.class_names)} classes, the map "
                              f"{self.mapper.n_classes}: meshes carry class ids only")
        return map_mesh(self.mapper, self.class_names if fits else None, voxel, self.class_colors if fits else None,
                        max_faces or None)

    def _mesh_tick(self) -> None:
        want_mesh = self.mesh_pub.get_subscription_count() > 0
        want_marker = self.marker_pub.get_subscription_count() > 0
        if not (want_mesh or want_marker):
            return
        with self.lock:
            if self.mapper is None or self.mapper.model is None or self.mapper.version == self.mesh_version:
                return
            t0 = time.monotonic()
            mesh, version = self._mesh(self.cfg.mesh_max_faces), self.mapper.version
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
        """The map folder (nis_slam_core.map_folder: map.npz, mapper_state.npz, keyframes.txt,
        mesh.ply, semantic_mesh.ply) into ``request.path`` inside the output root
        (:func:`~nis_slam_ros.node_config.resolve_output_dir`), each atomically;
        existing files only with ``request.overwrite``; nothing at all before the first map."""
        from .node_config import OutputRefused, output_root, refuse_overwrite, resolve_output_dir

        names = MAP_FILES + MESH_FILES
        try:
            with self.lock:
                if self.mapper is None or self.mapper.model is None:
                    raise OutputRefused("no map yet: no keyframe was mapped; nothing written")
            out = resolve_output_dir(output_root(self.cfg), request.path)
            refuse_overwrite(out, names, request.overwrite)
            with self.lock:
                m = self.mapper
                if m is None or m.model is None:
                    raise OutputRefused("the map was reset meanwhile; nothing written")
                if self.live:  # the map as complete as the input allows: pending keyframes, then finishing BA
                    t0 = time.monotonic()
                    self._after(self.backend.finish(), time.monotonic() - t0)
                write_map_files(out, m, self.backend.stamps, self.class_names or [])
                mesh = self._mesh()
                version, n = m.version, len(m.frame_indices)
            write_mesh_files(out, mesh)
            response.success = True
            response.message = (f"map v{version} ({n} keyframes) and a mesh of {mesh.num_vertices} vertices, "
                                f"{mesh.num_faces} faces written to {out}")
        except OutputRefused as exc:
            response.success, response.message = False, f"save_map refused: {exc}"
        except (OSError, ValueError, RuntimeError) as exc:
            response.success, response.message = False, f"could not save the map: {exc}"
        self.get_logger().info(response.message)
        return response

    def _reset(self, request, response):
        with self.lock:
            self._drop_map()
        response.success = True
        response.message = (f"map dropped (versions up to v{self.version_floor - 1}); the next keyframe starts a "
                            "new one")
        self.get_logger().info(response.message)
        return response

    def _drop_map(self) -> None:
        """Forget the map and the queued keyframes; the empty KeyframePoses that tells the
        tracking node (versions up to the one it names are the old map's). Lock: ``lock``
        (held by the caller, so nothing is mapped between the drop and what follows it)."""
        with self.cond:
            dropped = len(self.queue.take_all())
            self.map_epoch += 1
        last = max(self.published_version, self.version_floor - 1)
        self.backend = MappingBackEnd(self.slam_cfg, self.bounds, last + 2)
        self.view_source = None
        self.version_floor = last + 2
        self.mesh_version = -1
        if self.checkpoint_dir is not None:
            (self.checkpoint_dir / STATE_FILE).unlink(missing_ok=True)
            atomic_write(self.checkpoint_dir / VERSION_FILE,
                          json.dumps({"published_version": last + 1}).encode())
        header = cv.make_header(self.get_clock().now().nanoseconds, cv.MAP_FRAME)
        self.poses_pub.publish(KeyframePoses(header=header, map_version=last + 1))
        self.published_version = last + 1
        if dropped:
            self.counter.drop("reset", f"{dropped} queued keyframes of the old map", dropped)
        self.counter.count("resets")

    def _read_map(self, folder: Path) -> tuple[Mapper, dict[int, int]]:
        """(mapper, frame index -> stamp ns) of the map save_map wrote into ``folder`` (its
        mapper state: the map, the keyframes' rays and poses, the optimiser); ConfigError
        when there is none or it does not fit this node's slam.* config."""
        path = folder / STATE_FILE
        if not path.is_file():
            raise ConfigError(f"{folder}: no {STATE_FILE} (a folder save_map wrote)")
        try:
            return load_mapper_state(path, self.slam_cfg)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise ConfigError(f"cannot load {path}: {exc}") from None

    def _adopt(self, mapper: Mapper, stamps: dict[int, int], source: Path) -> str:
        """Map from now on with a loaded ``mapper`` (numbered after every version published);
        published when the node runs (the service publishes at once). Lock: ``lock`` (held
        by the caller)."""
        self.backend.restore(mapper, stamps)
        self.mesh_version = -1
        if self.checkpoint_dir is not None:
            self._write_checkpoint()
        return (f"map loaded from {source}: {len(mapper.frame_indices)} keyframes (last frame "
                f"{self.backend.last_index}), publishing as v{mapper.version}")

    def _load_map(self, request, response):
        """The load_map service: the current map is dropped (the tracking node re-joins the
        loaded one) and mapping goes on from the folder's (inside the output root)."""
        from .node_config import OutputRefused, output_root, resolve_output_dir

        try:
            folder = resolve_output_dir(output_root(self.cfg), request.path, create=False)
            mapper, stamps = self._read_map(folder)  # before anything is dropped
            with self.lock:  # one section: no keyframe is mapped into the dropped map's successor
                self._drop_map()
                response.message = self._adopt(mapper, stamps, folder)
                self._publish_map()
            response.success = True
        except OutputRefused as exc:
            response.success, response.message = False, f"load_map refused: {exc}"
        except (ConfigError, OSError) as exc:
            response.success, response.message = False, f"could not load the map: {exc}"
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
            queued, busy = len(self.queue) + len(self.seg_queue), self.busy
        m = self.mapper
        counts = self.counter.snapshot()
        fields = counts | {
            # live: idle once every message is taken in and no keyframe waits (BA may go on)
            "queued": queued, "idle": not (queued or self.backend.pending) if self.live else not (busy or queued),
            "map_version": self.published_version,
            "keyframes": len(m.frame_indices) if m is not None else 0, "last_index": self.backend.last_index,
            "pending_keyframes": len(self.backend.pending), "pending_views": len(self.backend.views),
            "resting": not self.backend.busy,
            "resumed_from": self.resumed_from, "checkpoint_version": self.checkpoint_version,
            "mesh": self.mesh_info, "mapping_step": self.step_time.report(), "render": self.render_time.report(),
            "connected": self.map_pub.get_subscription_count() > 0,
        }
        fields |= self.map_outputs.status()
        e = counts["events"]
        self.status.report(fields, lambda: (
            f"{e.get('keyframes_mapped', 0)} keyframes mapped of {e.get('received', 0)} messages, {queued} queued, "
            f"map v{self.published_version}, drops {counts['drops']}, step {self.step_time.report()}"))


def main(argv: list[str] | None = None) -> int:
    # four executor threads: a long render, a mesh and a save can run while keyframes arrive
    return run_node(MappingNode, argv, executor_threads=4)


if __name__ == "__main__":
    sys.exit(main())
