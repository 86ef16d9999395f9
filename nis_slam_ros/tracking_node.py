"""tracking_node: per-frame camera tracking against a read-only copy of the implicit map.

    tracking_node --ros-args --params-file params.yaml        (or python -m nis_slam_ros.tracking_node)

Inputs (names and QoS in ``topics.*``): colour and registered depth images (16UC1 mm or 32FC1
m), the colour camera info and, with ``use_segmentation``, /nis_slam/segmentation. They are
matched by stamp (:class:`~nis_slam_ros.sync.ApproximateTimeSync`, bounded queues); every
matched frame is queued (at most ``frame_queue_size``; when full, every other queued frame is
dropped and counted, see ``queue_overflow``) for the worker thread, which does what
:class:`nis_slam_core.slam.Slam` does on the tracking side:

* the first frame gets the start pose (``initial_pose``, default identity) and becomes the first keyframe; until the
  mapping node's first map arrives later frames wait in the queue (never blocking a callback);
* tracking never runs more than ``max_keyframes_ahead`` keyframes ahead of the map it tracks
  against (default 0: the frame after a keyframe waits for the map that contains it, as the
  offline Slam does). A map contains the keyframes its /nis_slam/keyframe_poses lists (or any
  keyframe older than those: the mapper maps in order, so one it dropped never holds tracking
  up). After ``map_wait_timeout`` s without that map (mapping node down or stuck) tracking goes
  on against the map it has, until a newer map catches up;
* every later frame is tracked (:class:`~nis_slam_core.tracking.Tracker`) against the newest
  map received on /nis_slam/map_update (newest version wins), and every
  ``slam.mapping.keyframe_every``-th tracked frame is published on /nis_slam/keyframe
  (full resolution, ``is_keyframe`` true); the tracked non-keyframes' semantics go to the same
  topic at the semantic resolution (``is_keyframe`` false) for multi-view fusion;
* /nis_slam/keyframe_poses (bundle-adjusted keyframe poses) re-anchor the trajectory (frames
  are stored relative to their keyframe) and correct the motion model; an empty message is
  the mapping node's reset: the next frame starts a new map at the current pose.

Outputs: /nis_slam/pose (PoseStamped, frame "map", stamp = image stamp, one per tracked
frame), /nis_slam/path (nav_msgs/Path with the refined poses, every ``path_period`` s), the
status JSON on ``topics.status``; service ``services.save_trajectory`` (nis_slam_msgs/SaveMap:
writes ``trajectory.txt``, TUM format, into the requested directory).

A tracking node started while a mapping node is running joins its map: it starts from the
newest keyframe pose (transient-local map and keyframe poses) instead of a new map.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np
from nav_msgs.msg import Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mapping import FrameError
from nis_slam_core.slam import KeyframeSchedule, KeyframeTrajectory, Semantics2D, resize_semantics, semantic_size
from nis_slam_core.tracking import Tracker
from nis_slam_msgs.msg import KeyframePoses, MapUpdate
from nis_slam_msgs.srv import SaveMap

from . import conversions as cv
from .diagnostics import NodeDiagnostics  # issue 17
from .node_config import TrackingNodeConfig, declare_node_config, initial_pose, node_options, qos_profile
from .node_runtime import DropCounter, Latency, Worker, run_node, set_threads, status_message
from .odometry import PoseOutputs, tracking_state  # issue 17: TF, odometry, tracking state
from .sync import ApproximateTimeSync, SyncedFrame

NODE_NAME = "tracking_node"

SYNC_REASONS = {
    "out_of_order": "stamp older than the previous message on its topic",
    "duplicate_stamp": "same stamp as the previous message on its topic",
    "no_match": "no partner message within the sync slop",
    "queue_overflow": "partner messages did not arrive in time (bounded queue, oldest dropped)",
    "missing_camera_info": "no camera info received yet (bounded queue, oldest dropped)",
    "time_jump": "stamps jumped back (bag loop or driver restart): the topic's queue restarted",
}


class Drop(Exception):
    """A frame that cannot be used: ``reason`` (counter key) and a message."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class TrackingNode(Node):
    def __init__(self):
        super().__init__(NODE_NAME, **node_options())
        self.cfg, self.slam_cfg = declare_node_config(self, TrackingNodeConfig)
        cfg, t = self.cfg, self.cfg.topics
        set_threads(cfg.threads)
        self.started = time.monotonic()
        self.counter = DropCounter(self.get_logger())
        self.latency = Latency()  # frame set complete -> pose published (queueing included)
        self.step_time = Latency()  # decoding + tracking + publishing of one frame
        inputs = [t.color.name, t.depth.name] + ([t.segmentation.name] if cfg.use_segmentation else [])
        self.sync = ApproximateTimeSync(inputs, slop=cfg.sync_slop, queue_size=cfg.sync_queue_size,
                                        camera_info=t.camera_info.name)
        self.sync_lock = threading.Lock()
        self._sync_drops = dict.fromkeys(SYNC_REASONS, 0)
        self.cond = threading.Condition()  # guards frames, pending_* and busy
        self.frames: deque[tuple[float, SyncedFrame]] = deque()
        self.pending_map: MapUpdate | None = None
        self.pending_poses: deque[KeyframePoses] = deque(maxlen=16)  # small messages: all, in order
        self.busy = False
        self.state = threading.Lock()  # the SLAM state below: worker vs services
        self.camera: Intrinsics | None = None
        self.n_classes: int | None = None
        self.tracker: Tracker | None = None
        self.have_map = False
        self.map_floor = -1  # map versions <= this are ignored (after a reset)
        self.keyframe_poses_version = -1
        self.schedule = KeyframeSchedule(self.slam_cfg.mapping.keyframe_every)
        self.path = KeyframeTrajectory()
        self.stamps: dict[int, int] = {}  # frame index -> stamp (ns)
        self.known_keyframes: dict[int, np.ndarray] = {}  # refined poses reported by the mapper
        self.keyframe_sent = False
        self.last_kf: int | None = None
        self.last_keyframe_index = -1
        self.unmapped: deque[int] = deque()  # keyframes sent that no applied map contains yet
        self.poses_newest_kf: tuple[int, int] | None = None  # (map version, its newest keyframe)
        self.map_stalled = False  # map_wait_timeout passed: track without waiting for the map
        self.next_index = 0
        self.start_pose = initial_pose(cfg)
        self.last_pose: np.ndarray | None = None
        self.path_dirty = False
        self.last_path = 0.0
        self.waiting_since: float | None = None
        self._undistort: tuple[Intrinsics, np.ndarray, np.ndarray] | None = None

        self.pose_pub = self.create_publisher(cv.PoseStamped, t.pose.name, qos_profile(t.pose))
        self.path_pub = self.create_publisher(PathMsg, t.path.name, qos_profile(t.path))
        self.kf_pub = self.create_publisher(cv.KeyframeMsg, t.keyframe.name, qos_profile(t.keyframe))
        self.status_pub = self.create_publisher(String, t.status.name, qos_profile(t.status))
        self.pose_outputs = PoseOutputs(self, cfg, self.counter)  # issue 17: TF + odometry
        self.diagnostics = NodeDiagnostics(self, cfg, NODE_NAME)  # issue 17: /diagnostics, watchdog
        inputs_group = MutuallyExclusiveCallbackGroup()
        for topic, msg_type in ((t.color, Image), (t.depth, Image), (t.camera_info, CameraInfo)):
            self.create_subscription(msg_type, topic.name, self._input_callback(topic.name), qos_profile(topic),
                                     callback_group=inputs_group)
        self.seg_sub = None
        if cfg.use_segmentation:
            self.seg_sub = self.create_subscription(
                cv.SegmentationMsg, t.segmentation.name, self._input_callback(t.segmentation.name),
                qos_profile(t.segmentation), callback_group=inputs_group)
        map_group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(MapUpdate, t.map_update.name, self._on_map, qos_profile(t.map_update),
                                 callback_group=map_group)
        self.create_subscription(KeyframePoses, t.keyframe_poses.name, self._on_poses, qos_profile(t.keyframe_poses),
                                 callback_group=map_group)
        self.create_service(SaveMap, cfg.services.save_trajectory, self._save_trajectory,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(cfg.status_period, self._publish_status, callback_group=MutuallyExclusiveCallbackGroup())
        self._last_log = time.monotonic()
        self.worker = Worker("tracking", self._step, self.get_logger(), self.counter)
        self.get_logger().info(
            f"inputs {inputs} + {t.camera_info.name}; keyframe every {self.slam_cfg.mapping.keyframe_every} "
            f"frames, {self.slam_cfg.tracking.iterations} tracking iterations, {cfg.threads} thread(s)")

    def start(self) -> None:
        self.worker.start()

    def shutdown(self) -> None:
        with self.cond:
            self.cond.notify_all()
        self.worker.stop()

    # ------------------------------------------------------------------ callbacks (short)
    def _input_callback(self, topic: str):
        def callback(msg) -> None:
            stamp = cv.stamp_to_ns(msg.header.stamp)
            with self.sync_lock:
                sets = self.sync.add(topic, stamp, msg)
                dropped = self.sync.stats()["dropped"]
                new = {r: dropped[r] - self._sync_drops[r] for r in SYNC_REASONS if dropped[r] > self._sync_drops[r]}
                self._sync_drops = {r: dropped[r] for r in SYNC_REASONS}
            for reason, n in new.items():
                self.counter.drop("sync_" + reason, f"{topic} @ {stamp} ns: {SYNC_REASONS[reason]}", n)
            for frame in sets:
                self._enqueue(frame)
        return callback

    def _enqueue(self, frame: SyncedFrame) -> None:
        self.counter.count("frames_synced")
        with self.cond:
            if len(self.frames) >= self.cfg.frame_queue_size:
                self._overflow()
            self.frames.append((time.monotonic(), frame))
            self.cond.notify()

    def _overflow(self) -> None:
        """The frame queue is full (lock: cond). "thin": drop every other queued frame, so the
        frames tracked stay evenly spaced (a run of consecutive drops is a jump that can take
        the camera out of the tracker's reach); "oldest": drop the oldest one."""
        queued = len(self.frames)
        if self.cfg.queue_overflow == "thin" and queued >= 2:
            frames = list(self.frames)
            self.frames = deque(frames[1::2])
            dropped = frames[0::2]
        else:
            dropped = [self.frames.popleft()]
        what = (f"{len(dropped)} of {queued} queued frames dropped ({self.cfg.queue_overflow}), "
                f"{dropped[0][1].stamp_ns} .. {dropped[-1][1].stamp_ns} ns")
        if self._map_behind():
            keyframe = self.unmapped[-1] if self.unmapped else 0
            self.counter.drop("waiting_for_map", f"waiting for the mapping node's map of keyframe {keyframe}: {what}",
                              len(dropped))
        else:
            self.counter.drop("queue_overflow", f"tracking slower than the input: {what}", len(dropped))

    def _on_map(self, msg: MapUpdate) -> None:
        self.counter.count("map_updates_received")
        with self.cond:
            if self.pending_map is None or msg.version > self.pending_map.version:
                self.pending_map = msg
            self.cond.notify()

    def _on_poses(self, msg: KeyframePoses) -> None:
        self.counter.count("keyframe_poses_received")
        with self.cond:
            self.pending_poses.append(msg)
            self.cond.notify()

    # ------------------------------------------------------------------ worker
    def _map_behind(self) -> bool:
        """Whether the next frame must wait for a newer map (the first, or one containing
        enough of the keyframes sent; see the module docstring)."""
        if not self.keyframe_sent:
            return False
        if not self.have_map:
            return True
        limit = self.cfg.max_keyframes_ahead
        return not self.map_stalled and 0 <= limit < len(self.unmapped)

    def _step(self) -> None:
        with self.cond:
            poses = list(self.pending_poses)
            self.pending_poses.clear()
        if poses or self.pending_map is not None:
            with self.state:
                for msg in poses:  # resets first: they decide which map versions are stale
                    if len(msg.frame_indices) == 0:
                        self._reset(msg.map_version)
                with self.cond:
                    update = self.pending_map if self.tracker is not None else None
                    if update is not None:
                        self.pending_map = None
                if update is not None:
                    self._apply_map(update)
                for msg in poses:
                    if len(msg.frame_indices):
                        self._apply_poses(msg)
        with self.cond:
            behind = self._map_behind()
            if behind and self.frames:
                behind = not self._map_wait_expired()
            idle = not self.frames or behind
            if idle:
                self.cond.wait(0.1)
            else:
                self.waiting_since = None
                received, frame = self.frames.popleft()
            self.busy = not idle
        if idle:
            if self.path_dirty:  # the newest poses and refinements, also when no frame comes
                with self.state:
                    self._maybe_publish_path()
            return
        with self.state:
            t0 = time.monotonic()
            try:
                self._process(received, frame)
                self.step_time.add(time.monotonic() - t0)
            except Drop as drop:
                self.counter.drop(drop.reason, str(drop))
            self._maybe_publish_path()

    def _map_wait_expired(self) -> bool:
        """A frame is waiting for the map: start the clock, or give up waiting after
        ``map_wait_timeout`` s (not for the first map: there is nothing to track against)."""
        now = time.monotonic()
        if self.waiting_since is None:
            self.waiting_since = now
        if not self.have_map or now - self.waiting_since < self.cfg.map_wait_timeout:
            return False
        self.map_stalled = True
        self.counter.note("map_wait_timeout", f"no map with keyframe {self.unmapped[-1]} after "
                          f"{self.cfg.map_wait_timeout:.1f} s (mapping node down or slow): tracking goes on against "
                          f"map v{self.tracker.map_version}")
        return True

    def _confirm_mapped(self) -> None:
        """Drop the keyframes the applied map contains from ``unmapped``."""
        if self.poses_newest_kf is None or self.tracker is None:
            return
        version, newest = self.poses_newest_kf
        if self.tracker.map_version < version:
            return  # the poses of a map that has not been applied yet
        with self.cond:  # _enqueue reads it
            n = len(self.unmapped)
            while self.unmapped and self.unmapped[0] <= newest:
                self.unmapped.popleft()
            caught_up = len(self.unmapped) < n
        if caught_up and self.map_stalled:
            self.map_stalled = False
            self.get_logger().info(f"map v{version} caught up with keyframe {newest}: tracking waits for the map again")

    def _apply_map(self, msg: MapUpdate) -> None:
        if msg.version <= max(self.tracker.map_version, self.map_floor):
            self.counter.count("map_updates_stale")
            return
        try:
            snap = cv.map_update_to_snapshot(msg)
            self.tracker.update_map(snap)
        except ValueError as exc:  # ConversionError or a layout / finiteness error of the core
            self.counter.drop("bad_map_update", f"map v{msg.version}: {exc} (same slam.* config on every node?)")
            return
        self.counter.count("map_updates_applied")
        self._confirm_mapped()
        if not self.have_map:
            waited = time.monotonic() - self.waiting_since if self.waiting_since is not None else 0.0
            self.get_logger().info(f"map v{msg.version} received (waited {waited:.1f} s, {len(self.frames)} frames "
                                   "queued): tracking")
        self.have_map = True
        self.waiting_since = None  # map_wait_timeout counts from the newest map

    def _apply_poses(self, msg: KeyframePoses) -> None:
        if msg.map_version <= self.keyframe_poses_version:
            return
        try:
            poses = {int(i): cv.pose_to_matrix(p) for i, p in zip(msg.frame_indices, msg.poses, strict=True)}
        except (cv.ConversionError, ValueError) as exc:
            self.counter.drop("bad_keyframe_poses", f"keyframe poses of map v{msg.map_version}: {exc}")
            return
        for index, pose in poses.items():
            self.known_keyframes[index] = pose
            if index not in self.path.keyframes:
                continue
            if index == self.last_kf and self.tracker is not None and self.tracker.prev is not None:
                delta = pose @ np.linalg.inv(self.path.keyframes[index])
                self.tracker.correct_last_pose(delta @ self.tracker.prev)
            self.path.set_keyframe(index, pose)
        self.keyframe_poses_version = msg.map_version
        if poses:
            self.poses_newest_kf = (msg.map_version, max(poses))
            self._confirm_mapped()
        self.path_dirty = True

    def _reset(self, version: int) -> None:
        """The mapping node dropped its map (map versions <= ``version`` are the old one)."""
        if version <= self.map_floor:
            return
        self.map_floor = version
        self.keyframe_poses_version = version
        if self.last_pose is not None:
            self.start_pose = self.last_pose
        self.tracker = Tracker(self.slam_cfg, self.camera, self.n_classes) if self.camera is not None else None
        self.have_map = False
        self.schedule = KeyframeSchedule(self.slam_cfg.mapping.keyframe_every)
        self.path = KeyframeTrajectory()
        self.stamps.clear()
        self.known_keyframes.clear()
        self.keyframe_sent = False
        self.last_kf = None
        with self.cond:
            self.unmapped.clear()
        self.poses_newest_kf = None
        self.map_stalled = False
        self.path_dirty = True
        self.counter.count("resets")
        self.get_logger().info(f"map reset by the mapping node (v{version}): the next frame starts a new map")

    def _decode(self, frame: SyncedFrame):
        """(colour [H,W,3] uint8, depth [H,W] m, pinhole camera, semantics at the semantic
        resolution or None, class count) of a synchronised frame; Drop on bad input."""
        t = self.cfg.topics
        try:
            camera = cv.camera_info_to_intrinsics(frame.camera_info)
        except cv.ConversionError as exc:
            raise Drop("bad_camera_info", f"frame @ {frame.stamp_ns} ns: {exc}") from None
        try:
            color = cv.image_to_rgb(frame.messages[t.color.name])
        except cv.ConversionError as exc:
            raise Drop("bad_color", f"frame @ {frame.stamp_ns} ns: colour {exc}") from None
        try:
            depth = cv.image_to_depth(frame.messages[t.depth.name])
        except cv.ConversionError as exc:
            raise Drop("bad_depth", f"frame @ {frame.stamp_ns} ns: depth {exc}") from None
        if color.shape[:2] != depth.shape:
            raise Drop("size_mismatch", f"frame @ {frame.stamp_ns} ns: colour {color.shape[1]}x{color.shape[0]} "
                       f"but depth {depth.shape[1]}x{depth.shape[0]} (depth must be registered to colour)")
        if (camera.width, camera.height) != (color.shape[1], color.shape[0]):
            raise Drop("size_mismatch", f"frame @ {frame.stamp_ns} ns: camera info is for {camera.width}x"
                       f"{camera.height}, images are {color.shape[1]}x{color.shape[0]}")
        if camera.has_distortion:
            color, depth = self._undistorted(camera, color, depth)
            camera = camera.undistorted()
        if not self.cfg.use_segmentation:
            return color, depth, camera, None, self.slam_cfg.semantic.n_classes
        try:
            result, names = cv.msg_to_segmentation(frame.messages[t.segmentation.name])
        except cv.ConversionError as exc:
            raise Drop("bad_segmentation", f"frame @ {frame.stamp_ns} ns: {exc}") from None
        n = len(names)
        probs = result.probabilities
        if probs is None:
            probs = Semantics2D.from_labels(result.labels, n).probs
        size = semantic_size(camera, self.slam_cfg.semantic.downsample)
        sem = resize_semantics(Semantics2D(probs, result.confidence), size)
        return color, depth, camera, sem, n

    def _undistorted(self, camera: Intrinsics, color: np.ndarray, depth: np.ndarray):
        if self._undistort is None or self._undistort[0] != camera:
            maps = cv2.initUndistortRectifyMap(camera.K, np.array(camera.distortion), None, camera.K,
                                               (camera.width, camera.height), cv2.CV_32FC1)
            self._undistort = (camera, *maps)
            self.get_logger().info(f"undistorting images with {camera.distortion}")
        _, m1, m2 = self._undistort
        return (cv2.remap(color, m1, m2, cv2.INTER_LINEAR),
                cv2.remap(depth, m1, m2, cv2.INTER_NEAREST))

    def _set_camera(self, camera: Intrinsics, n_classes: int) -> None:
        self.camera, self.n_classes = camera, n_classes
        self.tracker = Tracker(self.slam_cfg, camera, n_classes)
        self.tracker.map_version = self.map_floor
        self.get_logger().info(f"camera {camera.width}x{camera.height} fx {camera.fx:.2f} fy {camera.fy:.2f} "
                               f"cx {camera.cx:.2f} cy {camera.cy:.2f}; {n_classes} classes")

    def _process(self, received: float, frame: SyncedFrame) -> None:
        index = self.next_index
        self.next_index += 1
        self.counter.count("frames_processed")
        color, depth, camera, sem, n_classes = self._decode(frame)
        if self.camera is None:
            self._set_camera(camera, n_classes)
            with self.cond:
                update, self.pending_map = self.pending_map, None
            if update is not None:
                self._apply_map(update)
        elif camera != self.camera:
            raise Drop("camera_changed", f"frame @ {frame.stamp_ns} ns: intrinsics {camera} differ from the first "
                       f"frame's {self.camera}")
        elif n_classes != self.n_classes:
            raise Drop("class_count_changed", f"frame @ {frame.stamp_ns} ns: {n_classes} classes, the map has "
                       f"{self.n_classes}")
        if not self.keyframe_sent and self.have_map and self.known_keyframes:
            self._join(index)
        first = not self.keyframe_sent
        if first:
            if not np.any(depth > 0):
                raise Drop("no_valid_depth", f"frame @ {frame.stamp_ns} ns has no valid depth: cannot start a map")
            pose, tracked = self.start_pose.copy(), True
            self.tracker.set_pose(pose)
        else:
            try:
                res = self.tracker.track(color, depth, None if sem is None else sem.confidence)
            except FrameError as exc:
                raise Drop("bad_frame", f"frame @ {frame.stamp_ns} ns: {exc}") from None
            if res.valid_pixels < self.tracker.min_valid_pixels:
                raise Drop("no_valid_depth", f"frame @ {frame.stamp_ns} ns: {res.valid_pixels} valid depth pixels")
            pose, tracked = res.pose, res.ok
            if 0 <= self.cfg.max_keyframes_ahead < len(self.unmapped):  # only after map_wait_timeout
                self.counter.count("tracked_ahead_of_map")
            if not tracked:
                self.counter.note("lost", f"tracking lost at frame {index} @ {frame.stamp_ns} ns: residual "
                                  f"{res.residual:.3f} m over {res.valid_pixels} valid pixels (pose still published)")
        is_kf = self.schedule.step(tracked, first)
        if is_kf:
            self.kf_pub.publish(self._keyframe_msg(index, frame.stamp_ns, color, depth, pose, sem, n_classes, True))
            self.schedule.keyframe_added()
            self.path.set_keyframe(index, pose)
            self.last_kf = index
            self.keyframe_sent = True
            with self.cond:
                self.unmapped.append(index)
            self.counter.count("keyframes_sent")
            self.last_keyframe_index = index
        elif sem is not None and tracked and self.slam_cfg.semantic.fusion:
            self.kf_pub.publish(self._keyframe_msg(index, frame.stamp_ns, color, depth, pose, sem, n_classes, False))
            self.counter.count("semantic_frames_sent")
        self.path.add(index, self.last_kf, pose)
        self.stamps[index] = frame.stamp_ns
        self.last_pose = pose
        self.pose_pub.publish(cv.matrix_to_pose_stamped(pose, frame.stamp_ns))
        self.pose_outputs.publish(pose, frame.stamp_ns, frame.messages[self.cfg.topics.color.name].header.frame_id,
                                  tracking_state(None if first else res))  # issue 17: TF + odometry
        self.counter.count("poses")
        self.latency.add(time.monotonic() - received)
        self.path_dirty = True

    def _join(self, index: int) -> None:
        """Start from the mapping node's newest keyframe (this node restarted mid-run)."""
        last = max(self.known_keyframes)
        pose = self.known_keyframes[last]
        self.tracker.set_pose(pose)
        self.path.set_keyframe(last, pose)
        self.last_kf = last
        self.keyframe_sent = True
        self.next_index = max(self.next_index, last + 2)
        self.get_logger().info(f"joining the running map (v{self.tracker.map_version}) at keyframe {last}")

    def _keyframe_msg(self, index, stamp, color, depth, pose, sem, n_classes, is_kf: bool):
        camera = self.camera
        labels = conf = probs = None
        if sem is not None:
            labels, conf, probs = sem.probs.argmax(-1).astype(np.uint16), sem.confidence, sem.probs
            if not is_kf:  # fusion only needs the semantic resolution
                h, w = probs.shape[:2]
                color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
                depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
                camera = camera.resized(w, h)
        data = cv.KeyframeData(index=index, stamp_ns=stamp, color=color, depth=depth, pose=pose, intrinsics=camera,
                               is_keyframe=is_kf, num_classes=n_classes if sem is not None else 0, labels=labels,
                               confidence=conf, probabilities=probs)
        return cv.keyframe_to_msg(data)

    def _maybe_publish_path(self) -> None:
        now = time.monotonic()
        if not self.path_dirty or now - self.last_path < self.cfg.path_period:
            return
        self.last_path, self.path_dirty = now, False
        ids, poses = self.path.poses()
        keep = slice(max(0, len(ids) - self.cfg.path_max_length), len(ids))
        msg = PathMsg(header=cv.make_header(self.stamps[ids[-1]] if ids else 0, cv.MAP_FRAME))
        msg.poses = [cv.matrix_to_pose_stamped(p, self.stamps[i]) for i, p in zip(ids[keep], poses[keep])]
        self.path_pub.publish(msg)

    # ------------------------------------------------------------------ services, status
    def _save_trajectory(self, request, response):
        try:
            with self.state:
                ids, poses = self.path.poses()
                stamps = np.array([self.stamps[i] for i in ids], dtype=np.float64) / 1e9
            out = Path(request.path)
            out.mkdir(parents=True, exist_ok=True)
            write_tum_trajectory(out / "trajectory.txt", Trajectory(stamps, poses))
            response.success, response.message = True, f"wrote {len(ids)} poses to {out / 'trajectory.txt'}"
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"could not save the trajectory: {exc}"
        self.get_logger().info(response.message)
        return response

    def _publish_status(self) -> None:
        with self.cond:
            queued, busy, waiting = len(self.frames), self.busy, self._map_behind()
            unmapped = len(self.unmapped)
            pending = (self.pending_map is not None and self.tracker is not None) or bool(self.pending_poses)
        with self.sync_lock:
            sync = self.sync.stats()
        counts = self.counter.snapshot()
        fields = counts | {
            "queued": queued, "waiting_for_map": waiting, "idle": not (busy or queued or pending),
            "map_version": self.tracker.map_version if self.have_map else -1,
            "keyframe_poses_version": self.keyframe_poses_version,
            "last_keyframe_index": self.last_keyframe_index, "unmapped_keyframes": unmapped,
            "latency": self.latency.report(), "tracking_step": self.step_time.report(),
            "sync": {k: sync[k] for k in ("received", "matched", "queued")},
            # the mapping node listens and, with segmentation, the segmentation node is matched
            "connected": self.kf_pub.get_subscription_count() > 0
            and (self.seg_sub is None or self.seg_sub.get_publisher_count() > 0),
        }
        fields |= self.pose_outputs.status()  # issue 17: tracking state
        self.status_pub.publish(status_message(NODE_NAME, self.started, fields))
        self.diagnostics.update(fields)  # issue 17
        now = time.monotonic()
        if now - self._last_log >= self.cfg.log_period:
            self._last_log = now
            e = counts["events"]
            self.get_logger().info(
                f"{e.get('poses', 0)} poses from {e.get('frames_synced', 0)} synchronised frames "
                f"({e.get('keyframes_sent', 0)} keyframes, {e.get('lost', 0)} lost), {queued} queued, map "
                f"v{fields['map_version']}, drops {counts['drops']}, per frame {self.step_time.report()}, latency "
                f"{self.latency.report()}")


def main(argv: list[str] | None = None) -> int:
    return run_node(TrackingNode, argv)


if __name__ == "__main__":
    sys.exit(main())
