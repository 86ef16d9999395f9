"""TUM RGB-D benchmark reader (Sturm et al., IROS 2012), original layout.

Layout: ``rgb.txt`` / ``depth.txt`` (``timestamp filename`` lines), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera-to-world), PNG images named in the lists;
depth uint16, 5000 units per metre, 0 = invalid. Colour and depth are associated like the
TUM ``associate.py`` tool (greedy, closest first, ``|dt| < max_dt``); each pair gets the
ground-truth pose nearest to its colour timestamp within ``max_dt`` (else None). The
intrinsics are TUM's published calibration of the Freiburg camera named in the folder
(``freiburg1`` / ``fr1`` ...), unless the folder holds a camera file (``camera.yaml`` or
``intrinsics.txt``, :func:`~nis_slam_core.datasets.base.read_camera_file`), which wins. A folder
with neither is an error unless ``default_intrinsics=True`` (ROS default Kinect calibration):
a wrong camera would give a silently wrong map. The images are *not* undistorted unless
``undistort=True``.
List entries whose image files are absent are dropped (logged and counted in
``dropped_frames``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nis_slam_core.datasets.base import (
    DatasetError,
    PathLike,
    RGBDSequence,
    find_camera_file,
    image_size,
    log,
    log_dropped,
    read_camera_file,
    require_dir,
)
from nis_slam_core.geometry import Intrinsics, tum_to_pose

TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02

FREIBURG_INTRINSICS: dict[int, Intrinsics] = {
    1: Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: Intrinsics(
        520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)
    ),
    3: Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}
"""TUM's published per-camera calibration (colour camera; fr3 images are pre-undistorted)."""

TUM_DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
"""ROS default Kinect calibration, used when the folder names no camera and the caller asks
for the default (``default_intrinsics``)."""


def read_tum_file_list(path: PathLike) -> tuple[np.ndarray, list[str]]:
    """Read ``rgb.txt``/``depth.txt``: (N,) float64 timestamps and N relative file names.
    Lines starting with ``#`` and blank lines are skipped."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    stamps, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename'")
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: bad timestamp {parts[0]!r}") from None
        names.append(parts[1])
    return np.asarray(stamps, dtype=np.float64), names


def read_tum_trajectory(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` lines): (N,) timestamps and
    (N, 4, 4) float64 poses. Raises ``DatasetError`` naming the line on a malformed row."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    rows, linenos = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 8:
            raise DatasetError(f"{path}:{lineno}: expected 8 numbers, got {len(parts)}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric value") from None
        linenos.append(lineno)
    values = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    bad = ~np.all(np.isfinite(values), axis=1) | (np.linalg.norm(values[:, 4:], axis=1) < 1e-9)
    if np.any(bad):
        lineno = linenos[int(np.argmax(bad))]
        raise DatasetError(f"{path}:{lineno}: bad trajectory line (non-finite or zero quaternion)")
    return values[:, 0].copy(), tum_to_pose(values[:, 1:])


def associate(
    first: np.ndarray, second: np.ndarray, max_dt: float = TUM_MAX_DT, offset: float = 0.0
) -> list[tuple[int, int]]:
    """One-to-one association of two timestamp lists like TUM's ``associate.py``: candidate
    pairs with ``|first[i] - (second[j] + offset)| < max_dt``, taken greedily closest first.
    Returns ``(i, j)`` index pairs sorted by ``i``."""
    first = np.asarray(first, dtype=np.float64)
    second = np.asarray(second, dtype=np.float64) + offset
    order = np.argsort(second, kind="stable")
    s_sorted = second[order]
    cand = []
    lo = np.searchsorted(s_sorted, first - max_dt, side="left")
    hi = np.searchsorted(s_sorted, first + max_dt, side="right")
    for i in range(len(first)):
        for k in range(lo[i], hi[i]):
            diff = abs(first[i] - s_sorted[k])
            if diff < max_dt:
                cand.append((diff, i, int(order[k])))
    cand.sort()
    used_i, used_j, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def nearest_within(query: np.ndarray, stamps: np.ndarray, max_dt: float) -> np.ndarray:
    """For each ``query`` time, the index of the nearest of ``stamps`` (any order), or -1
    where that one is further than ``max_dt`` seconds."""
    stamps = np.asarray(stamps, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if stamps.size == 0:
        return np.full(query.shape, -1, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    if len(s) == 1:
        best = np.zeros(query.shape, dtype=np.int64)
    else:
        k = np.clip(np.searchsorted(s, query), 1, len(s) - 1)
        take_prev = np.abs(query - s[k - 1]) <= np.abs(s[k] - query)
        best = np.where(take_prev, k - 1, k)
    result = order[best]
    result[np.abs(s[best] - query) > max_dt] = -1
    return result


def freiburg_camera(root: Path) -> int | None:
    """Freiburg camera number (1, 2 or 3) named by the folder or one of its parents."""
    for part in (root.name, *(p.name for p in root.parents)):
        m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", part.lower())
        if m:
            return int(m.group(1))
    return None


class TumSequence(RGBDSequence):
    """TUM RGB-D sequence folder (see module docstring).

    ``intrinsics`` / ``depth_scale`` override the Freiburg calibration / 5000; ``max_dt`` is
    the association window in seconds; ``undistort`` remaps colour (bilinear) and depth
    (nearest) with the calibration's distortion coefficients; ``max_depth`` (metres) marks
    farther depth invalid; ``default_intrinsics`` allows the ROS default camera where the
    folder names none (see the module docstring).
    """

    kind = "tum"

    def __init__(
        self,
        root: PathLike,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_dt: float = TUM_MAX_DT,
        undistort: bool = False,
        max_depth: float | None = None,
        default_intrinsics: bool = False,
    ) -> None:
        root = require_dir(root)
        rgb_t, rgb_f = read_tum_file_list(root / "rgb.txt")
        dep_t, dep_f = read_tum_file_list(root / "depth.txt")
        gt_path = root / "groundtruth.txt"
        if gt_path.is_file():
            gt_t, gt_T = read_tum_trajectory(gt_path)
        else:
            log.warning("%s: no groundtruth.txt, frames have no ground-truth pose", root)
            gt_t, gt_T = np.zeros(0), np.zeros((0, 4, 4))
        pairs = associate(rgb_t, dep_t, max_dt)
        if not pairs:
            raise DatasetError(f"{root}: no colour/depth pairs within {max_dt} s")
        present = [
            (i, j) for i, j in pairs if (root / rgb_f[i]).is_file() and (root / dep_f[j]).is_file()
        ]
        self.dropped_frames = len(pairs) - len(present)
        log_dropped(root, self.dropped_frames, "image files listed but absent")
        if not present:
            raise FileNotFoundError(
                f"{root}: none of the {len(pairs)} associated images exist (e.g. "
                f"{root / rgb_f[pairs[0][0]]})"
            )
        rgb_idx = np.array([i for i, _ in present])
        gt_idx = nearest_within(rgb_t[rgb_idx], gt_t, max_dt)
        self.freiburg = freiburg_camera(root)
        camera_file = find_camera_file(root)
        if intrinsics is None and camera_file is not None:
            intrinsics = read_camera_file(camera_file, image_size(root / dep_f[present[0][1]]))
            log.info("%s: camera from %s", root, camera_file.name)
        elif intrinsics is None and self.freiburg is not None:
            intrinsics = FREIBURG_INTRINSICS[self.freiburg]
        elif intrinsics is None:
            if not default_intrinsics:
                raise DatasetError(
                    f"{root}: no camera calibration: the folder names no Freiburg camera (fr1/fr2/fr3) "
                    "and holds no camera.yaml / intrinsics.txt; give the intrinsics (nis-slam run "
                    "--intrinsics fx,fy,cx,cy) or ask for the ROS default Kinect camera (--default-intrinsics)"
                )
            log.warning("%s: no camera named; ROS default intrinsics %s", root, TUM_DEFAULT_INTRINSICS)
            intrinsics = TUM_DEFAULT_INTRINSICS
        super().__init__(
            root,
            name=root.name,
            intrinsics=intrinsics,
            depth_scale=TUM_DEPTH_SCALE if depth_scale is None else depth_scale,
            timestamps=rgb_t[rgb_idx],
            color_paths=[root / rgb_f[i] for i, _ in present],
            depth_paths=[root / dep_f[j] for _, j in present],
            poses_gt=[gt_T[k] if k >= 0 else None for k in gt_idx],
            max_depth=max_depth,
            undistort=undistort,
        )
        self.depth_timestamps = dep_t[[j for _, j in present]]
