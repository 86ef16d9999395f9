"""Reconstruction metrics between a reconstructed and a ground-truth mesh (metres).

Protocol of the paper (after iMAP / NICE-SLAM): cull reconstructed geometry that no camera saw
(``cull_reconstruction``), sample N points uniformly by area on each mesh (seeded), then
Accuracy = mean distance reconstructed -> GT, Completion = mean distance GT -> reconstructed,
Completion ratio = fraction of GT points within 5 cm of the reconstruction; plus
precision / recall / F-score at a threshold. Nearest neighbours via ``scipy.spatial.cKDTree``.

A mesh is anything with ``vertices`` [N,3] and ``faces`` [M,3] (``trimesh.Trimesh``,
``nis_slam_core.mesh.SemanticMesh``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from nis_slam_core.eval.raster import render_depth
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mesh import SemanticMesh, camera_matrices, cull_mesh

log = logging.getLogger(__name__)


class MeshLike(Protocol):
    vertices: np.ndarray
    faces: np.ndarray


def sample_surface(vertices: np.ndarray, faces: np.ndarray, num_points: int,
                   seed: int = 0) -> np.ndarray:
    """float64 [num_points,3] points uniform by area on the triangles (seeded).

    Raises ``ValueError`` for a mesh with no faces or zero total area.
    """
    verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise ValueError("cannot sample points on a mesh with no faces")
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not np.all(np.isfinite(area)):
        raise ValueError("mesh has non-finite vertices")
    total = area.sum()
    if total <= 0:
        raise ValueError("cannot sample points on a mesh with zero area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area) / total
    choice = np.minimum(np.searchsorted(cdf, rng.random(num_points), side="right"), len(faces) - 1)
    r1 = np.sqrt(rng.random(num_points))
    r2 = rng.random(num_points)
    a, b, c = tri[choice, 0], tri[choice, 1], tri[choice, 2]
    return ((1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c)


@dataclass(frozen=True)
class ReconstructionMetrics:
    """Distances in metres, ratios in [0,1]."""

    accuracy: float  # mean distance reconstructed -> GT
    completion: float  # mean distance GT -> reconstructed
    completion_ratio: float  # GT points within completion_ratio_threshold
    precision: float  # reconstructed points within fscore_threshold of GT
    recall: float  # GT points within fscore_threshold of the reconstruction
    fscore: float
    completion_ratio_threshold: float
    fscore_threshold: float
    num_points: int

    def as_report(self) -> dict[str, float]:
        """Paper units: cm and percent."""
        return {"accuracy_cm": 100.0 * self.accuracy, "completion_cm": 100.0 * self.completion,
                "completion_ratio_percent": 100.0 * self.completion_ratio,
                "precision_percent": 100.0 * self.precision, "recall_percent": 100.0 * self.recall,
                "fscore_percent": 100.0 * self.fscore}


def point_cloud_metrics(rec_points: np.ndarray, gt_points: np.ndarray, *,
                        completion_ratio_threshold: float = 0.05,
                        fscore_threshold: float = 0.05) -> ReconstructionMetrics:
    """Metrics between point sets rec [N,3] and gt [M,3] (metres)."""
    rec = np.asarray(rec_points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(rec) == 0 or len(gt) == 0:
        raise ValueError(f"empty point set (reconstructed {len(rec)}, ground truth {len(gt)})")
    if not (np.all(np.isfinite(rec)) and np.all(np.isfinite(gt))):
        raise ValueError("point sets contain non-finite values")
    d_rec, _ = cKDTree(gt).query(rec, workers=1)
    d_gt, _ = cKDTree(rec).query(gt, workers=1)
    precision = float(np.mean(d_rec < fscore_threshold))
    recall = float(np.mean(d_gt < fscore_threshold))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return ReconstructionMetrics(
        accuracy=float(d_rec.mean()), completion=float(d_gt.mean()),
        completion_ratio=float(np.mean(d_gt < completion_ratio_threshold)),
        precision=precision, recall=recall, fscore=float(fscore),
        completion_ratio_threshold=completion_ratio_threshold,
        fscore_threshold=fscore_threshold, num_points=len(rec),
    )


def mesh_metrics(rec: MeshLike, gt: MeshLike, *, num_points: int = 200_000, seed: int = 0,
                 completion_ratio_threshold: float = 0.05,
                 fscore_threshold: float = 0.05) -> ReconstructionMetrics:
    """Sample ``num_points`` on each mesh (both with ``seed``, so identical meshes score exactly
    0), then ``point_cloud_metrics``. Cull ``rec`` first (``cull_reconstruction``) as the paper
    does."""
    rec_pts = sample_surface(rec.vertices, rec.faces, num_points, seed)
    gt_pts = sample_surface(gt.vertices, gt.faces, num_points, seed)
    return point_cloud_metrics(rec_pts, gt_pts, completion_ratio_threshold=completion_ratio_threshold,
                               fscore_threshold=fscore_threshold)


def cull_reconstruction(
    rec: MeshLike,
    poses_c2w: np.ndarray,
    intrinsics: Intrinsics | Sequence[Intrinsics] | np.ndarray,
    image_size: tuple[int, int] | None = None,
    *,
    depth_maps: Sequence[np.ndarray] | np.ndarray | None = None,
    occluder: MeshLike | None = None,
    depth_margin: float = 0.05,
    max_depth: float = math.inf,
) -> SemanticMesh:
    """``rec`` as a ``SemanticMesh`` (attributes kept if it is one) with only the faces whose
    three vertices some camera saw; unreferenced vertices dropped.

    Cameras: poses_c2w [K,4,4] and intrinsics as in ``mesh.camera_matrices``. Frustum culling
    (NICE-SLAM) always; occlusion culling too when ``depth_maps`` ([K,H,W]
    metres, e.g. GT depth) are given, or when ``occluder`` (e.g. the GT mesh) is given, whose
    depth is rendered per camera (``render_depth``): a vertex counts as seen only if it is at
    most ``depth_margin`` behind that depth. Rendering costs one rasterisation per pose: pass a
    subset of the poses (e.g. every 10th) for long sequences.
    """
    if depth_maps is not None and occluder is not None:
        raise ValueError("give depth_maps or occluder, not both")
    mesh = rec if isinstance(rec, SemanticMesh) else SemanticMesh(rec.vertices, rec.faces)
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    ks, size = camera_matrices(intrinsics, image_size, len(poses))
    if occluder is not None:
        depth_maps = [render_depth(occluder.vertices, occluder.faces, p, kk, size)
                      for p, kk in zip(poses, ks)]
    culled = cull_mesh(mesh, poses, ks, size, depth_maps=depth_maps,
                       depth_margin=depth_margin, max_depth=max_depth)
    log.info("cull_reconstruction: kept %d of %d faces", culled.num_faces, mesh.num_faces)
    return culled
