"""Every shipped per-dataset config loads against the typed schema."""

from pathlib import Path

import pytest

from nis_slam_core.config import load_config

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))


def test_there_are_configs():
    assert {p.stem for p in CONFIGS} >= {"replica", "scannet", "tum", "7scenes", "synthetic"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_loads(path):
    cfg = load_config(path)
    assert cfg.tracking.iterations > 0 and cfg.mapping.iterations > 0
