"""``open_sequence``: open any supported dataset folder, inferring its kind from its files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from nis_slam_core.datasets.base import DatasetError, PathLike, RGBDSequence, image_size, require_dir
from nis_slam_core.datasets.replica import ReplicaSequence
from nis_slam_core.datasets.scannet import ScanNetSequence
from nis_slam_core.datasets.sevenscenes import SevenScenesSequence
from nis_slam_core.datasets.synthetic import SCENE_FILE, SyntheticSequence
from nis_slam_core.datasets.tum import TumSequence
from nis_slam_core.geometry import Intrinsics

READERS: dict[str, type[RGBDSequence]] = {
    cls.kind: cls
    for cls in (
        TumSequence,
        ReplicaSequence,
        ScanNetSequence,
        SevenScenesSequence,
        SyntheticSequence,
    )
}
"""Reader class per kind: ``"tum"``, ``"replica"``, ``"scannet"``, ``"7scenes"``,
``"synthetic"``."""


def _kind_of(path: Path) -> str | None:
    if (path / SCENE_FILE).is_file():
        return "synthetic"
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if (path / "traj.txt").is_file() and (path / "results").is_dir():
        return "replica"
    if all((path / d).is_dir() for d in ("color", "depth", "pose")):
        return "scannet"
    if any(path.glob("frame-*.color.*")):
        return "7scenes"
    return None


def detect_kind(path: PathLike) -> tuple[str, Path]:
    """The dataset kind of ``path`` and the folder to read: ``path`` itself, or its only
    sub-folder that is a dataset (e.g. ``tum_fr2_desk_first50/rgbd_dataset_freiburg2_desk``).
    Raises ``DatasetError`` when nothing (or more than one sub-folder) matches."""
    root = require_dir(path)
    kind = _kind_of(root)
    if kind is not None:
        return kind, root
    children = [(k, c) for c in sorted(root.iterdir()) if c.is_dir() and (k := _kind_of(c))]
    if len(children) == 1:
        return children[0]
    if children:
        names = ", ".join(c.name for _, c in children)
        raise DatasetError(f"{root} holds several datasets ({names}); open one of them")
    raise DatasetError(
        f"{root}: not a recognised dataset folder (expected one of: scene.yaml [synthetic], "
        "rgb.txt + depth.txt [tum], traj.txt + results/ [replica], color/ depth/ pose/ "
        "[scannet], frame-*.color.png [7scenes])"
    )


def open_sequence(
    path: PathLike,
    kind: str | None = None,
    intrinsics: Intrinsics | Sequence[float] | None = None,
    depth_scale: float | None = None,
    default_intrinsics: bool = False,
    **options,
) -> RGBDSequence:
    """Open a dataset folder as a lazily loaded :class:`RGBDSequence`.

    ``kind`` is one of ``READERS`` or None to infer it (:func:`detect_kind`);
    ``intrinsics`` / ``depth_scale`` override the dataset's published values: an
    :class:`Intrinsics`, or ``(fx, fy, cx, cy)`` pixels for the frames' image size (read from
    the first depth image, the size frames come in); ``default_intrinsics`` lets a TUM folder
    that names no camera use the ROS default one (other kinds always know theirs); further
    keyword ``options`` go to the reader (e.g. ``max_depth``, TUM's ``undistort``, ``max_dt``).
    """
    if kind is None:
        kind, path = detect_kind(path)
    elif kind not in READERS:
        raise ValueError(f"unknown dataset kind {kind!r}; expected one of {sorted(READERS)}")
    if kind == "tum":
        options["default_intrinsics"] = default_intrinsics
    if intrinsics is not None and not isinstance(intrinsics, Intrinsics):
        values = [float(v) for v in intrinsics]
        if len(values) != 4:
            raise ValueError(f"intrinsics: expected fx, fy, cx, cy, got {values}")
        probe = READERS[kind](path, intrinsics=Intrinsics(*values, 1, 1), depth_scale=depth_scale, **options)
        intrinsics = Intrinsics(*values, *image_size(probe.frame_files(0)[1]))
    return READERS[kind](path, intrinsics=intrinsics, depth_scale=depth_scale, **options)


def undistorted(seq: RGBDSequence) -> RGBDSequence:
    """``seq`` with its images undistorted when its calibration has distortion (TUM Freiburg 1
    / 2: the core's camera is a pinhole), else ``seq`` itself."""
    if not seq.intrinsics.has_distortion:
        return seq
    if seq.kind != "tum":
        raise DatasetError(f"{seq.root}: undistortion is supported for TUM folders only, not {seq.kind}")
    return open_sequence(seq.root, kind="tum", intrinsics=seq.intrinsics, depth_scale=seq.depth_scale, undistort=True)
