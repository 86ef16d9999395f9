"""Shared scenes for the core tests, and the real sequences of ../shared/data."""

from pathlib import Path

import numpy as np
import pytest

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mapping import KeyframeInput

CAM = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def make_wall_frame(index: int, tx: float) -> KeyframeInput:
    """A camera at (tx, 0, 0) looking down +z at the plane z = 1.5 + 0.2 x (world metres)."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    x_dir = (u - CAM.cx) / CAM.fx
    depth = (1.5 + 0.2 * tx) / (1.0 - 0.2 * x_dir)  # ray (tx + z*x_dir, ., z) meets the plane
    wx = tx + depth * x_dir
    wy = depth * (v - CAM.cy) / CAM.fy
    color = np.stack([0.5 + 0.4 * np.sin(8 * wx), 0.5 + 0.4 * np.cos(6 * wy), 0.5 + 0 * wx], -1)
    pose = np.eye(4)
    pose[0, 3] = tx
    labels = (wx > 0).astype(np.int64)
    sem = np.eye(2, dtype=np.float32)[labels]
    return KeyframeInput(index, (color * 255).astype(np.uint8), depth.astype(np.float32), pose, sem_prob=sem)



@pytest.fixture(scope="session")
def wall():
    """(camera, frame factory) of the analytic tilted-wall scene."""
    return CAM, make_wall_frame


SHARED_DATA = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data").resolve()


def shared_folder(*parts: str) -> Path:
    """A folder of ../shared/data (the repository's sibling), or skip saying it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.is_dir():
        pytest.skip(f"shared dataset folder not present: {path}")
    return path


@pytest.fixture
def fr2_desk() -> Path:
    return shared_folder("tum_fr2_desk_first50", "rgbd_dataset_freiburg2_desk")


@pytest.fixture
def fr1_desk() -> Path:
    return shared_folder("tum_fr1_desk_9frames", "rgbd_dataset_freiburg1_desk")


@pytest.fixture
def redkitchen() -> Path:
    return shared_folder("7scenes_redkitchen_150-199_png")
