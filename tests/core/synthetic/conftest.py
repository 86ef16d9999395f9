"""A small generated scene shared by the synthetic-scene tests."""

import pytest

from nis_slam_core.synthetic import generate_scene

SMALL = dict(n_frames=30, width=160, height=120, texture_size=128, mesh_max_edge=0.25)


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory):
    """(path, GeneratedScene) of a 160x120, 30-frame scene with seed 3."""
    path = tmp_path_factory.mktemp("synthetic") / "scene_seed3"
    return path, generate_scene(path, seed=3, **SMALL)
