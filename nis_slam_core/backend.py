"""The mapping back end: keyframes and fusion views in; map versions and refined keyframe
poses out.

:class:`MappingBackEnd` owns the mapping side of NIS-SLAM around the
:class:`~nis_slam_core.mapping.Mapper`: keyframe intake (stale and mismatched keyframes are
:class:`MappingDrop` s), the multi-view semantic fusion buffer, the schedule of bundle
adjustment, and the keyframes' stamps. The offline :class:`~nis_slam_core.slam.Slam`, the
live runner and the ROS mapping node all drive it.

- "exact" schedule: :meth:`MappingBackEnd.add_keyframe` maps the keyframe at once (its rays
  into the database, then ``mapping.iterations`` of bundle adjustment; the first keyframe
  initialises the map with ``mapping.first_frame_iterations``).
- "live" schedule: keyframes queue until their semantics arrive (:meth:`add_semantics`, at
  most ``live.semantic_wait`` s from their turn), and :meth:`step` does the next slice of
  work: it adds the ready keyframes' rays (the first gets only ``live.first_map_iterations``
  so tracking has a map within seconds), then ``live.iterations_per_version`` iterations of the map (the
  keyframe poses stay as tracked), whose batches draw a quarter of their rays from the newest
  keyframe (the map is new there), until ``live.idle_iterations`` passed without a keyframe.
  :meth:`finish` completes the pending work when the input ends, the keyframe poses refined
  with the map.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import SemanticConfig, SlamConfig
from .geometry import Intrinsics
from .frames import FrameError
from .mapping import KeyframeInput, Mapper
from .semantic_fusion import SemanticView, fuse_into
from .semantics2d import Semantics2D, semantic_size, semantic_view

log = logging.getLogger(__name__)


def warm_up_optimiser() -> None:
    """Construct one Adam optimiser: torch's first one imports its compiler stack (seconds on
    a small CPU), which would otherwise delay the live schedule's first map."""
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


class MappingDrop(Exception):
    """A keyframe or view the back end cannot use: ``reason`` (a counter key) and a message."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class FusionBuffer:
    """The semantics of the last ``cfg.fusion_frames`` non-keyframes since the latest
    keyframe, fused into the next keyframe (paper Sec. Multi-view Noisy Semantic Fusion).
    ``cfg.fusion_weights == "uniform"`` gives every view that sees a pixel the same weight
    (the views' confidences are taken as 1) instead of softmax(confidence)."""

    def __init__(self, camera: Intrinsics, cfg: SemanticConfig):
        self.camera = camera
        self.enabled = cfg.fusion
        self.uniform = cfg.fusion_weights == "uniform"
        self.recent: deque[SemanticView] = deque(maxlen=cfg.fusion_frames)

    def add(self, pose: np.ndarray, depth: np.ndarray, sem: Semantics2D) -> None:
        """Keep a tracked non-keyframe (depth [H,W] or already at the semantic resolution)."""
        if self.uniform:
            sem = Semantics2D(sem.probs, np.ones_like(sem.confidence))
        self.recent.append(semantic_view(pose, depth, sem))

    def fuse(self, pose: np.ndarray, depth: np.ndarray, sem: Semantics2D) -> np.ndarray | None:
        """The fused target [h,w,C] for a keyframe: None without fusion or helping views."""
        if not self.enabled:
            return None
        return fuse_into(semantic_view(pose, depth, sem), list(self.recent), self.camera)

    def clear(self) -> None:
        """Forget the buffered views (a keyframe was added)."""
        self.recent.clear()


@dataclass
class Keyframe:
    """A keyframe for the back end: color [H,W,3] uint8, depth [H,W] metres, pose [4,4]
    camera-to-world, semantics at the semantic resolution or None; ``arrived``: seconds on
    the back end's clock (live: how long it has waited for its semantics)."""

    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    semantics: Semantics2D | None = None
    arrived: float = 0.0


@dataclass
class View:
    """A fusion view (a tracked non-keyframe): depth [h,w] metres at any resolution, pose
    [4,4]; waits for its semantics in the live schedule."""

    index: int
    stamp_ns: int
    depth: np.ndarray
    pose: np.ndarray
    semantics: Semantics2D | None = None
    arrived: float = 0.0


@dataclass
class MappedKeyframe:
    """What mapping one keyframe did: its index, whether it carried (fused) semantics, and
    the loss of the last iteration (None for the first keyframe's initialisation)."""

    index: int
    semantics: bool
    fused: bool
    loss: float | None = None


@dataclass
class StepReport:
    """What one :meth:`MappingBackEnd.step` did: keyframes mapped, iterations run, and
    whether the map changed (a new version to publish)."""

    mapped: list[MappedKeyframe] = field(default_factory=list)
    iterations: int = 0
    dropped: list[MappingDrop] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return bool(self.mapped) or self.iterations > 0


class MappingBackEnd:
    """Keyframes and views in, map versions out (see the module docstring).

    bounds: [2,3] metres map box (None: around the first keyframe); version_floor: the first
    map version (a restarted mapper publishes above every version it published before)."""

    max_pending_views = 32

    def __init__(self, cfg: SlamConfig, bounds: np.ndarray | None = None, version_floor: int = 0):
        self.cfg = cfg
        self.live = cfg.schedule == "live"
        self.mapper_cfg = cfg
        if self.live:  # a quick first map; the iterations that follow continue its fit
            self.mapper_cfg = copy.deepcopy(cfg)
            self.mapper_cfg.mapping.first_frame_iterations = cfg.live.first_map_iterations
        self.bounds = bounds
        self.version_floor = version_floor
        self.mapper: Mapper | None = None
        self.fusion: FusionBuffer | None = None
        self.stamps: dict[int, int] = {}
        self.last_index = -1
        self.pending: deque[Keyframe] = deque()
        self.views: deque[View] = deque()
        self.iterations_since_keyframe = 0
        # live: when the oldest pending keyframe became the oldest (the one before it was
        # mapped): a burst of keyframes is segmented one by one, each waits from its turn
        self.head_since = -np.inf
        # live: whether keyframes without semantics wait for a segmentation (a segmenter runs)
        self.expect_semantics = True
        if self.live:
            warm_up_optimiser()

    def restore(self, mapper: Mapper, stamps: dict[int, int]) -> None:
        """Continue from a saved mapper (:func:`~nis_slam_core.mapper_state.load_mapper_state`)."""
        mapper.version = max(mapper.version, self.version_floor)
        self.mapper, self.stamps = mapper, dict(stamps)
        self.fusion = FusionBuffer(mapper.camera, self.cfg.semantic)
        self.last_index = mapper.frame_indices[-1]

    @property
    def has_map(self) -> bool:
        return self.mapper is not None and self.mapper.model is not None

    @property
    def busy(self) -> bool:
        """Work is waiting: keyframes to map, or (live) iterations left before resting."""
        if self.pending:
            return True
        return self.live and self.has_map and self.iterations_since_keyframe < self.cfg.live.idle_iterations

    def ensure_mapper(self, camera: Intrinsics, n_classes: int) -> Mapper:
        """The mapper, created for ``camera`` and ``n_classes`` if there is none yet."""
        if self.mapper is None:
            self.mapper = Mapper(self.mapper_cfg, camera, n_classes, self.bounds)
            self.mapper.version = self.version_floor
            self.fusion = FusionBuffer(camera, self.cfg.semantic)
        return self.mapper

    # ------------------------------------------------------------------ intake
    def _check(self, index: int, camera: Intrinsics, n_classes: int, what: str) -> None:
        """Live keyframes may come out of order (deferred ones at the end): only one already
        taken is stale; exact ones must be newer than every frame taken."""
        if self.live:
            taken = set(self.mapper.frame_indices if self.mapper is not None else ()) | {k.index for k in self.pending}
            if index in taken:
                raise MappingDrop("stale_keyframe", f"{what} {index} was already mapped")
        elif index <= self.last_index:
            raise MappingDrop("stale_keyframe", f"{what} {index} is not newer than frame {self.last_index} (already "
                              "mapped or out of order)")
        if self.mapper is not None and (camera != self.mapper.camera or n_classes != self.mapper.n_classes):
            raise MappingDrop("camera_changed", f"{what} {index}: camera {camera} / {n_classes} classes, the map has "
                              f"{self.mapper.camera} / {self.mapper.n_classes}")

    def add_keyframe(self, kf: Keyframe, camera: Intrinsics, n_classes: int) -> StepReport:
        """Take a keyframe (MappingDrop if stale or from another camera). "exact": mapped at
        once, the report says so; "live": queued for :meth:`step` (semantics None: it waits
        for :meth:`add_semantics` up to ``live.semantic_wait`` s)."""
        self._check(kf.index, camera, n_classes, "keyframe")
        if self.mapper is None:
            log.info("new map from frame %d: camera %dx%d, %d classes", kf.index, camera.width, camera.height,
                     n_classes)
        self.ensure_mapper(camera, n_classes)
        self.last_index = max(self.last_index, kf.index)
        if not self.live:
            report = StepReport()
            report.mapped.append(self._map(kf, optimise=True))
            return report
        self.pending.append(kf)
        return StepReport()

    def add_view(self, view: View) -> None:
        """Take a fusion view (MappingDrop without a map, or with semantics that do not fit
        it). Live views without semantics wait for :meth:`add_semantics`."""
        if not self.has_map:
            raise MappingDrop("no_map_yet", f"semantic frame {view.index} arrived before the first keyframe")
        if view.semantics is None:
            if not self.live:
                raise MappingDrop("no_semantics", f"non-keyframe {view.index} carries no semantics")
            if len(self.views) >= self.max_pending_views:
                old = self.views.popleft()
                raise MappingDrop("semantics_late", f"view {old.index}: its segmentation did not arrive in time")
            self.views.append(view)
            return
        self._add_view_semantics(view, view.semantics)
        self.last_index = max(self.last_index, view.index)

    def _add_view_semantics(self, view: View, sem: Semantics2D) -> None:
        expected = semantic_size(self.mapper.camera, self.cfg.semantic.downsample)
        if sem.probs.shape[1::-1] != expected or sem.probs.shape[2] != self.mapper.n_classes:
            raise MappingDrop("semantic_size_mismatch", f"non-keyframe {view.index}: semantics {sem.probs.shape}, "
                              f"the map keeps {expected} with {self.mapper.n_classes} classes")
        self.fusion.add(view.pose, view.depth, sem)

    def add_semantics(self, stamp_ns: int, sem: Semantics2D) -> bool:
        """Live: the segmentation of a queued keyframe or view (matched by stamp). False when
        nothing waits for it (its keyframe was mapped without, or the stamp is unknown)."""
        for kf in self.pending:
            if kf.stamp_ns == stamp_ns and kf.semantics is None:
                kf.semantics = sem
                return True
        for view in self.views:
            if view.stamp_ns == stamp_ns:
                self.views.remove(view)
                self._add_view_semantics(view, sem)
                return True
        return False

    # ------------------------------------------------------------------ work
    def _map(self, kf: Keyframe, optimise: bool) -> MappedKeyframe:
        """The keyframe's rays into the database (fused semantics from the buffered views);
        ``optimise``: then one exact-schedule bundle-adjustment step. MappingDrop when the
        mapper refuses it (a first keyframe refused leaves no map)."""
        sem = kf.semantics
        # a deferred keyframe (older than one mapped): the buffered views belong to the newest
        behind = bool(self.mapper.frame_indices) and kf.index < max(self.mapper.frame_indices)
        fused = None if sem is None or behind else self.fusion.fuse(kf.pose, kf.depth, sem)
        first = self.mapper.model is None
        try:
            self.mapper.add_keyframe(KeyframeInput(kf.index, kf.color, kf.depth, kf.pose,
                                                   None if sem is None else sem.probs, fused))
        except FrameError as exc:
            if first:
                self.last_index = -1
            raise MappingDrop("bad_keyframe", str(exc)) from None
        terms = self.mapper.optimize() if optimise and not first else None
        if not behind:
            self.fusion.clear()
        self.stamps[kf.index] = kf.stamp_ns
        self.iterations_since_keyframe = 0
        return MappedKeyframe(kf.index, sem is not None, fused is not None,
                              None if terms is None else float(terms.total.detach()))

    def step(self, now: float) -> StepReport:
        """Live: map the keyframes that are ready (semantics in, none expected, or waited
        ``live.semantic_wait`` s since they arrived or the one before them was mapped,
        whichever is later; ``now`` on the clock of their ``arrived``), then one chunk of
        bundle adjustment unless mapping rests. Returns what was done."""
        report = StepReport()
        lc = self.cfg.live
        while self.pending and (self.pending[0].semantics is not None or not self.expect_semantics
                                or now - max(self.pending[0].arrived, self.head_since) >= lc.semantic_wait):
            kf = self.pending.popleft()
            self.head_since = now
            try:
                report.mapped.append(self._map(kf, optimise=False))
            except MappingDrop as drop:
                report.dropped.append(drop)
        if self.has_map and self.iterations_since_keyframe < lc.idle_iterations:
            n = min(lc.iterations_per_version, lc.idle_iterations - self.iterations_since_keyframe)
            # the keyframe poses stay as tracked meanwhile: a fresh pose optimiser per short chunk
            # moves every pose by about its learning rate per chunk whatever the gradient (a
            # random walk over hundreds of chunks); finish() refines them in one run
            self.mapper.optimize(n, optimize_poses=False)
            self.iterations_since_keyframe += n
            report.iterations = n
        return report

    def finish(self) -> StepReport:
        """The input ended: map every queued keyframe (with the semantics that came), then
        ``live.finish_iterations`` of bundle adjustment, so the saved map is complete."""
        report = StepReport()
        while self.pending:
            try:
                report.mapped.append(self._map(self.pending.popleft(), optimise=False))
            except MappingDrop as drop:
                report.dropped.append(drop)
        self.views.clear()
        if self.has_map and self.live and self.cfg.live.finish_iterations > 0:
            self.mapper.optimize(self.cfg.live.finish_iterations)
            report.iterations = self.cfg.live.finish_iterations
        self.iterations_since_keyframe = self.cfg.live.idle_iterations
        return report

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Frame index -> bundle-adjusted [4,4] camera-to-world of every mapped keyframe."""
        if not self.has_map:
            return {}
        return dict(zip(self.mapper.frame_indices, self.mapper.keyframe_poses()))
