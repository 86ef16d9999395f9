"""The whole NIS-SLAM loop in one process: tracking, keyframes, bundle adjustment, fusion.

Frames go through :meth:`Slam.process`. Every ``mapping.keyframe_every``-th successfully
tracked frame becomes a keyframe (:class:`KeyframeSchedule`): the semantics of the preceding
non-keyframes are fused into it (:class:`FusionBuffer`), the mapper runs a bundle-adjustment
step, and the tracker reloads the new map version and the refined pose. Non-keyframe poses are
stored relative to their keyframe (:class:`KeyframeTrajectory`), so the final trajectory
follows bundle adjustment (Co-SLAM style). The ROS nodes split exactly these calls over
processes and share these helpers: the tracking node holds the schedule and the trajectory,
the mapping node the fusion buffer and :func:`map_mesh`.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .config import SemanticConfig, SlamConfig
from .geometry import Intrinsics
from .mapping import FrameError, KeyframeInput, Mapper
from .mesh import SemanticMesh, cull_mesh, extract_mesh
from .semantic_fusion import SemanticView, fuse_into
from .tracking import Tracker

log = logging.getLogger(__name__)


@dataclass
class Semantics2D:
    """2-D segmentation of one frame at any resolution: probs [h,w,C], confidence [h,w]."""

    probs: np.ndarray
    confidence: np.ndarray

    @classmethod
    def from_labels(cls, labels: np.ndarray, n_classes: int, confidence: np.ndarray | None = None) -> "Semantics2D":
        """One-hot probabilities from a label map [h,w]; labels outside 0..C-1 get all zeros."""
        lab = np.asarray(labels).astype(np.int64)
        ok = (lab >= 0) & (lab < n_classes)
        probs = np.zeros(lab.shape + (n_classes,), np.float32)
        probs[ok, lab[ok]] = 1.0
        conf = np.ones(lab.shape, np.float32) if confidence is None else np.asarray(confidence, np.float32)
        return cls(probs, np.where(ok, conf, 0.0).astype(np.float32))


def semantic_size(camera: Intrinsics, downsample: int) -> tuple[int, int]:
    """(w, h) of the semantic maps: 1/downsample of the image resolution (at least 1x1)."""
    return max(1, camera.width // downsample), max(1, camera.height // downsample)


def resize_semantics(sem: Semantics2D, size: tuple[int, int]) -> Semantics2D:
    """Semantics resampled to ``size`` = (w, h) (area-averaged, renormalised); probabilities
    and confidence each only where not at that size already."""
    w, h = size
    probs, conf = sem.probs, sem.confidence
    if probs.shape[:2] != (h, w):
        probs = cv2.resize(probs, (w, h), interpolation=cv2.INTER_AREA).reshape(h, w, -1)
        probs = probs / np.maximum(probs.sum(-1, keepdims=True), 1e-6)
    if conf.shape != (h, w):
        conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_AREA)
    if probs is sem.probs and conf is sem.confidence:
        return sem
    return Semantics2D(probs.astype(np.float32, copy=False), conf.astype(np.float32, copy=False))


def semantic_view(pose: np.ndarray, depth: np.ndarray, sem: Semantics2D) -> SemanticView:
    """A fusion view: ``depth`` [H,W] metres nearest-resampled to the semantics' resolution."""
    h, w = sem.probs.shape[:2]
    small = depth if depth.shape == (h, w) else cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return SemanticView(np.asarray(pose, np.float64), small, sem.probs, sem.confidence)


class KeyframeSchedule:
    """The keyframe decision: the first frame and then every ``every``-th tracked frame."""

    def __init__(self, every: int):
        self.every = int(every)
        self.since_keyframe = 0

    def step(self, tracked: bool, first: bool) -> bool:
        """Count one processed frame; whether it is to become a keyframe."""
        self.since_keyframe += 1
        return tracked and (first or self.since_keyframe >= self.every)

    def keyframe_added(self) -> None:
        """The keyframe was accepted: start counting again (a refused one leaves the count,
        so the next tracked frame is tried instead)."""
        self.since_keyframe = 0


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


class KeyframeTrajectory:
    """Frame poses stored relative to their keyframe, so the trajectory follows the keyframes'
    bundle-adjusted poses. Keyframes are named by a key (their frame index)."""

    def __init__(self):
        self.keyframes: dict[int, np.ndarray] = {}  # key -> [4,4] latest camera-to-world
        self.frames: list[tuple[int, int, np.ndarray]] = []  # (frame index, keyframe key, T_kf^-1 T)

    def set_keyframe(self, key: int, pose: np.ndarray) -> None:
        """Add a keyframe or update its (refined) pose."""
        self.keyframes[int(key)] = np.asarray(pose, np.float64)

    def add(self, index: int, key: int, pose: np.ndarray) -> None:
        """Frame ``index`` at ``pose`` [4,4], attached to keyframe ``key``."""
        self.frames.append((int(index), int(key), np.linalg.inv(self.keyframes[key]) @ pose))

    def __len__(self) -> int:
        return len(self.frames)

    def poses(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4] camera-to-world) with the latest keyframe poses."""
        if not self.frames:
            return [], np.zeros((0, 4, 4))
        return [i for i, _, _ in self.frames], np.stack([self.keyframes[k] @ rel for _, k, rel in self.frames])


def map_mesh(mapper: Mapper, class_names: list[str] | None = None, voxel_size: float | None = None,
             class_colors: np.ndarray | None = None) -> SemanticMesh:
    """Marching-cubes mesh of the mapper's map over the observed box, coloured by the colour
    decoder, labelled by the semantic decoder, culled to what some keyframe camera saw."""
    model = mapper.model
    if model is None:
        raise RuntimeError("no map yet: map at least one keyframe")
    cfg = mapper.cfg
    voxel = voxel_size or cfg.mapping.mesh_voxel_size

    def sdf(p: torch.Tensor) -> torch.Tensor:
        return model.sdf(p)

    def rgb(p: torch.Tensor) -> torch.Tensor:
        return model.query(p, semantics=False).rgb

    def labels(p: torch.Tensor) -> torch.Tensor:
        return model.query(p, color=False).sem_logits

    mesh = extract_mesh(sdf, mapper.mesh_bounds(), voxel_size=voxel, color_fn=rgb,
                        label_fn=labels, device=cfg.device, class_names=class_names)
    if class_colors is not None:
        mesh.class_colors = np.ascontiguousarray(class_colors, dtype=np.uint8).reshape(-1, 3)
    if mesh.is_empty:
        return mesh
    return cull_mesh(mesh, mapper.keyframe_poses(), mapper.camera, max_depth=cfg.render.far)


@dataclass
class FrameResult:
    """pose: [4,4] camera-to-world at the time the frame was processed."""

    index: int
    pose: np.ndarray
    tracked: bool
    keyframe: bool


class Slam:
    """Offline NIS-SLAM over a sequence of RGB-D frames with optional 2-D semantics."""

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int, bounds: np.ndarray | None = None,
                 use_gt_poses: bool = False, initial_pose: np.ndarray | None = None):
        """bounds: [2,3] metres map box (None: around the first camera); initial_pose: the
        first frame's fixed pose (identity by default; evaluations anchor it to ground truth
        as NICE-SLAM/Co-SLAM do, so maps and trajectories share the GT world frame)."""
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.use_gt_poses = use_gt_poses
        self.initial_pose = np.eye(4) if initial_pose is None else np.asarray(initial_pose, np.float64)
        self.mapper = Mapper(cfg, camera, n_classes, bounds)
        self.tracker = Tracker(cfg, camera, n_classes)
        self.schedule = KeyframeSchedule(cfg.mapping.keyframe_every)
        self.fusion = FusionBuffer(camera, cfg.semantic)
        self.path = KeyframeTrajectory()
        self.semantic_size = semantic_size(camera, cfg.semantic.downsample)
        self.dropped = 0
        self.lost = 0
        self.relocalised = 0

    def process(self, index: int, color: np.ndarray, depth: np.ndarray, semantics: Semantics2D | None = None,
                gt_pose: np.ndarray | None = None) -> FrameResult | None:
        """Track (or take ``gt_pose``), maybe map, one frame. None = frame dropped (counted)."""
        if semantics is not None:
            semantics = resize_semantics(semantics, self.semantic_size)
        first = self.mapper.model is None
        if self.use_gt_poses:
            if gt_pose is None:
                self.dropped += 1
                log.warning("frame %d: no ground-truth pose, dropped (%d dropped)", index, self.dropped)
                return None
            pose, tracked = np.asarray(gt_pose, np.float64), True
        elif first:
            pose, tracked = self.initial_pose.copy(), True
            self.tracker.set_pose(pose)
        else:
            try:
                res = self.tracker.track(color, depth, None if semantics is None else semantics.confidence)
            except FrameError as exc:
                self.dropped += 1
                log.warning("%s; dropped (%d dropped)", exc, self.dropped)
                return None
            if res.valid_pixels < self.tracker.min_valid_pixels:
                self.dropped += 1
                log.warning("frame %d: %d valid depth pixels, dropped (%d dropped)", index, res.valid_pixels,
                            self.dropped)
                return None
            pose, tracked = res.pose, res.ok
            if res.relocalised:
                self.relocalised += 1
                log.info("frame %d: re-localised (residual %.3f m)", index, res.residual)
            if not tracked:
                self.lost += 1
                log.warning("frame %d: tracking lost (residual %.3f m, %d valid px); %d lost so far",
                            index, res.residual, res.valid_pixels, self.lost)
        is_kf = self.schedule.step(tracked, first)
        if is_kf:
            fused = None if semantics is None else self.fusion.fuse(pose, depth, semantics)
            try:
                self.mapper.add_keyframe(KeyframeInput(index, color, depth, pose,
                                                       None if semantics is None else semantics.probs, fused))
            except FrameError as exc:
                self.dropped += 1
                log.warning("%s; dropped (%d dropped)", exc, self.dropped)
                return None
            if not first:
                self.mapper.optimize()
            self.tracker.update_map(self.mapper.snapshot())
            refined = self.mapper.keyframe_poses()[-1]
            if not self.use_gt_poses:
                self.tracker.correct_last_pose(refined)
            pose = refined
            self.schedule.keyframe_added()
            self.fusion.clear()
            self.path.set_keyframe(index, pose)
        elif semantics is not None and tracked:
            self.fusion.add(pose, depth, semantics)
        if not self.mapper.frame_indices:  # nothing mapped yet (first frame refused)
            return None
        self.path.add(index, self.mapper.frame_indices[-1], pose)
        return FrameResult(index, pose, tracked, is_kf)

    def trajectory(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4] camera-to-world) with the latest refined keyframe poses."""
        if self.mapper.frame_indices:
            for key, pose in zip(self.mapper.frame_indices, self.mapper.keyframe_poses()):
                self.path.set_keyframe(key, pose)
        return self.path.poses()

    def mesh(self, class_names: list[str] | None = None, voxel_size: float | None = None) -> SemanticMesh:
        """Marching-cubes mesh of the map over the observed box, coloured by the colour decoder,
        labelled by the semantic decoder, culled to what some keyframe camera saw."""
        return map_mesh(self.mapper, class_names, voxel_size)
