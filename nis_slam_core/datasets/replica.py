"""Replica reader, in the layout NICE-SLAM / iMAP preprocessed it to.

Layout: ``results/frame%06d.jpg`` (colour), ``results/depth%06d.png`` (uint16, 6553.5 units per
metre), ``traj.txt`` (one camera-to-world 4x4 per line, 16 numbers row-major, line i = frame
i, OpenCV camera axes). Camera: 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5. The layout has
no timestamps: frame i is at ``i / fps`` with a nominal 30 fps.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nis_slam_core.datasets.base import (
    DatasetError,
    PathLike,
    RGBDSequence,
    log,
    require_dir,
    valid_pose_or_none,
)
from nis_slam_core.geometry import Intrinsics

REPLICA_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5
REPLICA_FPS = 30.0
_FRAME_RE = re.compile(r"^frame(\d+)\.(?:jpg|png)$")


def read_pose_lines(path: Path, count: int) -> list[np.ndarray | None]:
    """Read the first ``count`` 4x4 row-major poses, one per line of 16 numbers. Non-finite
    or non-rigid poses become None (logged). Raises ``DatasetError`` naming the line if
    malformed or if there are fewer than ``count`` lines."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) < count:
        raise DatasetError(f"{path}: {len(lines)} poses for {count} frames")
    poses: list[np.ndarray | None] = []
    for lineno, line in enumerate(lines[:count], 1):
        try:
            values = np.array(line.split(), dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric pose") from None
        if values.size != 16:
            raise DatasetError(f"{path}:{lineno}: expected 16 numbers, got {values.size}")
        poses.append(valid_pose_or_none(values.reshape(4, 4)))
    n_bad = sum(p is None for p in poses)
    if n_bad:
        log.warning("%s: %d invalid pose(s) (non-finite or not rigid) -> None", path, n_bad)
    return poses


class ReplicaSequence(RGBDSequence):
    """One NICE-SLAM-preprocessed Replica scene folder (e.g. ``Replica/room0``)."""

    kind = "replica"

    def __init__(
        self,
        root: PathLike,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_depth: float | None = None,
    ) -> None:
        root = require_dir(root)
        results = require_dir(root / "results")
        ids = sorted(int(m.group(1)) for p in results.iterdir() if (m := _FRAME_RE.match(p.name)))
        if not ids:
            raise FileNotFoundError(f"no results/frame%06d.jpg images in {root}")
        if ids != list(range(len(ids))):
            raise DatasetError(f"{results}: frame numbers are not 0..{len(ids) - 1}")
        traj = root / "traj.txt"
        if not traj.is_file():
            raise FileNotFoundError(f"missing file: {traj}")
        colors = []
        for i in ids:
            jpg = results / f"frame{i:06d}.jpg"
            colors.append(jpg if jpg.is_file() else results / f"frame{i:06d}.png")
        depths = [results / f"depth{i:06d}.png" for i in ids]
        missing = [p for p in depths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} depth image(s) missing, e.g. {missing[0]}")
        poses = read_pose_lines(traj, len(ids))
        super().__init__(
            root,
            name=root.name,
            intrinsics=REPLICA_INTRINSICS if intrinsics is None else intrinsics,
            depth_scale=REPLICA_DEPTH_SCALE if depth_scale is None else depth_scale,
            timestamps=np.asarray(ids, dtype=np.float64) / REPLICA_FPS,
            color_paths=colors,
            depth_paths=depths,
            poses_gt=poses,
            max_depth=max_depth,
        )
