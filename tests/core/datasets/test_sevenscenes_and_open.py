"""7-Scenes reader on the shared redkitchen frames; open_sequence kind inference and errors."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from nis_slam_core.datasets import (
    READERS,
    DatasetError,
    SevenScenesSequence,
    TumSequence,
    detect_kind,
    open_sequence,
    sanitize_depth,
)


def test_redkitchen_intrinsics_scale_invalid_depth_and_poses(redkitchen: Path, dsutil):
    seq = open_sequence(redkitchen)
    assert isinstance(seq, SevenScenesSequence) and len(seq) == 50
    assert seq.frame_ids[0] == 150 and seq.frame_ids[-1] == 199
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (585, 585, 320, 240, 640, 480)
    assert seq.depth_scale == 1000.0
    np.testing.assert_allclose(
        seq.poses_gt[0][0], [0.70352107, 0.31905547, -0.63492483, -0.91287065], atol=1e-8
    )
    # a frame with 65535 (= invalid) depth pixels: they come out as 0
    raws = [cv2.imread(str(seq.frame_files(i)[1]), cv2.IMREAD_UNCHANGED) for i in range(len(seq))]
    i = next(i for i, r in enumerate(raws) if np.any(r == 65535))
    f = seq[i]
    assert np.all(f.depth[raws[i] == 65535] == 0)
    ok = (raws[i] != 65535) & (raws[i] != 0)
    np.testing.assert_allclose(f.depth[ok], raws[i][ok] / 1000.0, rtol=1e-6)
    assert f.depth.max() < 10.0
    # GT is camera-to-world: moving frame 0's points into frame 10 agrees with its depth
    res = dsutil.reprojection_residual(seq[0], seq[10], k)
    assert res < 0.03


def test_open_sequence_infers_kind_and_descends_into_single_subfolder(fr2_desk: Path):
    kind, path = detect_kind(fr2_desk.parent)
    assert kind == "tum" and path == fr2_desk
    seq = open_sequence(fr2_desk.parent, max_depth=2.0)
    assert isinstance(seq, TumSequence) and seq[0].depth.max() <= 2.0
    assert set(READERS) == {"tum", "replica", "scannet", "7scenes", "synthetic"}


def test_open_sequence_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="dataset folder not found"):
        open_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a recognised dataset folder"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(ValueError, match="unknown dataset kind"):
        open_sequence(tmp_path / "empty", kind="kitti")
    with pytest.raises(FileNotFoundError, match="rgb.txt"):
        open_sequence(tmp_path / "empty", kind="tum")
    for name in ("a", "b"):
        (tmp_path / "two" / name).mkdir(parents=True)
        (tmp_path / "two" / name / "frame-000000.color.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="several datasets"):
        open_sequence(tmp_path / "two")


def test_sanitize_depth_masks_nan_inf_negative_and_far():
    d = np.array([[np.nan, np.inf, -np.inf], [-1.0, 0.0, 2.0], [5.0, 9.0, 1e-3]])
    out = sanitize_depth(d, max_depth=8.0)
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, [[0, 0, 0], [0, 0, 2], [5, 0, np.float32(1e-3)]])
    assert sanitize_depth(d)[2, 1] == 9.0


def test_non_depth_image_is_rejected(tmp_path: Path, dsutil):
    root = tmp_path / "seq-01"
    dsutil.write_color(root / "frame-000000.color.png", 640, 480)
    dsutil.write_color(root / "frame-000000.depth.png", 640, 480)  # 8-bit RGB, not depth
    np.savetxt(root / "frame-000000.pose.txt", np.eye(4))
    seq = SevenScenesSequence(root)
    with pytest.raises(DatasetError, match="single-channel uint16.*frame-000000.depth.png"):
        seq[0]
