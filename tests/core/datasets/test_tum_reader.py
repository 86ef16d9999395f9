"""TUM RGB-D reader on the shared real sequences and on small fakes."""

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from nis_slam_core import geometry as g
from nis_slam_core.datasets import (
    FREIBURG_INTRINSICS,
    DatasetError,
    Intrinsics,
    TumSequence,
    associate,
    open_sequence,
    read_tum_trajectory,
    undistorted,
)
from nis_slam_core.datasets import base as dataset_base


def test_fr2_desk_intrinsics_scale_and_pose_association(fr2_desk: Path):
    seq = TumSequence(fr2_desk)
    assert len(seq) == 50 and seq.freiburg == 2 and seq.dropped_frames == 0
    assert seq.intrinsics == FREIBURG_INTRINSICS[2]
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == (
        520.9,
        521.0,
        325.1,
        249.7,
    )
    assert seq.depth_scale == 5000.0
    assert seq.timestamps[0] == pytest.approx(1311868164.363181)
    assert np.all(np.diff(seq.timestamps) > 0)
    assert np.all(np.abs(seq.depth_timestamps - seq.timestamps) < 0.02)
    # each frame's pose is the groundtruth row nearest its rgb timestamp
    gt_t, gt_T = read_tum_trajectory(fr2_desk / "groundtruth.txt")
    for i in (0, 17, 49):
        k = np.argmin(np.abs(gt_t - seq.timestamps[i]))
        np.testing.assert_allclose(seq.poses_gt[i], gt_T[k])
    # first groundtruth row; pose_to_tum returns the qw >= 0 sign of the same rotation
    np.testing.assert_allclose(
        g.pose_to_tum(seq.poses_gt[0]),
        [-0.1546, -1.4445, 1.4773, -0.6529, 0.5483, -0.3248, 0.4095],
        atol=2e-4,
    )
    f = seq[3]
    assert f.index == 3 and f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    raw = cv2.imread(str(seq.frame_files(3)[1]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(f.depth, raw / 5000.0, rtol=1e-6)
    assert np.all((f.depth == 0) == (raw == 0)) and 0.5 < (f.depth > 0).mean() < 0.9
    assert f.labels_gt is None
    # colour is RGB, not OpenCV's BGR
    bgr = cv2.imread(str(seq.frame_files(3)[0]))
    np.testing.assert_array_equal(f.color, bgr[..., ::-1])


def test_fr2_desk_ground_truth_is_camera_to_world(fr2_desk: Path, dsutil):
    seq = TumSequence(fr2_desk, undistort=True)
    assert not seq.intrinsics.has_distortion
    f0, f10 = seq[0], seq[10]
    res = dsutil.reprojection_residual(f0, f10, seq.intrinsics)
    f10_identity = type(f10)(**{**f10.__dict__, "pose_gt": f0.pose_gt})
    assert res < 0.01 < dsutil.reprojection_residual(f0, f10_identity, seq.intrinsics)


def test_undistorted_reopens_distorted_tum_only(fr2_desk: Path, redkitchen: Path):
    raw = open_sequence(fr2_desk)
    seq = undistorted(raw)
    assert raw.intrinsics.has_distortion and seq.intrinsics == TumSequence(fr2_desk, undistort=True).intrinsics
    np.testing.assert_array_equal(seq[3].color, TumSequence(fr2_desk, undistort=True)[3].color)
    pinhole = open_sequence(redkitchen)
    assert undistorted(pinhole) is pinhole


def test_fr1_desk_drops_listed_but_absent_frames(fr1_desk: Path):
    seq = open_sequence(fr1_desk)
    assert isinstance(seq, TumSequence) and len(seq) == 9
    assert seq.dropped_frames > 500  # rgb.txt lists all 613 frames of the sequence
    assert seq.intrinsics.fx == 517.3 and seq.intrinsics.fy == 516.5
    assert seq.intrinsics.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    assert all(p is not None for p in seq.poses_gt)
    assert seq.timestamps[0] == pytest.approx(1305031453.359684)
    assert seq[-1].index == 8
    with pytest.raises(IndexError):
        seq[9]


def test_associate_greedy_closest_first_within_window():
    rgb = np.array([0.0, 0.033, 0.066, 0.2])
    dep = np.array([0.010, 0.030, 0.039, 0.5])
    # 0.033 takes 0.030 (closest); 0.0 takes 0.010; 0.066 has nothing within 0.02; 0.2 none
    assert associate(rgb, dep, 0.02) == [(0, 0), (1, 1)]
    assert associate(rgb, dep, 0.02, offset=0.5) == []
    assert associate(rgb, dep, 0.02, offset=-0.5) == [(0, 3)]
    assert associate(np.array([1.0]), np.array([1.0199])) == [(0, 0)]
    assert associate(np.array([1.0]), np.array([1.0201])) == []


def make_fake_tum(dsutil, root: Path, n: int = 3, size=(64, 48)) -> Path:
    w, h = size
    root.mkdir(parents=True)
    rgb_lines, dep_lines, gt_lines = ["# color images"], ["# depth maps"], ["# gt"]
    for i in range(n):
        t = 100.0 + i / 30
        dsutil.write_color(root / "rgb" / f"{t:.6f}.png", w, h, seed=i)
        raw = np.full((h, w), 5000 * (1 + i), np.uint16)
        raw[0, 0] = 0
        dsutil.write_depth(root / "depth" / f"{t + 0.005:.6f}.png", raw)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        if i != 1:  # frame 1 has no ground truth within 0.02 s
            gt_lines.append(f"{t + 0.001:.4f} {i} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(dep_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def test_fake_tum_overrides_missing_gt_and_laziness(tmp_path: Path, monkeypatch, dsutil):
    root = make_fake_tum(dsutil, tmp_path / "rgbd_dataset_freiburg3_fake")
    K = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    reads = []
    real_imread = cv2.imread
    monkeypatch.setattr(dataset_base.cv2, "imread", lambda *a: reads.append(a) or real_imread(*a))
    seq = TumSequence(root, intrinsics=K, depth_scale=1000.0)
    assert reads == []  # nothing loaded until a frame is asked for
    assert seq.freiburg == 3 and seq.intrinsics == K and seq.depth_scale == 1000.0
    assert seq.poses_gt[1] is None and seq.poses_gt[2][0, 3] == 2.0
    f = seq[2]
    assert len(reads) == 2
    assert f.depth[0, 0] == 0 and f.depth[1, 1] == pytest.approx(15.0)


def test_wrong_image_size_is_a_clear_error(tmp_path: Path, dsutil):
    root = make_fake_tum(dsutil, tmp_path / "rgbd_dataset_freiburg1_fake")
    seq = TumSequence(root)  # Freiburg 1 intrinsics are for 640x480, the images are 64x48
    with pytest.raises(DatasetError, match=r"64x48 but the intrinsics are for 640x480.*\.png"):
        seq[0]


def test_missing_and_unreadable_files_are_clear_errors(tmp_path: Path, dsutil):
    with pytest.raises(FileNotFoundError, match="not_there"):
        TumSequence(tmp_path / "not_there")
    root = make_fake_tum(dsutil, tmp_path / "fr2_a")
    (root / "depth.txt").unlink()
    with pytest.raises(FileNotFoundError, match="depth.txt"):
        TumSequence(root)
    root = make_fake_tum(dsutil, tmp_path / "fr2_b")
    bad = sorted((root / "rgb").iterdir())[1]
    bad.write_bytes(b"not a png")
    seq = TumSequence(root, intrinsics=Intrinsics(50, 50, 31.5, 23.5, 64, 48))
    assert seq[0].color.shape == (48, 64, 3)
    with pytest.raises(DatasetError, match=f"cannot decode colour image: .*{bad.name}"):
        seq[1]
    root = make_fake_tum(dsutil, tmp_path / "fr2_c")
    shutil.rmtree(root / "rgb")
    with pytest.raises(FileNotFoundError, match="none of the 3 associated images exist"):
        TumSequence(root)
    root = make_fake_tum(dsutil, tmp_path / "fr2_d")
    with open(root / "groundtruth.txt", "a") as fh:
        fh.write("200.0 1 2 3 0 0 0 0\n")
    with pytest.raises(DatasetError, match=r"groundtruth.txt:\d+: bad trajectory line"):
        TumSequence(root)


def test_a_folder_naming_no_camera_needs_one(tmp_path: Path, dsutil):
    """No Freiburg name and no camera file: an error (a guessed camera gives a wrong map)
    unless the caller asks for the default; camera.yaml / intrinsics.txt beside the images
    and (fx, fy, cx, cy) numbers for the images' size work."""
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.datasets.tum import TUM_DEFAULT_INTRINSICS

    root = make_fake_tum(dsutil, tmp_path / "plain")
    with pytest.raises(DatasetError, match="no camera calibration"):
        TumSequence(root)
    assert TumSequence(root, default_intrinsics=True).intrinsics == TUM_DEFAULT_INTRINSICS
    seq = open_sequence(root, intrinsics=(50, 51, 31.5, 23.5))
    assert seq.intrinsics == Intrinsics(50, 51, 31.5, 23.5, 64, 48) and seq[0].color.shape == (48, 64, 3)
    (root / "intrinsics.txt").write_text("50 0 31.5\n0 52 23.5\n0 0 1\n")
    assert TumSequence(root).intrinsics == Intrinsics(50, 52, 31.5, 23.5, 64, 48)
    (root / "camera.yaml").write_text("fx: 49\nfy: 49\ncx: 32\ncy: 24\ndistortion: [0.1, 0, 0, 0, 0]\n")
    seq = TumSequence(root)
    assert seq.intrinsics == Intrinsics(49, 49, 32, 24, 64, 48, (0.1, 0, 0, 0, 0))
    (root / "camera.yaml").write_text("fx: 49\n")
    with pytest.raises(DatasetError, match=r"camera.yaml: not a camera file \(KeyError"):
        TumSequence(root)
    (root / "camera.yaml").unlink()
    (root / "intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"intrinsics.txt: not a camera file .*expected 4 numbers"):
        TumSequence(root)
