"""Object-level reconstruction metrics (paper Tab. "Object Reconstruction", after vMAP).

Each ground-truth object is compared with its reconstruction by Accuracy / Completion /
Completion ratio on ``num_points`` (paper: 10k) area-uniform samples per mesh; the figures are
then averaged over the objects that have a reconstruction.

Two ways in:

* ``evaluate_objects_by_id``: reconstructed and GT objects already keyed by the same ids
  (e.g. instance ids, or class ids when each class is one object).
* ``evaluate_objects``: lists of ``ObjectMesh`` (class id + mesh), e.g. from
  ``mesh.split_objects`` on the reconstruction and ``gt_objects_from_face_labels`` on a GT mesh
  with per-face classes. Reconstructed pieces are matched to GT objects by ``match_objects``.

GT objects without a reconstruction are listed in ``missing`` and left out of the means (and
reconstructed pieces matched to no GT object in ``unmatched``), so report both counts next to
the means.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nis_slam_core.eval.mesh_metrics import (
    MeshLike,
    ReconstructionMetrics,
    point_cloud_metrics,
    sample_surface,
)
from nis_slam_core.mesh import ObjectMesh, SemanticMesh, face_label_components


@dataclass(frozen=True)
class ObjectEvaluation:
    """Per-object metrics and their means (metres; ratio in [0,1])."""

    per_object: dict[Hashable, ReconstructionMetrics]
    missing: tuple[Hashable, ...]  # GT objects with no reconstruction (not in the means)
    unmatched: tuple[Hashable, ...]  # reconstructed objects matched to no GT object
    accuracy: float
    completion: float
    completion_ratio: float

    def as_report(self) -> dict[str, float]:
        """Means in cm / percent, with the object counts."""
        return {"object_accuracy_cm": 100.0 * self.accuracy,
                "object_completion_cm": 100.0 * self.completion,
                "object_completion_ratio_percent": 100.0 * self.completion_ratio,
                "num_objects": float(len(self.per_object)),
                "num_missing": float(len(self.missing)),
                "num_unmatched": float(len(self.unmatched))}


def evaluate_objects_by_id(rec: Mapping[Hashable, MeshLike], gt: Mapping[Hashable, MeshLike], *,
                           num_points: int = 10_000, threshold: float = 0.05,
                           seed: int = 0) -> ObjectEvaluation:
    """Compare ``rec[key]`` with ``gt[key]`` for every GT key; means over evaluated keys.

    A reconstructed mesh with no faces counts as missing. Raises ``ValueError`` when no GT
    object has a reconstruction (there would be nothing to average).
    """
    per_object: dict[Hashable, ReconstructionMetrics] = {}
    missing = []
    for key, gt_mesh in gt.items():
        rec_mesh = rec.get(key)
        if rec_mesh is None or len(rec_mesh.faces) == 0:
            missing.append(key)
            continue
        rec_pts = sample_surface(rec_mesh.vertices, rec_mesh.faces, num_points, seed)
        gt_pts = sample_surface(gt_mesh.vertices, gt_mesh.faces, num_points, seed)
        per_object[key] = point_cloud_metrics(rec_pts, gt_pts, completion_ratio_threshold=threshold,
                                              fscore_threshold=threshold)
    if not per_object:
        raise ValueError(f"no ground-truth object has a reconstruction ({len(gt)} GT objects)")
    unmatched = tuple(k for k in rec if k not in gt)
    vals = list(per_object.values())
    return ObjectEvaluation(
        per_object=per_object, missing=tuple(missing), unmatched=unmatched,
        accuracy=float(np.mean([m.accuracy for m in vals])),
        completion=float(np.mean([m.completion for m in vals])),
        completion_ratio=float(np.mean([m.completion_ratio for m in vals])),
    )


def gt_objects_from_face_labels(vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray,
                                *, min_faces: int = 1,
                                ignore_labels: Sequence[int] = ()) -> list[ObjectMesh]:
    """Split a GT mesh with per-face class ids (int [M]) into objects: connected components of
    same-class faces sharing vertices; classes in ``ignore_labels`` (e.g. walls, floor) and
    components smaller than ``min_faces`` are dropped."""
    face_labels = np.asarray(face_labels).reshape(-1)
    mesh = SemanticMesh(vertices, faces)
    keep = ~np.isin(face_labels, ignore_labels)
    idx = np.nonzero(keep)[0]
    objects: list[ObjectMesh] = []
    if len(idx) == 0:
        return objects
    comp = face_label_components(mesh.faces[idx], face_labels[idx])
    counts = np.bincount(comp)
    for c in np.nonzero(counts >= min_faces)[0]:
        sel = idx[comp == c]
        sub = mesh.submesh(sel)
        sub.labels[:] = int(face_labels[sel[0]])
        objects.append(ObjectMesh(int(face_labels[sel[0]]), sub))
    return objects


def match_objects(rec: Sequence[ObjectMesh], gt: Sequence[ObjectMesh], *,
                  max_match_distance: float = 0.10, num_points: int = 10_000,
                  seed: int = 0) -> dict[int, list[int]]:
    """Assign each reconstructed piece to one GT object: among GT objects of the same class,
    the one with the smallest mean distance from the piece's vertices to the object's surface
    (``num_points`` samples), if that distance is at most ``max_match_distance`` metres.

    Returns {GT index: [reconstructed indices]} (GT objects with no piece are absent).
    """
    trees = {}
    for gi, g in enumerate(gt):
        trees[gi] = cKDTree(sample_surface(g.vertices, g.faces, num_points, seed + 1 + gi))
    assignment: dict[int, list[int]] = {}
    for ri, r in enumerate(rec):
        best, best_d = None, max_match_distance
        for gi, g in enumerate(gt):
            if g.class_id != r.class_id or len(r.vertices) == 0:
                continue
            d = float(trees[gi].query(np.asarray(r.vertices, np.float64), workers=1)[0].mean())
            if d <= best_d:
                best, best_d = gi, d
        if best is not None:
            assignment.setdefault(best, []).append(ri)
    return assignment


def _union(meshes: Sequence[MeshLike]) -> SemanticMesh:
    verts, faces, offset = [], [], 0
    for m in meshes:
        verts.append(np.asarray(m.vertices, np.float32))
        faces.append(np.asarray(m.faces, np.int64) + offset)
        offset += len(m.vertices)
    return SemanticMesh(np.concatenate(verts), np.concatenate(faces))


def evaluate_objects(rec: Sequence[ObjectMesh], gt: Sequence[ObjectMesh], *,
                     num_points: int = 10_000, threshold: float = 0.05,
                     max_match_distance: float = 0.10, seed: int = 0) -> ObjectEvaluation:
    """Match pieces to GT objects (``match_objects``); each GT object's reconstruction is the
    union of its pieces; then ``evaluate_objects_by_id`` keyed by GT index (reconstructed
    pieces matched to nothing are reported in ``unmatched`` by their index in ``rec``)."""
    assignment = match_objects(rec, gt, max_match_distance=max_match_distance,
                               num_points=num_points, seed=seed)
    rec_by_gt = {gi: _union([rec[ri] for ri in ris]) for gi, ris in assignment.items()}
    result = evaluate_objects_by_id(rec_by_gt, dict(enumerate(gt)), num_points=num_points,
                                    threshold=threshold, seed=seed)
    matched = {ri for ris in assignment.values() for ri in ris}
    return ObjectEvaluation(
        per_object=result.per_object, missing=result.missing,
        unmatched=tuple(ri for ri in range(len(rec)) if ri not in matched),
        accuracy=result.accuracy, completion=result.completion,
        completion_ratio=result.completion_ratio,
    )
