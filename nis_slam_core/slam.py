"""The whole NIS-SLAM loop in one process, "exact" schedule: tracking, keyframes, bundle
adjustment, fusion.

Frames go through :meth:`Slam.process`: the :class:`~nis_slam_core.frontend.TrackingFrontEnd`
tracks them and picks every ``mapping.keyframe_every``-th tracked frame as a keyframe, which
the :class:`~nis_slam_core.backend.MappingBackEnd` maps at once (the semantics of the
preceding non-keyframes fused into it, then a bundle-adjustment step); the front end then
tracks against the new map version and the refined keyframe poses. The ROS nodes drive the
same two classes in two processes; :class:`~nis_slam_core.live.LiveSlam` drives them in two
threads on the "live" schedule.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from .backend import Keyframe, MappingBackEnd, MappingDrop, View
from .config import SlamConfig
from .frontend import FrameDrop, TrackingFrontEnd, TrackingState
from .geometry import Intrinsics
from .mapping import Mapper
from .mesh import SemanticMesh, cull_mesh, extract_mesh, visible_mask
from .semantics2d import Semantics2D, resize_semantics, semantic_size
from .tracking import Tracker

log = logging.getLogger(__name__)


def map_mesh(mapper: Mapper, class_names: list[str] | None = None, voxel_size: float | None = None,
             class_colors: np.ndarray | None = None, max_faces: int | None = None) -> SemanticMesh:
    """Marching-cubes mesh of the mapper's map over the observed box, coloured by the colour
    decoder, labelled by the semantic decoder, culled to what some keyframe camera saw (the
    SDF is evaluated only near the surface and near what they saw).
    ``max_faces``: a mesh with more faces is extracted again on a coarser grid (faces grow as
    1 / voxel^2), so viewers get a bounded triangle count."""
    model = mapper.model
    if model is None:
        raise RuntimeError("no map yet: map at least one keyframe")
    cfg = mapper.cfg

    def sdf(p: torch.Tensor) -> torch.Tensor:
        return model.sdf(p)

    def rgb(p: torch.Tensor) -> torch.Tensor:
        return model.query(p, semantics=False).rgb

    def labels(p: torch.Tensor) -> torch.Tensor:
        return model.query(p, color=False).sem_logits

    poses = mapper.keyframe_poses()

    def seen(points: np.ndarray) -> np.ndarray:
        return visible_mask(points, poses, mapper.camera, max_depth=cfg.render.far)

    def extract(voxel: float) -> SemanticMesh:
        # sdf is in truncation units. A surface through a 2x2x2-cell block is within sqrt(3)
        # voxels of a corner, read as up to 1.25 times that (a projective SDF is steeper than
        # the distance); past about 0.9 the SDF saturates and only sign changes tell
        band = 1.25 * math.sqrt(3.0) * voxel / cfg.model.truncation
        mesh = extract_mesh(sdf, mapper.mesh_bounds(), voxel_size=voxel, color_fn=rgb,
                            label_fn=labels, device=cfg.device, class_names=class_names,
                            band=band if band <= 0.9 else None, keep=seen)
        if class_colors is not None:
            mesh.class_colors = np.ascontiguousarray(class_colors, dtype=np.uint8).reshape(-1, 3)
        if mesh.is_empty:
            return mesh
        return cull_mesh(mesh, poses, mapper.camera, max_depth=cfg.render.far)

    voxel = voxel_size or cfg.mapping.mesh_voxel_size
    mesh = extract(voxel)
    if max_faces is not None and mesh.num_faces > max_faces:
        mesh = extract(voxel * 1.05 * math.sqrt(mesh.num_faces / max_faces))
    return mesh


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
        if cfg.schedule != "exact":
            raise ValueError(f"Slam runs the exact schedule, got schedule {cfg.schedule!r} (live: LiveSlam)")
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.use_gt_poses = use_gt_poses
        self.frontend = TrackingFrontEnd(cfg, camera, n_classes, initial_pose)
        self.backend = MappingBackEnd(cfg, bounds)
        self.backend.ensure_mapper(camera, n_classes)
        self.semantic_size = semantic_size(camera, cfg.semantic.downsample)
        self.dropped = 0
        self.lost = 0
        self.relocalised = 0

    @property
    def mapper(self) -> Mapper:
        return self.backend.mapper

    @property
    def tracker(self) -> Tracker:
        return self.frontend.tracker

    def process(self, index: int, color: np.ndarray, depth: np.ndarray, semantics: Semantics2D | None = None,
                gt_pose: np.ndarray | None = None) -> FrameResult | None:
        """Track (or take ``gt_pose``), maybe map, one frame. None = frame dropped (counted)."""
        if semantics is not None:
            semantics = resize_semantics(semantics, self.semantic_size)
        if self.use_gt_poses and gt_pose is None:
            self.dropped += 1
            log.warning("frame %d: no ground-truth pose, dropped (%d dropped)", index, self.dropped)
            return None
        front = self.frontend
        try:
            f = front.process(color, depth, index, float(index), semantics,
                              gt_pose if self.use_gt_poses else None, index=index)
        except FrameDrop as drop:
            self.dropped += 1
            log.warning("%s; dropped (%d dropped)", drop, self.dropped)
            return None
        if f.state is TrackingState.RELOCALISED:
            self.relocalised += 1
            log.info("frame %d: re-localised (residual %.3f m)", index, f.residual)
        elif f.state is TrackingState.LOST:
            self.lost += 1
            log.warning("frame %d: tracking lost (residual %.3f m); %d lost so far", index, f.residual, self.lost)
        pose = f.pose
        if f.keyframe:
            try:
                self.backend.add_keyframe(Keyframe(index, index, color, depth, f.pose, semantics), self.camera,
                                          self.n_classes)
            except MappingDrop as drop:
                front.retract_keyframe(index)
                self.dropped += 1
                log.warning("%s; dropped (%d dropped)", drop, self.dropped)
                return None
            front.apply_map(self.mapper.snapshot())
            front.apply_keyframe_poses(self.mapper.version, self.backend.keyframe_poses())
            pose = front.path.keyframes[index]
        elif f.fusion_view:
            self.backend.add_view(View(index, index, depth, f.pose, semantics))
        return FrameResult(index, pose, f.tracked, f.keyframe)

    def trajectory(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4] camera-to-world) with the latest refined keyframe poses."""
        ids, _, poses = self.frontend.trajectory()
        return ids, poses

    def mesh(self, class_names: list[str] | None = None, voxel_size: float | None = None) -> SemanticMesh:
        """Marching-cubes mesh of the map over the observed box, coloured by the colour decoder,
        labelled by the semantic decoder, culled to what some keyframe camera saw."""
        return map_mesh(self.mapper, class_names, voxel_size)
