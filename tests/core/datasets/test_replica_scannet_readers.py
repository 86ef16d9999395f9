"""Replica (NICE-SLAM layout) and ScanNet (exported layout) readers on tiny fake folders."""

from pathlib import Path

import numpy as np
import pytest

from nis_slam_core import geometry as g
from nis_slam_core.datasets import (
    REPLICA_INTRINSICS,
    DatasetError,
    Intrinsics,
    ReplicaSequence,
    ScanNetSequence,
    open_sequence,
)


def random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return g.make_pose(g.quat_to_rotmat(rng.normal(size=4)), rng.normal(size=3))


def make_replica(dsutil, root: Path, n: int = 3, size=(1200, 680)) -> list[np.ndarray]:
    w, h = size
    poses = [random_pose(i) for i in range(n)]
    for i in range(n):
        dsutil.write_color(root / "results" / f"frame{i:06d}.jpg", w, h, seed=i)
        raw = np.full((h, w), 6553.5 * 2.0, np.uint16)  # 13107 = 2 m
        raw[:10] = 0
        dsutil.write_depth(root / "results" / f"depth{i:06d}.png", raw)
    (root / "traj.txt").write_text(
        "\n".join(" ".join(f"{x:.10e}" for x in T.ravel()) for T in poses) + "\n"
    )
    return poses


def test_replica_layout_intrinsics_scale_poses(tmp_path: Path, dsutil):
    root = tmp_path / "room0"
    poses = make_replica(dsutil, root)
    seq = open_sequence(root)
    assert isinstance(seq, ReplicaSequence) and len(seq) == 3 and seq.name == "room0"
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (600, 600, 599.5, 339.5, 1200, 680)
    assert seq.depth_scale == 6553.5
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])
    f = seq[1]
    np.testing.assert_allclose(f.pose_gt, poses[1], atol=1e-9)
    assert f.color.shape == (680, 1200, 3)
    assert np.all(f.depth[:10] == 0) and np.allclose(f.depth[10:], 13107 / 6553.5)


def test_replica_errors(tmp_path: Path, dsutil):
    root = tmp_path / "short_traj"
    make_replica(dsutil, root, size=(120, 68))
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DatasetError, match="2 poses for 3 frames"):
        ReplicaSequence(root)
    root = tmp_path / "missing_depth"
    make_replica(dsutil, root, size=(120, 68))
    (root / "results" / "depth000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth000001.png"):
        ReplicaSequence(root)
    root = tmp_path / "small"
    make_replica(dsutil, root, size=(120, 68))
    with pytest.raises(DatasetError, match="120x68 but the intrinsics are for 1200x680"):
        ReplicaSequence(root)[0]
    small = REPLICA_INTRINSICS.resized(120, 68)
    assert ReplicaSequence(root, intrinsics=small)[0].color.shape == (68, 120, 3)
    with pytest.raises(FileNotFoundError, match="results"):
        ReplicaSequence(tmp_path)


COLOR_K = np.array([[1170.19, 0, 647.75, 0], [0, 1170.19, 483.75, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
DEPTH_K = np.array([[577.59, 0, 318.91, 0], [0, 578.73, 242.68, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def make_scannet(dsutil, root: Path, n: int = 3, depth_intrinsics: bool = True) -> list:
    poses = []
    for i in range(n):
        dsutil.write_color(root / "color" / f"{i}.jpg", 1296, 968, seed=i)
        raw = np.full((480, 640), 1500, np.uint16)
        raw[:, :5] = 0
        dsutil.write_depth(root / "depth" / f"{i}.png", raw)
        T = random_pose(10 + i)
        if i == 1:
            T = np.full((4, 4), -np.inf)  # ScanNet marks lost-tracking frames with -inf
        poses.append(T)
        (root / "pose").mkdir(parents=True, exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", T)
    (root / "intrinsic").mkdir(parents=True)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", COLOR_K)
    if depth_intrinsics:
        np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", DEPTH_K)
    return poses


def test_scannet_resizes_colour_and_uses_depth_intrinsics(tmp_path: Path, dsutil):
    root = tmp_path / "scene0000_00"
    poses = make_scannet(dsutil, root)
    seq = open_sequence(root)
    assert isinstance(seq, ScanNetSequence) and seq.depth_scale == 1000.0
    assert seq.intrinsics == Intrinsics.from_matrix(DEPTH_K, 640, 480)
    assert seq.color_intrinsics == Intrinsics.from_matrix(COLOR_K, 1296, 968)
    assert seq.poses_gt[1] is None
    np.testing.assert_allclose(seq.poses_gt[2], poses[2], atol=1e-12)
    f = seq[0]
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    assert np.all(f.depth[:, :5] == 0) and np.allclose(f.depth[:, 5:], 1.5)
    assert seq[1].pose_gt is None


def test_scannet_without_depth_intrinsics_scales_colour_ones(tmp_path: Path, dsutil):
    root = tmp_path / "scene0001_00"
    make_scannet(dsutil, root, n=2, depth_intrinsics=False)
    seq = ScanNetSequence(root, depth_scale=500.0)
    expected = Intrinsics.from_matrix(COLOR_K, 1296, 968).resized(640, 480)
    assert seq.intrinsics == expected
    assert seq.intrinsics.fx == pytest.approx(1170.19 * 640 / 1296)
    assert seq[0].depth[0, 10] == pytest.approx(3.0)
    (root / "pose" / "1.txt").unlink()
    with pytest.raises(FileNotFoundError, match="1.txt"):
        ScanNetSequence(root)
