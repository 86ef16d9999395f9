"""The live schedule in one process: tracking in the caller's thread, mapping in another.

:class:`LiveSlam` drives the same :class:`~nis_slam_core.frontend.TrackingFrontEnd` and
:class:`~nis_slam_core.backend.MappingBackEnd` as the ROS nodes do on ``slam.schedule: live``,
with the two exchanging keyframes, map snapshots and refined keyframe poses through small
locked mailboxes instead of DDS. :func:`replay` plays a sequence at its recorded rate (or a
multiple of it) as a camera that does not wait: a frame that waited longer than
``live.max_frame_age`` for tracking is skipped and counted, as in the tracking node. So the
live accuracy (of the poses as they were produced, before later refinement) is
measurable without ROS.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .backend import Keyframe, MappingBackEnd, MappingDrop, View
from .config import SlamConfig
from .frame_queue import FrameQueue
from .frontend import FrameDrop, TrackedFrame, TrackingFrontEnd, TrackingState
from .geometry import Intrinsics
from .mesh import SemanticMesh
from .model import MapSnapshot
from .semantics2d import Semantics2D, resize_semantics, semantic_size
from .slam import map_mesh

log = logging.getLogger(__name__)

#: Semantics of a frame, computed on the mapping thread (a segmenter), by frame index.
SemanticsSource = Callable[[int], Semantics2D | None]


@dataclass
class LiveStats:
    """Counts of a live run: frames offered, skipped (too old when tracking got to them),
    dropped (unusable), per tracking state; keyframes; latencies (s, frame due -> pose)."""

    offered: int = 0
    skipped: int = 0
    dropped: int = 0
    states: dict[str, int] = field(default_factory=dict)
    keyframes: int = 0
    map_versions: int = 0
    latencies: list[float] = field(default_factory=list)
    first_map_s: float | None = None  # seconds from the start to the first map
    finish_s: float = 0.0  # seconds from the end of the input to the final map


class LiveSlam:
    """Live NIS-SLAM in one process (see the module docstring). ``semantics``: called on the
    mapping thread for each keyframe and fusion view (None: no semantics)."""

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int, bounds: np.ndarray | None = None,
                 initial_pose: np.ndarray | None = None, semantics: SemanticsSource | None = None):
        if cfg.schedule != "live":
            raise ValueError(f"LiveSlam runs the live schedule, got schedule {cfg.schedule!r} (exact: Slam)")
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.semantics = semantics
        self.semantic_size = semantic_size(camera, cfg.semantic.downsample)
        self.frontend = TrackingFrontEnd(cfg, camera, n_classes, initial_pose)
        self.backend = MappingBackEnd(cfg, bounds)
        self.backend.expect_semantics = False  # the mapping thread segments before it takes a keyframe in
        self.stats = LiveStats()
        self.published: list[tuple[int, np.ndarray, str]] = []  # (frame index, pose as produced, state)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._inbox: list[Keyframe | View] = []
        self._outbox: tuple[MapSnapshot, dict[int, np.ndarray]] | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._mapping_loop, name="mapping", daemon=True)
        self._thread.start()

    @property
    def mapper(self):
        return self.backend.mapper

    @property
    def dropped(self) -> int:
        return self.stats.dropped

    @property
    def lost(self) -> int:
        return self.stats.states.get(TrackingState.LOST.value, 0)

    def mesh(self, class_names: list[str] | None = None, voxel_size: float | None = None) -> SemanticMesh:
        """The final map's semantic mesh (see :func:`~nis_slam_core.slam.map_mesh`)."""
        if not self.backend.has_map:
            raise RuntimeError("no map yet: map at least one keyframe")
        return map_mesh(self.backend.mapper, class_names, voxel_size)

    # ------------------------------------------------------------------ mapping thread
    def _mapping_loop(self) -> None:
        try:
            while not self._stop.is_set():
                with self._wake:
                    if not self._inbox and not self.backend.busy:
                        self._wake.wait(0.05)
                    items, self._inbox = self._inbox, []
                self._intake(items)
                report = self.backend.step(time.monotonic())
                for drop in report.dropped:
                    log.warning("mapping: %s", drop)
                if report.changed:
                    self._post()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            self._error = exc

    def _intake(self, items: list[Keyframe | View]) -> None:
        for item in items:
            if self.semantics is not None and item.semantics is None:
                sem = self.semantics(item.index)
                item.semantics = None if sem is None else resize_semantics(sem, self.semantic_size)
            try:
                if isinstance(item, Keyframe):
                    self.backend.add_keyframe(item, self.camera, self.n_classes)
                elif item.semantics is not None:
                    self.backend.add_view(item)
            except MappingDrop as drop:
                log.warning("mapping: %s", drop)

    def _post(self) -> None:
        snap = self.backend.mapper.snapshot()
        poses = self.backend.keyframe_poses()
        with self._lock:
            self._outbox = (snap, poses)
        self.stats.map_versions += 1
        if self.stats.first_map_s is None:
            self.stats.first_map_s = time.monotonic() - self._started

    # ------------------------------------------------------------------ tracking (caller's thread)
    def _receive(self) -> None:
        with self._lock:
            out, self._outbox = self._outbox, None
        if out is not None:
            snap, poses = out
            self.frontend.apply_map(snap)
            self.frontend.apply_keyframe_poses(snap.version, poses)

    def process(self, index: int, stamp_ns: int, color: np.ndarray, depth: np.ndarray) -> TrackedFrame | None:
        """Track one frame against the newest map the mapping thread posted; hand keyframes
        and fusion views to it. None = dropped (counted)."""
        if self._error is not None:
            raise RuntimeError("the mapping thread failed") from self._error
        self._receive()
        try:
            f = self.frontend.process(color, depth, stamp_ns, time.monotonic(), index=index)
        except FrameDrop as drop:
            self.stats.dropped += 1
            log.warning("%s; dropped (%d dropped)", drop, self.stats.dropped)
            return None
        self.stats.states[f.state.value] = self.stats.states.get(f.state.value, 0) + 1
        self.published.append((index, f.pose, f.state.value))
        now = time.monotonic()
        item: Keyframe | View | None = None
        if f.keyframe:
            self.stats.keyframes += 1
            item = Keyframe(index, stamp_ns, color, depth, f.pose, None, now)
        elif f.fusion_view and self.semantics is not None:
            item = View(index, stamp_ns, depth, f.pose, None, now)
        items = [] if item is None else [item]
        if f.backlog is not None:
            d = f.backlog
            self.stats.keyframes += 1
            items.append(Keyframe(d.index, d.stamp_ns, d.color, d.depth, d.pose, None, now))
        if items:
            with self._wake:
                self._inbox.extend(items)
                self._wake.notify()
        return f

    def finish(self) -> None:
        """The input ended: the mapping thread stops, the pending and deferred keyframes are mapped and
        ``live.finish_iterations`` of bundle adjustment run; the front end takes the final
        keyframe poses, so :meth:`trajectory` is refined like an exact run's."""
        now = time.monotonic()
        deferred = [Keyframe(d.index, d.stamp_ns, d.color, d.depth, d.pose, None, now)
                    for d in self.frontend.flush_deferred()]
        self.stats.keyframes += len(deferred)
        self._stop.set()
        with self._wake:
            self._inbox.extend(deferred)
            self._wake.notify()
        self._thread.join()
        if self._error is not None:
            raise RuntimeError("the mapping thread failed") from self._error
        with self._lock:
            items, self._inbox = self._inbox, []
        self._intake(items)
        self.backend.finish()
        if self.backend.has_map:
            snap = self.backend.mapper.snapshot()
            self.frontend.apply_map(snap)
            self.frontend.apply_keyframe_poses(snap.version, self.backend.keyframe_poses())

    def trajectory(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4]) with the latest refined keyframe poses."""
        ids, _, poses = self.frontend.trajectory()
        return ids, poses

    def as_published(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4]) of the poses as they were produced, frame by frame."""
        if not self.published:
            return [], np.zeros((0, 4, 4))
        return [i for i, _, _ in self.published], np.stack([p for _, p, _ in self.published])


def replay(slam: LiveSlam, frames: Iterator[tuple[int, float, np.ndarray, np.ndarray]], rate: float = 1.0,
           progress: Callable[[int], None] | None = None) -> None:
    """Play (index, timestamp s, color, depth) frames into ``slam`` at ``rate`` times their
    recorded pace, as a camera that does not wait: each frame is due at its timestamp and
    waits for tracking in a :class:`~nis_slam_core.frame_queue.FrameQueue` of
    ``slam.live.max_frame_age`` s, as in the tracking node; the frames it skips are counted.
    Latency = end of tracking minus due time. Frames should be in memory already (decoding
    here would count as tracking time)."""
    if rate <= 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    stats = slam.stats
    queue: FrameQueue[tuple[int, float, np.ndarray, np.ndarray]] = FrameQueue(slam.cfg.live.max_frame_age)
    it = iter(frames)
    nxt = next(it, None)
    t_wall = time.monotonic()
    t_first = nxt[1] if nxt is not None else 0.0

    def due(frame) -> float:
        return t_wall + (frame[1] - t_first) / rate

    while nxt is not None or len(queue):
        if not len(queue):  # tracking is free before the next frame: wait for it
            time.sleep(max(0.0, due(nxt) - time.monotonic()))
        now = time.monotonic()
        while nxt is not None and due(nxt) <= now:  # the frames the camera gave meanwhile
            stats.offered += 1
            stats.skipped += len(queue.put(nxt, due(nxt)))
            nxt = next(it, None)
        waiting, skipped = queue.take(time.monotonic())
        stats.skipped += len(skipped)
        if waiting is None:
            continue
        index, stamp, color, depth = waiting.item
        if slam.process(index, int(round(stamp * 1e9)), color, depth) is not None:
            stats.latencies.append(time.monotonic() - waiting.arrived)
        if progress is not None:
            progress(stats.offered)
