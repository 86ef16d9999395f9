"""The tracker's stress scenes: what each shows (one wall; a wall above a floor; a corridor
whose ends give no depth), the same path and geometry for the textured and plain corridor,
and a plain corridor that has no texture."""

import cv2
import numpy as np
import pytest

from nis_slam_core.datasets import open_sequence
from nis_slam_core.synthetic import CLASS_IDS, generate_scene
from nis_slam_core.synthetic.stress import STRESS_SCENES

SMALL = dict(n_frames=8, width=96, height=72, texture_size=128, mesh_max_edge=0.5)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("stress")
    return {k: open_sequence(generate_scene(root / k, seed=5, stress=k, **SMALL).path) for k in STRESS_SCENES}


def classes(seq) -> set[int]:
    return set(np.unique(np.concatenate([seq[i].labels_gt.ravel() for i in range(len(seq))])).tolist())


def texture(seq) -> float:
    """Median gradient magnitude (grey levels per pixel) over the frames' walls and floor."""
    out = []
    for i in range(len(seq)):
        g = cv2.cvtColor(seq[i].color, cv2.COLOR_RGB2GRAY).astype(np.float32)
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0) / 8, cv2.Sobel(g, cv2.CV_32F, 0, 1) / 8)
        out.append(np.median(mag[seq[i].depth > 0]))
    return float(np.median(out))


def test_each_scene_shows_what_it_is_named_for(scenes):
    assert classes(scenes["wall"]) == {CLASS_IDS["wall"]}
    assert classes(scenes["wall_floor"]) == {CLASS_IDS["wall"], CLASS_IDS["floor"]}
    corridor = scenes["corridor"]
    assert {CLASS_IDS["wall"], CLASS_IDS["floor"], CLASS_IDS["ceiling"]} <= classes(corridor)
    centre = corridor[0].depth[30:42, 42:54]
    # looking down the open corridor: nothing ahead, or beyond the 8 m the configs use
    assert (centre == 0).any() and ((centre == 0) | (centre > 8.0)).mean() > 0.5
    walk = corridor.poses_gt[-1][:3, 3] - corridor.poses_gt[0][:3, 3]
    assert abs(walk[0]) > 5 * np.linalg.norm(walk[1:])  # along its axis


def test_plain_corridor_is_the_textured_one_without_texture(scenes):
    a, b = scenes["corridor"], scenes["corridor_plain"]
    for i in (0, len(a) - 1):
        assert np.allclose(a.poses_gt[i], b.poses_gt[i])
        assert np.array_equal(a[i].depth, b[i].depth)
    assert texture(a) > 3 * texture(b), (texture(a), texture(b))


def test_unknown_stress_scene_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown stress scene"):
        generate_scene(tmp_path / "x", stress="cave", **SMALL)
