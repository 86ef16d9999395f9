"""Microsoft 7-Scenes reader (one ``seq-XX`` folder, or any flat folder of its frames).

Layout: ``frame-%06d.color.png`` (or ``.jpg``), ``frame-%06d.depth.png`` (uint16 millimetres,
65535 = invalid), ``frame-%06d.pose.txt`` (camera-to-world 4x4). Camera: 640x480,
fx = fy = 585, cx = 320, cy = 240, read from ``camera-intrinsics.txt`` (3x3) when the folder
has one. Note that 7-Scenes colour and depth are not registered to each other; this reader,
like the usual tools, uses the depth camera's intrinsics for both. No timestamps: frame
``frame-N`` is at ``N / 30`` s.
"""

from __future__ import annotations

import re

import numpy as np

from nis_slam_core.datasets.base import (
    PathLike,
    RGBDSequence,
    log,
    read_matrix_file,
    require_dir,
    valid_pose_or_none,
)
from nis_slam_core.geometry import Intrinsics

SEVENSCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
SEVENSCENES_DEPTH_SCALE = 1000.0
SEVENSCENES_INVALID_DEPTH = 65535
SEVENSCENES_FPS = 30.0
_COLOR_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")


class SevenScenesSequence(RGBDSequence):
    """A folder of 7-Scenes ``frame-*`` files."""

    kind = "7scenes"

    def __init__(
        self,
        root: PathLike,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_depth: float | None = None,
    ) -> None:
        root = require_dir(root)
        found = sorted(
            (int(m.group(1)), p) for p in root.iterdir() if (m := _COLOR_RE.match(p.name))
        )
        if not found:
            raise FileNotFoundError(f"no frame-%06d.color.png images in {root}")
        ids = [i for i, _ in found]
        depths = [root / f"frame-{i:06d}.depth.png" for i in ids]
        pose_files = [root / f"frame-{i:06d}.pose.txt" for i in ids]
        missing = [p for p in depths + pose_files if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} file(s) missing in {root}, e.g. {missing[0]}")
        poses = [valid_pose_or_none(read_matrix_file(p, (4, 4))) for p in pose_files]
        n_bad = sum(p is None for p in poses)
        if n_bad:
            log.warning("%s: %d frame(s) with invalid pose -> None", root, n_bad)
        if intrinsics is None:
            k_file = root / "camera-intrinsics.txt"
            intrinsics = SEVENSCENES_INTRINSICS
            if k_file.is_file():
                intrinsics = Intrinsics.from_matrix(read_matrix_file(k_file, (3, 3)), 640, 480)
        super().__init__(
            root,
            name=root.name,
            intrinsics=intrinsics,
            depth_scale=SEVENSCENES_DEPTH_SCALE if depth_scale is None else depth_scale,
            timestamps=np.asarray(ids, dtype=np.float64) / SEVENSCENES_FPS,
            color_paths=[p for _, p in found],
            depth_paths=depths,
            poses_gt=poses,
            max_depth=max_depth,
            invalid_depth_raw=(SEVENSCENES_INVALID_DEPTH,),
        )
        self.frame_ids = ids
