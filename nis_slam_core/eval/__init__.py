"""Evaluation metrics of the paper: trajectories (ATE, RPE), meshes (Accuracy, Completion,
Completion ratio, F-score, with frustum/occlusion culling), semantics (pixel accuracy, mean
class accuracy, mIoU, fwIoU) and objects (per-object reconstruction metrics).

Units: metres and radians inside; each result's ``as_report()`` gives cm / % / degrees.
"""

from nis_slam_core.eval.ate import (
    Alignment,
    AteResult,
    RpeResult,
    Trajectory,
    align_umeyama,
    associate,
    ate_from_positions,
    evaluate_ate,
    evaluate_rpe,
    read_tum_trajectory,
    rpe_from_poses,
    to_cm,
    write_tum_trajectory,
)
from nis_slam_core.eval.mesh_metrics import (
    ReconstructionMetrics,
    cull_reconstruction,
    mesh_metrics,
    point_cloud_metrics,
    sample_surface,
)
from nis_slam_core.eval.objects import (
    ObjectEvaluation,
    evaluate_objects,
    evaluate_objects_by_id,
    gt_objects_from_face_labels,
    match_objects,
)
from nis_slam_core.eval.raster import render_depth
from nis_slam_core.eval.semantic import (
    ConfusionMatrix,
    SemanticMetrics,
    metrics_from_confusion,
    semantic_metrics,
)

__all__ = [
    "Alignment", "AteResult", "ConfusionMatrix", "ObjectEvaluation", "ReconstructionMetrics",
    "RpeResult", "SemanticMetrics", "Trajectory", "align_umeyama", "associate",
    "ate_from_positions", "cull_reconstruction", "evaluate_ate", "evaluate_objects",
    "evaluate_objects_by_id", "evaluate_rpe", "gt_objects_from_face_labels", "match_objects",
    "mesh_metrics", "metrics_from_confusion", "point_cloud_metrics", "read_tum_trajectory",
    "render_depth", "rpe_from_poses", "sample_surface", "semantic_metrics", "to_cm",
    "write_tum_trajectory",
]
