"""2-D input vs 3-D field scoring: evaluation frames, the pixel grid, the ignore rules, the picture."""

import numpy as np
import pytest

from nis_slam_core.eval.semantic import semantic_metrics
from nis_slam_core.eval.semantic_views import SemanticEvaluation, eval_frame_indices, eval_grid
from nis_slam_core.geometry import Intrinsics

CAM = Intrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
NAMES = ["wall", "floor", "table"]


def test_eval_frames_spread_over_the_run():
    assert eval_frame_indices(40, 10) == [0, 4, 9, 13, 17, 22, 26, 30, 35, 39]
    assert eval_frame_indices(3, 10) == [0, 1, 2]
    assert eval_frame_indices(0, 10) == [] and eval_frame_indices(5, 0) == []


def test_grid_camera_sees_the_full_resolution_pixels():
    grid = eval_grid(CAM, max_width=80)
    cam = grid.camera
    assert grid.stride == 4 and (cam.width, cam.height) == (80, 60)
    # grid pixel (i, j) is full-resolution pixel (4i + 2, 4j + 2): same ray direction
    i, j = np.array([0, 17, 79]), np.array([0, 31, 59])
    u, v = 4 * i + 2, 4 * j + 2
    assert np.allclose((i - cam.cx) / cam.fx, (u - CAM.cx) / CAM.fx)
    assert np.allclose((j - cam.cy) / cam.fy, (v - CAM.cy) / CAM.fy)
    image = np.arange(240 * 320).reshape(240, 320)
    assert np.array_equal(grid.sample(image)[j, i], image[v, u])
    with pytest.raises(ValueError, match="expected 320x240"):
        grid.sample(np.zeros((60, 80)))
    assert eval_grid(CAM.resized(80, 60)).stride == 1


def _evaluation(n_frames=3):
    rng = np.random.default_rng(0)
    ev = SemanticEvaluation(CAM, NAMES, n_frames, count=10)
    for i in range(n_frames):
        gt = rng.integers(0, 3, (240, 320))
        gt[:8] = 255  # void rows
        depth = np.full((240, 320), 2.0, np.float32)
        depth[:, :16] = 0.0  # no depth in the left columns
        pred = np.where(rng.random((240, 320)) < 0.8, gt, (gt + 1) % 3)
        pred[-4:] = 7  # an id outside the classes = no prediction
        ev.add(i, np.zeros((240, 320, 3), np.uint8), depth, gt, pred, np.eye(4))
    return ev


def test_report_scores_both_on_the_same_valid_pixels():
    ev = _evaluation()
    for v in ev.views:  # stand-in for render(): the field agrees with the ground truth but misses a column
        v.field_3d = v.gt.copy()
        v.hit = np.ones_like(v.gt, bool)
        v.hit[:, -1] = False
        v.field_3d[:, -1] = ev.ignore
    rep = ev.report()
    valid_per_frame = (60 - 2) * (80 - 4)  # void rows and no-depth columns are not scored
    assert rep["frames"] == [0, 1, 2] and rep["pixels"] == 3 * valid_per_frame
    assert rep["resolution"] == "80x60" and rep["stride"] == 4 and rep["poses"] == "ground truth"
    expected = semantic_metrics([v.input_2d for v in ev.views], [v.gt for v in ev.views], 3, 255)
    assert rep["input_2d"]["miou"] == round(expected.miou, 4)
    assert 0.5 < rep["input_2d"]["total_accuracy"] < 0.8  # 80 % right minus the unpredicted rows
    # a pixel without a rendered surface counts as wrong
    assert rep["field_3d"]["total_accuracy"] == round(1 - 1 / 76, 4)
    assert rep["field_3d"]["surface_hit_fraction"] == round(1 - 1 / 76, 4)
    assert set(rep["field_3d"]["class_iou"]) == set(NAMES)


def test_report_and_picture_need_rendered_views():
    ev = _evaluation()
    with pytest.raises(ValueError, match="render them first"):
        ev.report()
    for v in ev.views:
        v.field_3d, v.hit = v.gt.copy(), np.ones_like(v.gt, bool)
    colors = np.array([[200, 0, 0], [0, 200, 0], [0, 0, 200]], np.uint8)
    pic = ev.picture(colors, rows=2, panel_width=160)
    assert pic.dtype == np.uint8 and pic.shape == (22 + 2 * 120, 4 * 160, 3)
    gt_panel = pic[22 + 60, 160 + 20:160 + 140]  # a row of the first shown frame's ground-truth panel
    assert {tuple(c) for c in gt_panel} <= {tuple(c) for c in colors} | {(0, 0, 0), (255, 255, 255)}
