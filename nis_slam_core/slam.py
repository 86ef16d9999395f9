"""The whole NIS-SLAM loop in one process: tracking, keyframes, bundle adjustment, fusion.

Frames go through :meth:`Slam.process`. Every ``mapping.keyframe_every``-th successfully
tracked frame becomes a keyframe: the semantics of the preceding non-keyframes are fused into
it, the mapper runs a bundle-adjustment step, and the tracker reloads the new map version and
the refined pose. Non-keyframe poses are stored relative to their keyframe, so the final
trajectory follows bundle adjustment (Co-SLAM style). The ROS nodes split exactly these calls
over processes.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .config import SlamConfig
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
                 use_gt_poses: bool = False):
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.use_gt_poses = use_gt_poses
        self.mapper = Mapper(cfg, camera, n_classes, bounds)
        self.tracker = Tracker(cfg, camera, n_classes)
        self.recent: deque[SemanticView] = deque(maxlen=cfg.semantic.fusion_frames)
        self.frames: list[tuple[int, int, np.ndarray]] = []  # (index, keyframe slot, T_kf^-1 T)
        self.since_keyframe = 0
        self.dropped = 0
        self.lost = 0

    def _semantic_view(self, pose: np.ndarray, depth: np.ndarray, sem: Semantics2D) -> SemanticView:
        h, w = sem.probs.shape[:2]
        small = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        return SemanticView(pose, small, sem.probs, sem.confidence)

    def _resize_semantics(self, sem: Semantics2D) -> Semantics2D:
        """Keep semantics at 1/downsample of the image resolution (bounded memory)."""
        w = max(1, self.camera.width // self.cfg.semantic.downsample)
        h = max(1, self.camera.height // self.cfg.semantic.downsample)
        if sem.probs.shape[:2] == (h, w):
            return sem
        probs = cv2.resize(sem.probs, (w, h), interpolation=cv2.INTER_AREA).reshape(h, w, -1)
        probs = probs / np.maximum(probs.sum(-1, keepdims=True), 1e-6)
        conf = cv2.resize(sem.confidence, (w, h), interpolation=cv2.INTER_AREA)
        return Semantics2D(probs.astype(np.float32), conf.astype(np.float32))

    def process(self, index: int, color: np.ndarray, depth: np.ndarray, semantics: Semantics2D | None = None,
                gt_pose: np.ndarray | None = None) -> FrameResult | None:
        """Track (or take ``gt_pose``), maybe map, one frame. None = frame dropped (counted)."""
        if semantics is not None:
            semantics = self._resize_semantics(semantics)
        first = self.mapper.model is None
        if self.use_gt_poses:
            if gt_pose is None:
                self.dropped += 1
                log.warning("frame %d: no ground-truth pose, dropped (%d dropped)", index, self.dropped)
                return None
            pose, tracked = np.asarray(gt_pose, np.float64), True
        elif first:
            pose, tracked = np.eye(4), True
            self.tracker.set_pose(pose)
        else:
            try:
                res = self.tracker.track(color, depth, None if semantics is None else semantics.confidence)
            except FrameError as exc:
                self.dropped += 1
                log.warning("%s; dropped (%d dropped)", exc, self.dropped)
                return None
            pose, tracked = res.pose, res.ok
            if not tracked:
                self.lost += 1
                log.warning("frame %d: tracking lost (residual %.3f m, %d valid px); %d lost so far",
                            index, res.residual, res.valid_pixels, self.lost)
        self.since_keyframe += 1
        is_kf = tracked and (first or self.since_keyframe >= self.cfg.mapping.keyframe_every)
        if is_kf:
            fused = None
            if semantics is not None and self.cfg.semantic.fusion:
                view = self._semantic_view(pose, depth, semantics)
                fused = fuse_into(view, list(self.recent), self.camera)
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
            self.since_keyframe = 0
            self.recent.clear()
        elif semantics is not None and tracked:
            self.recent.append(self._semantic_view(pose, depth, semantics))
        slot = len(self.mapper.frame_indices) - 1
        if slot < 0:  # nothing mapped yet (first frame refused)
            return None
        kf_pose = self.mapper.keyframe_poses()[slot] if not is_kf else pose
        self.frames.append((index, slot, np.linalg.inv(kf_pose) @ pose))
        return FrameResult(index, pose, tracked, is_kf)

    def trajectory(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4] camera-to-world) with the latest refined keyframe poses."""
        kf = self.mapper.keyframe_poses()
        poses = np.stack([kf[slot] @ rel for _, slot, rel in self.frames]) if self.frames else np.zeros((0, 4, 4))
        return [i for i, _, _ in self.frames], poses

    def mesh(self, class_names: list[str] | None = None, voxel_size: float | None = None) -> SemanticMesh:
        """Marching-cubes mesh of the map over the observed box, coloured by the colour decoder,
        labelled by the semantic decoder, culled to what some keyframe camera saw."""
        model = self.mapper.model
        if model is None:
            raise RuntimeError("no map yet: process at least one frame")
        voxel = voxel_size or self.cfg.mapping.mesh_voxel_size

        def sdf(p: torch.Tensor) -> torch.Tensor:
            return model.sdf(p)

        def rgb(p: torch.Tensor) -> torch.Tensor:
            return model.query(p, semantics=False).rgb

        def labels(p: torch.Tensor) -> torch.Tensor:
            return model.query(p, color=False).sem_logits

        mesh = extract_mesh(sdf, self.mapper.mesh_bounds(), voxel_size=voxel, color_fn=rgb,
                            label_fn=labels, device=self.cfg.device, class_names=class_names)
        if mesh.is_empty:
            return mesh
        return cull_mesh(mesh, self.mapper.keyframe_poses(), self.camera, max_depth=self.cfg.render.far)
