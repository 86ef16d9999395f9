"""ScanNet reader, for a scene exported by ScanNet's SensReader (``reader.py --export_*``).

Layout: ``color/%d.jpg`` (1296x968), ``depth/%d.png`` (640x480 uint16, 1000 units per metre),
``pose/%d.txt`` (camera-to-world 4x4; ``-inf`` rows where tracking was lost -> pose None),
``intrinsic/intrinsic_depth.txt`` and ``intrinsic/intrinsic_color.txt`` (4x4). Frames are
returned at the depth resolution: colour is resized (bilinear, INTER_AREA when shrinking) to
the depth image size and the frame intrinsics are ``intrinsic_depth`` (as in NICE-SLAM); where
that file is absent they are ``intrinsic_color`` rescaled to the depth size. Frame i is at
``id / 30`` s (ScanNet records at 30 Hz).
"""

from __future__ import annotations

import re

import cv2
import numpy as np

from nis_slam_core.datasets.base import (
    PathLike,
    RGBDSequence,
    log,
    read_color,
    read_matrix_file,
    require_dir,
    valid_pose_or_none,
)
from nis_slam_core.geometry import Intrinsics

SCANNET_DEPTH_SCALE = 1000.0
SCANNET_DEPTH_SIZE = (640, 480)
SCANNET_FPS = 30.0
_ID_RE = re.compile(r"^(\d+)\.png$")


class ScanNetSequence(RGBDSequence):
    """One exported ScanNet scene folder (e.g. ``scans/scene0000_00``).

    ``intrinsics`` overrides the file intrinsics and must be for the depth image size.
    ``color_intrinsics`` keeps the colour camera as recorded (before resizing), or None.
    """

    kind = "scannet"

    def __init__(
        self,
        root: PathLike,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_depth: float | None = None,
    ) -> None:
        root = require_dir(root)
        for sub in ("color", "depth", "pose"):
            require_dir(root / sub)
        ids = sorted(
            int(m.group(1)) for p in (root / "depth").iterdir() if (m := _ID_RE.match(p.name))
        )
        if not ids:
            raise FileNotFoundError(f"no depth/%d.png images in {root}")
        colors = []
        for i in ids:
            jpg = root / "color" / f"{i}.jpg"
            colors.append(jpg if jpg.is_file() else root / "color" / f"{i}.png")
        pose_files = [root / "pose" / f"{i}.txt" for i in ids]
        missing = [p for p in colors + pose_files if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} file(s) missing in {root}, e.g. {missing[0]}")
        poses = [valid_pose_or_none(read_matrix_file(p, (4, 4))) for p in pose_files]
        n_bad = sum(p is None for p in poses)
        if n_bad:
            log.warning("%s: %d frame(s) with invalid (inf/nan) pose -> None", root, n_bad)

        w, h = SCANNET_DEPTH_SIZE
        color_file = root / "intrinsic" / "intrinsic_color.txt"
        depth_file = root / "intrinsic" / "intrinsic_depth.txt"
        self.color_intrinsics = None
        if color_file.is_file():
            ch, cw = read_color(colors[0]).shape[:2]
            self.color_intrinsics = Intrinsics.from_matrix(
                read_matrix_file(color_file, (4, 4)), cw, ch
            )
        if intrinsics is None:
            if depth_file.is_file():
                intrinsics = Intrinsics.from_matrix(read_matrix_file(depth_file, (4, 4)), w, h)
            elif self.color_intrinsics is not None:
                intrinsics = self.color_intrinsics.resized(w, h)
            else:
                raise FileNotFoundError(f"missing file: {depth_file} (and {color_file})")
        super().__init__(
            root,
            name=root.name,
            intrinsics=intrinsics,
            depth_scale=SCANNET_DEPTH_SCALE if depth_scale is None else depth_scale,
            timestamps=np.asarray(ids, dtype=np.float64) / SCANNET_FPS,
            color_paths=colors,
            depth_paths=[root / "depth" / f"{i}.png" for i in ids],
            poses_gt=poses,
            max_depth=max_depth,
        )

    def _load_color(self, i: int) -> np.ndarray:
        color = read_color(self._color_paths[i])
        k = self._raw_intrinsics
        if color.shape[:2] == (k.height, k.width):
            return color
        shrink = color.shape[1] > k.width
        return cv2.resize(
            color, (k.width, k.height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        )
