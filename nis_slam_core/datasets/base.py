"""Frame type, the lazy reader base class and the image I/O the dataset readers share."""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator, Sequence
from typing import ClassVar

import cv2
import numpy as np

from nis_slam_core.frames import sanitize_depth
from nis_slam_core.geometry import Intrinsics, is_rigid_transform
from nis_slam_core.undistortion import Undistorter

log = logging.getLogger(__name__)

PathLike = str | os.PathLike


class DatasetError(ValueError):
    """A dataset file or folder that exists but cannot be used: bad format, unreadable image,
    image size not matching the intrinsics, inconsistent metadata."""


@dataclass
class RGBDFrame:
    """One registered RGB-D frame.

    index: position in the sequence (0-based); timestamp: seconds;
    color: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres along the optical axis, 0 where
    invalid (never NaN, inf or negative); pose_gt: (4, 4) float64 camera-to-world (OpenCV
    camera axes) or None where the dataset has none for this frame; labels_gt: (H, W) int32
    class ids or None.
    """

    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    pose_gt: np.ndarray | None
    labels_gt: np.ndarray | None = None


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")


def read_color(path: PathLike) -> np.ndarray:
    """Read a colour image file as (H, W, 3) uint8 RGB (grey or alpha images are converted).
    Raises ``FileNotFoundError`` if absent and ``DatasetError`` if it does not decode."""
    path = Path(path)
    _check_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot decode colour image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: PathLike) -> np.ndarray:
    """Read a single-channel depth image file unchanged: (H, W) uint16 (or float32).
    Raises ``FileNotFoundError`` if absent and ``DatasetError`` if it is not a 1-channel
    16-bit or float image."""
    path = Path(path)
    _check_file(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot decode depth image: {path}")
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.float32):
        raise DatasetError(
            f"depth image must be single-channel uint16 or float32, got {raw.dtype} with shape "
            f"{raw.shape}: {path}"
        )
    return raw


def read_label_image(path: PathLike) -> np.ndarray:
    """Read a single-channel uint8/uint16 class-id image as (H, W) int32."""
    path = Path(path)
    _check_file(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot decode label image: {path}")
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"label image must be single-channel uint8/uint16: {path}")
    return raw.astype(np.int32)


def image_size(path: PathLike) -> tuple[int, int]:
    """``(width, height)`` in pixels of an image file (decoded once, any depth or channels).
    Raises ``FileNotFoundError`` if absent and ``DatasetError`` if it does not decode."""
    path = Path(path)
    _check_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image: {path}")
    return int(img.shape[1]), int(img.shape[0])


CAMERA_FILES = ("camera.yaml", "intrinsics.txt")
"""Camera files a folder may hold beside its images, in the order they are looked for."""


def read_camera_file(path: PathLike, size: tuple[int, int]) -> Intrinsics:
    """The pinhole camera of a camera file; ``size`` (width, height) is the images' size, used
    where the file gives none.

    ``camera.yaml``: ``fx, fy, cx, cy`` in pixels, optional ``width``, ``height`` and
    ``distortion`` (OpenCV ``k1 k2 p1 p2 [k3]``); or the ROS ``camera_calibration`` layout
    (``camera_matrix: {data: [9 numbers]}``, ``image_width``, ``image_height``,
    ``distortion_coefficients: {data: [...]}``). ``intrinsics.txt``: ``fx fy cx cy`` or the 3x3
    camera matrix, whitespace-separated. Raises ``DatasetError`` naming the file when it does
    not parse or its size differs from the images'."""
    import yaml

    path = Path(path)
    _check_file(path)
    try:
        if path.suffix in (".yaml", ".yml"):
            data = yaml.safe_load(path.read_text())
            if not isinstance(data, dict):
                raise ValueError("expected a mapping")
            if "camera_matrix" in data:
                K = np.asarray(data["camera_matrix"]["data"], dtype=np.float64).reshape(3, 3)
                w, h = data.get("image_width", size[0]), data.get("image_height", size[1])
                dist = (data.get("distortion_coefficients") or {}).get("data", ())
                cam = Intrinsics.from_matrix(K, w, h, [float(d) for d in dist])
            else:
                cam = Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
                                 data.get("width", size[0]), data.get("height", size[1]),
                                 tuple(float(d) for d in data.get("distortion", ())))
        else:
            values = np.array(path.read_text().split(), dtype=np.float64)
            if values.size == 9:
                cam = Intrinsics.from_matrix(values.reshape(3, 3), *size)
            elif values.size == 4:
                cam = Intrinsics(*values, *size)
            else:
                raise ValueError(f"expected 4 numbers (fx fy cx cy) or 9 (the 3x3 matrix), got {values.size}")
    except (ValueError, TypeError, KeyError, yaml.YAMLError) as exc:
        raise DatasetError(f"{path}: not a camera file ({type(exc).__name__}: {exc})") from None
    if cam.size != tuple(size):
        raise DatasetError(f"{path}: the camera is for {cam.width}x{cam.height}, the images are {size[0]}x{size[1]}")
    return cam


def find_camera_file(root: Path) -> Path | None:
    """The first of ``CAMERA_FILES`` present in ``root``, or None."""
    return next((root / name for name in CAMERA_FILES if (root / name).is_file()), None)


def read_matrix_file(path: PathLike, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated text matrix of ``shape`` (float64). Non-finite entries are
    kept (callers decide what they mean)."""
    path = Path(path)
    _check_file(path)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"non-numeric value in {path}: {e}") from None
    if values.size != shape[0] * shape[1]:
        raise DatasetError(f"expected {shape[0]}x{shape[1]} numbers in {path}, got {values.size}")
    return values.reshape(shape)


def check_depth_scale(depth_scale: float) -> float:
    """Validate a depth scale (raw units per metre)."""
    scale = float(depth_scale)
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"depth_scale must be a positive finite number, got {depth_scale}")
    return scale


class RGBDSequence(Sequence[RGBDFrame]):
    """A lazily loaded RGB-D sequence: metadata (file names, timestamps, poses) is read when
    the reader is made, images only in ``seq[i]``.

    Attributes: ``name``, ``root`` (Path), ``kind`` (e.g. ``"tum"``), ``intrinsics`` (of the
    frames as returned), ``depth_scale`` (raw depth units per metre), ``timestamps`` ((N,)
    float64 seconds), ``poses_gt`` (list of (4, 4) c2w or None).

    Subclasses parse their layout and call ``__init__`` with per-frame file lists.
    """

    kind: ClassVar[str] = ""

    def __init__(
        self,
        root: Path,
        *,
        name: str,
        intrinsics: Intrinsics,
        depth_scale: float,
        timestamps: Sequence[float],
        color_paths: Sequence[Path],
        depth_paths: Sequence[Path],
        poses_gt: Sequence[np.ndarray | None],
        label_paths: Sequence[Path] | None = None,
        max_depth: float | None = None,
        invalid_depth_raw: Sequence[float] = (),
        undistort: bool = False,
    ) -> None:
        n = len(color_paths)
        if not (len(depth_paths) == len(timestamps) == len(poses_gt) == n):
            raise DatasetError(
                f"{root}: inconsistent metadata ({n} colour, {len(depth_paths)} depth, "
                f"{len(timestamps)} timestamps, {len(poses_gt)} poses)"
            )
        if label_paths is not None and len(label_paths) != n:
            raise DatasetError(f"{root}: {len(label_paths)} label images for {n} frames")
        if n == 0:
            raise DatasetError(f"{root}: no frames found")
        self.root = Path(root)
        self.name = name
        self.depth_scale = check_depth_scale(depth_scale)
        self.max_depth = max_depth
        self._raw_intrinsics = intrinsics
        self._undistorter = None
        if undistort and intrinsics.has_distortion:
            self._undistorter = Undistorter(intrinsics)
            intrinsics = self._undistorter.intrinsics
        self.intrinsics = intrinsics
        self._timestamps = np.asarray(timestamps, dtype=np.float64)
        self._timestamps.setflags(write=False)
        self._color_paths = [Path(p) for p in color_paths]
        self._depth_paths = [Path(p) for p in depth_paths]
        self._label_paths = None if label_paths is None else [Path(p) for p in label_paths]
        self._poses = [None if p is None else np.asarray(p, dtype=np.float64) for p in poses_gt]
        self._invalid_raw = tuple(invalid_depth_raw)

    # ------------------------------------------------------------------ sequence protocol
    def __len__(self) -> int:
        return len(self._color_paths)

    def __getitem__(self, index: int) -> RGBDFrame:  # type: ignore[override]
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        n = len(self)
        i = int(index) + n if index < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"frame {index} out of range for {n} frames")
        color = self._load_color(i)
        depth = self._load_depth(i)
        labels = None
        if self._label_paths is not None:
            labels = read_label_image(self._label_paths[i])
            self._check_size(labels, self._label_paths[i], "label")
        if self._undistorter is not None:
            color, depth = self._undistorter(color, depth)
        pose = self._poses[i]
        return RGBDFrame(
            index=i,
            timestamp=float(self._timestamps[i]),
            color=color,
            depth=depth,
            pose_gt=None if pose is None else pose.copy(),
            labels_gt=labels,
        )

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        k = self.intrinsics
        return (
            f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, "
            f"size={k.width}x{k.height}, depth_scale={self.depth_scale}, root='{self.root}')"
        )

    # ------------------------------------------------------------------ metadata
    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 seconds, read-only."""
        return self._timestamps

    @property
    def poses_gt(self) -> list[np.ndarray | None]:
        """Ground-truth camera-to-world poses, one (4, 4) float64 or None per frame."""
        return [None if p is None else p.copy() for p in self._poses]

    def frame_files(self, index: int) -> tuple[Path, Path]:
        """(colour file, depth file) of frame ``index``."""
        return self._color_paths[index], self._depth_paths[index]

    # ------------------------------------------------------------------ loading
    def _check_size(self, img: np.ndarray, path: Path, what: str) -> None:
        k = self._raw_intrinsics
        if img.shape[:2] != (k.height, k.width):
            raise DatasetError(
                f"{what} image is {img.shape[1]}x{img.shape[0]} but the intrinsics are for "
                f"{k.width}x{k.height}: {path}"
            )

    def _load_color(self, i: int) -> np.ndarray:
        color = read_color(self._color_paths[i])
        self._check_size(color, self._color_paths[i], "colour")
        return color

    def _load_depth(self, i: int) -> np.ndarray:
        raw = read_depth_raw(self._depth_paths[i])
        self._check_size(raw, self._depth_paths[i], "depth")
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        for value in self._invalid_raw:
            depth[raw == value] = 0.0
        return sanitize_depth(depth, self.max_depth)


def require_dir(path: PathLike) -> Path:
    """``Path(path)`` if it is a directory, else ``FileNotFoundError`` naming it."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {p}")
    return p


POSE_RIGID_ATOL = 1e-2
"""Tolerance of the rotation orthonormality check on poses read from files (loose: files
often store rotations with only a few decimals)."""


def valid_pose_or_none(T: np.ndarray) -> np.ndarray | None:
    """``T`` (4, 4) as float64 if it is a finite rigid transform (``POSE_RIGID_ATOL``), else
    None (e.g. ScanNet's ``-inf`` poses for frames where tracking was lost)."""
    T = np.asarray(T, dtype=np.float64)
    return T if is_rigid_transform(T, atol=POSE_RIGID_ATOL) else None


def log_dropped(root: Path, count: int, reason: str) -> None:
    if count:
        log.warning("%s: dropped %d frame(s): %s", root, count, reason)
