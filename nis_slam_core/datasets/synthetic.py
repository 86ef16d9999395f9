"""Reader for the project's own synthetic scenes (written by :mod:`nis_slam_core.synthetic`).

Layout of a scene folder (all poses camera-to-world, OpenCV camera axes, world z up, metres)::

    scene.yaml        format marker, camera intrinsics, depth scale, fps, room bounds,
                      class names/colours, seed, object list
    rgb/%06d.png      colour, 8-bit RGB
    depth/%06d.png    depth, uint16, ``depth_scale`` units per metre (0 = invalid)
    labels/%06d.png   per-pixel class id, uint8 (``VOID_LABEL`` = no surface)
    poses.txt         TUM lines ``timestamp tx ty tz qx qy qz qw``, one per frame
    mesh_gt.ply       ground-truth mesh, per-vertex colour and class id (``label``)
    README.md, preview.png
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from nis_slam_core.datasets.base import DatasetError, PathLike, RGBDSequence, require_dir
from nis_slam_core.datasets.tum import read_tum_trajectory
from nis_slam_core.geometry import Intrinsics

SCENE_FORMAT = "nis_slam_synthetic"
SCENE_FORMAT_VERSION = 1
SCENE_FILE = "scene.yaml"
RGB_PATTERN = "rgb/{:06d}.png"
DEPTH_PATTERN = "depth/{:06d}.png"
LABEL_PATTERN = "labels/{:06d}.png"
POSES_FILE = "poses.txt"
MESH_FILE = "mesh_gt.ply"
VOID_LABEL = 255
"""Label of pixels whose ray hits nothing (never happens inside a closed room)."""


def read_scene_yaml(root: PathLike) -> dict:
    """Parse and check a synthetic scene's ``scene.yaml`` (``yaml.safe_load``)."""
    path = Path(root) / SCENE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    try:
        meta = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DatasetError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != SCENE_FORMAT:
        raise DatasetError(f"{path}: not a {SCENE_FORMAT} scene file")
    if meta.get("version") != SCENE_FORMAT_VERSION:
        raise DatasetError(f"{path}: unsupported version {meta.get('version')!r}")
    for key in ("camera", "depth_scale", "n_frames", "classes", "room"):
        if key not in meta:
            raise DatasetError(f"{path}: missing key {key!r}")
    return meta


class SyntheticSequence(RGBDSequence):
    """A synthetic scene folder; frames carry ``labels_gt``.

    Extra attributes: ``class_names`` (tuple), ``class_colors`` ((C, 3) uint8),
    ``room_bounds`` ((2, 3) metres, min/max corner), ``mesh_path``, ``meta`` (scene.yaml).
    """

    kind = "synthetic"

    def __init__(
        self,
        root: PathLike,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_depth: float | None = None,
    ) -> None:
        root = require_dir(root)
        meta = read_scene_yaml(root)
        cam = meta["camera"]
        if intrinsics is None:
            try:
                intrinsics = Intrinsics(
                    cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"]
                )
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{root / SCENE_FILE}: bad camera entry ({e})") from None
        n = int(meta["n_frames"])
        stamps, poses = read_tum_trajectory(root / POSES_FILE)
        if len(poses) != n:
            raise DatasetError(f"{root / POSES_FILE}: {len(poses)} poses for {n} frames")
        colors = [root / RGB_PATTERN.format(i) for i in range(n)]
        depths = [root / DEPTH_PATTERN.format(i) for i in range(n)]
        labels = [root / LABEL_PATTERN.format(i) for i in range(n)]
        missing = [p for p in colors + depths + labels if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} file(s) missing in {root}, e.g. {missing[0]}")
        classes = sorted(meta["classes"], key=lambda c: int(c["id"]))
        self.class_names = tuple(str(c["name"]) for c in classes)
        self.class_colors = np.array([c["color"] for c in classes], dtype=np.uint8).reshape(-1, 3)
        self.room_bounds = np.asarray(meta["room"]["bounds"], dtype=np.float64).reshape(2, 3)
        self.mesh_path = root / MESH_FILE
        self.meta = meta
        super().__init__(
            root,
            name=str(meta.get("name", root.name)),
            intrinsics=intrinsics,
            depth_scale=float(meta["depth_scale"]) if depth_scale is None else depth_scale,
            timestamps=stamps,
            color_paths=colors,
            depth_paths=depths,
            poses_gt=list(poses),
            label_paths=labels,
            max_depth=max_depth,
        )
