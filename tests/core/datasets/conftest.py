"""Fixtures for the dataset reader tests: fake-layout writers (the shared real sequences are
in tests/core/conftest.py)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

def write_color(path: Path, width: int, height: int, seed: int = 0) -> np.ndarray:
    """Write a cheap-to-encode RGB pattern (differs per seed) and return it as RGB."""
    path.parent.mkdir(parents=True, exist_ok=True)
    v, u = np.mgrid[0:height, 0:width]
    rgb = np.stack([(u + 7 * seed) % 256, (v * 2) % 256, (u + v + 50 * seed) % 256], -1)
    rgb = rgb.astype(np.uint8)
    assert cv2.imwrite(str(path), rgb[..., ::-1].copy())
    return rgb


def write_depth(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw.astype(np.uint16))


def reprojection_residual(f0, f1, K, stride: int = 4) -> float:
    """Median |depth| residual (m) of frame f0's points, moved with the GT poses into f1."""
    from nis_slam_core import geometry as g

    d0 = f0.depth[::stride, ::stride]
    u, v = g.pixel_grid(K.width, K.height)
    u, v = u[::stride, ::stride], v[::stride, ::stride]
    mask = d0 > 0
    p0 = g.ray_directions(K, u[mask], v[mask]) * d0[mask][:, None]
    T = g.invert_pose(f1.pose_gt) @ f0.pose_gt
    uv, z = g.project_points(g.transform_points(T, p0), K)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (z > 0) & (ui >= 0) & (ui < K.width) & (vi >= 0) & (vi < K.height)
    d1 = f1.depth[vi[ok], ui[ok]]
    res = np.abs(d1 - z[ok])[d1 > 0]
    return float(np.median(res))


@pytest.fixture
def dsutil():
    """Helper functions for the tests (``--import-mode=importlib`` cannot import conftest)."""
    from types import SimpleNamespace

    return SimpleNamespace(
        write_color=write_color,
        write_depth=write_depth,
        reprojection_residual=reprojection_residual,
    )
