"""RGB-D dataset readers, each in its published layout, behind one lazy sequence type.

``open_sequence(path)`` infers the kind from the folder; frames are :class:`RGBDFrame`
(colour uint8 RGB, depth float32 metres with 0 = invalid, camera-to-world GT pose or None).
"""

from nis_slam_core.datasets.base import (
    DatasetError,
    RGBDFrame,
    RGBDSequence,
    read_color,
    read_depth_raw,
    sanitize_depth,
)
from nis_slam_core.datasets.open import READERS, detect_kind, open_sequence, undistorted
from nis_slam_core.datasets.replica import REPLICA_DEPTH_SCALE, REPLICA_INTRINSICS, ReplicaSequence
from nis_slam_core.datasets.scannet import SCANNET_DEPTH_SCALE, ScanNetSequence
from nis_slam_core.datasets.sevenscenes import (
    SEVENSCENES_DEPTH_SCALE,
    SEVENSCENES_INTRINSICS,
    SevenScenesSequence,
)
from nis_slam_core.datasets.synthetic import SyntheticSequence, read_scene_yaml
from nis_slam_core.datasets.tum import (
    FREIBURG_INTRINSICS,
    TUM_DEPTH_SCALE,
    TumSequence,
    associate,
    read_tum_trajectory,
)
from nis_slam_core.geometry import Intrinsics

__all__ = [
    "DatasetError",
    "FREIBURG_INTRINSICS",
    "Intrinsics",
    "READERS",
    "REPLICA_DEPTH_SCALE",
    "REPLICA_INTRINSICS",
    "RGBDFrame",
    "RGBDSequence",
    "ReplicaSequence",
    "SCANNET_DEPTH_SCALE",
    "SEVENSCENES_DEPTH_SCALE",
    "SEVENSCENES_INTRINSICS",
    "ScanNetSequence",
    "SevenScenesSequence",
    "SyntheticSequence",
    "TUM_DEPTH_SCALE",
    "TumSequence",
    "associate",
    "detect_kind",
    "open_sequence",
    "undistorted",
    "read_color",
    "read_depth_raw",
    "read_scene_yaml",
    "read_tum_trajectory",
    "sanitize_depth",
]
