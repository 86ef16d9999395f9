import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nis_slam_core.eval.ate import (
    Alignment,
    Trajectory,
    align_umeyama,
    associate,
    ate_from_positions,
    evaluate_ate,
    evaluate_rpe,
    read_tum_trajectory,
    rpe_from_poses,
    to_cm,
    write_tum_trajectory,
)


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    return poses


def rigid(seed=1, scale=1.0):
    rng = np.random.default_rng(seed)
    return Alignment(Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 3, scale)


def test_tum_round_trip(tmp_path):
    poses = random_poses(50)
    stamps = 1305031102.0 + np.arange(50) * 0.033
    path = tmp_path / "traj.txt"
    write_tum_trajectory(path, Trajectory(stamps, poses))
    back = read_tum_trajectory(path)
    np.testing.assert_allclose(back.timestamps, stamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, poses, atol=1e-8)
    # Quaternion order is x y z w (scalar last), as TUM.
    first = path.read_text().splitlines()[1].split()
    q = Rotation.from_matrix(poses[0, :3, :3]).as_quat()
    q = q if q[3] >= 0 else -q
    np.testing.assert_allclose([float(x) for x in first[4:]], q, atol=1e-8)


def test_tum_file_quaternion_convention(tmp_path):
    path = tmp_path / "rot.txt"
    s, c = np.sin(np.pi / 4), np.cos(np.pi / 4)
    path.write_text(f"0.5 1 2 3 0 0 {s} {c}\n")  # 90 degrees about z, scalar last
    traj = read_tum_trajectory(path)
    np.testing.assert_allclose(traj.poses[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(traj.positions[0], [1, 2, 3])
    # 180-degree rotations (trace -1) survive a write/read round trip.
    flip = np.eye(4)
    flip[:3, :3] = np.diag([1.0, -1.0, -1.0])
    write_tum_trajectory(path, Trajectory([0.0], flip[None]))
    np.testing.assert_allclose(read_tum_trajectory(path).poses[0], flip, atol=1e-9)


def test_read_tum_comments_unsorted_and_bad_rows(tmp_path, caplog):
    path = tmp_path / "t.txt"
    path.write_text(
        "# ground truth\n\n"
        "2.0 1 0 0 0 0 0 1\n"
        "1.0,0,0,0,0,0,0,2\n"  # commas, unnormalised quaternion
        "3.0 nan 0 0 0 0 0 1\n"
        "4.0 0 0 0 0 0 0 0\n"
    )
    with caplog.at_level(logging.WARNING):
        traj = read_tum_trajectory(path)
    assert "dropped 2 poses" in caplog.text
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0])
    np.testing.assert_allclose(traj.poses[0], np.eye(4))
    np.testing.assert_allclose(traj.positions[1], [1, 0, 0])
    path.write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="expected 8 values"):
        read_tum_trajectory(path)
    path.write_text("1.0 0 0 0 0 0 0 x\n")
    with pytest.raises(ValueError, match=":1:"):
        read_tum_trajectory(path)


def test_associate_greedy_one_to_one():
    a = [0.0, 1.0, 2.0, 3.0]
    b = [0.01, 1.5, 2.005, 2.01, 3.03]
    ia, ib = associate(a, b, max_difference=0.02)
    np.testing.assert_array_equal(ia, [0, 2])
    np.testing.assert_array_equal(ib, [0, 2])  # 2.005 is closer than 2.01
    ia, ib = associate(a, b, max_difference=0.05)
    np.testing.assert_array_equal(ia, [0, 2, 3])
    np.testing.assert_array_equal(ib, [0, 2, 4])
    # Two estimates near one GT stamp: only the closest gets it.
    ia, ib = associate([1.0, 1.01], [1.008], max_difference=0.02)
    np.testing.assert_array_equal(ia, [1])
    # Offset is added to the second list.
    ia, ib = associate([10.0, 11.0], [0.0, 1.0], max_difference=0.01, offset=10.0)
    np.testing.assert_array_equal(ib, [0, 1])


def test_umeyama_recovers_known_transform():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(100, 3))
    t = rigid(seed=4)
    al = align_umeyama(src, t.apply(src))
    np.testing.assert_allclose(al.rotation, t.rotation, atol=1e-10)
    np.testing.assert_allclose(al.translation, t.translation, atol=1e-10)
    assert al.scale == 1.0
    ts = rigid(seed=5, scale=2.5)
    al = align_umeyama(src, ts.apply(src), with_scale=True)
    assert al.scale == pytest.approx(2.5)
    np.testing.assert_allclose(al.apply(src), ts.apply(src), atol=1e-9)
    # A mirrored target still gives a proper rotation.
    al = align_umeyama(src, src * np.array([1, 1, -1]))
    assert np.linalg.det(al.rotation) == pytest.approx(1.0)


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(ValueError, match="at least 3"):
        align_umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(10.0), [1, 2, 3])
    with pytest.raises(ValueError, match="collinear"):
        align_umeyama(line, line + 1)
    pts = np.random.default_rng(0).normal(size=(5, 3))
    bad = pts.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        align_umeyama(pts, bad)


def test_ate_hand_computed_noise_under_rigid_transform():
    # Square in z=0 with +-d z-noise in a saddle pattern: the best alignment is the known
    # transform itself, so every error is exactly d.
    d = 0.02
    gt = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]])
    noisy = gt + np.array([[0, 0, d], [0, 0, -d], [0, 0, d], [0, 0, -d]])
    est = rigid(seed=7).apply(noisy)  # estimate lives in another world frame
    res = ate_from_positions(est, gt)
    assert res.rmse == pytest.approx(d, abs=1e-12)
    assert res.mean == pytest.approx(d) and res.max == pytest.approx(d)
    assert res.median == pytest.approx(d) and res.min == pytest.approx(d)
    assert res.rmse_cm == pytest.approx(2.0) and to_cm(0.0123) == pytest.approx(1.23)
    assert res.as_report()["ate_rmse_cm"] == pytest.approx(2.0)
    assert res.num_pairs == 4 and res.errors.shape == (4,)


def test_ate_random_noise_and_flags():
    rng = np.random.default_rng(11)
    gt = np.cumsum(rng.normal(scale=0.05, size=(3000, 3)), axis=0)
    sigma = 0.01
    est = rigid(seed=12).apply(gt + rng.normal(scale=sigma, size=gt.shape))
    res = ate_from_positions(est, gt)
    assert res.rmse == pytest.approx(sigma * np.sqrt(3), rel=0.05)
    # Without alignment a known offset is the error.
    off = ate_from_positions(gt + [0.03, 0.04, 0.0], gt, align=False)
    assert off.rmse == pytest.approx(0.05)
    # A scaled estimate: zero error with scale alignment, not without (the paper's default).
    scaled = 2.0 * gt
    assert ate_from_positions(scaled, gt, with_scale=True).rmse == pytest.approx(0.0, abs=1e-9)
    assert ate_from_positions(scaled, gt).rmse > 0.1
    with pytest.raises(ValueError):
        ate_from_positions(gt[:5], gt[:4])


def test_evaluate_ate_with_timestamps():
    gt_poses = random_poses(40, seed=2)
    stamps = np.arange(40) * 0.1
    t = rigid(seed=9)
    est_poses = t.apply_poses(gt_poses)
    # Estimate has a small clock jitter and misses the first frames.
    est = Trajectory(stamps[5:] + 0.004, est_poses[5:])
    res = evaluate_ate(est, Trajectory(stamps, gt_poses), max_difference=0.01)
    assert res.num_pairs == 35 and res.rmse == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="no timestamps matched"):
        evaluate_ate(est, Trajectory(stamps + 100, gt_poses))


def test_rpe_hand_computed():
    n = 10
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n) * 0.1  # straight line along x
    # A global rigid transform leaves RPE at zero.
    res = rpe_from_poses(rigid(seed=3).apply_poses(gt), gt)
    assert res.trans_rmse == pytest.approx(0.0, abs=1e-12) and res.rot_rmse == pytest.approx(0.0, abs=1e-7)
    # One extra 5 cm jump between frames 4 and 5, then consistent: one relative error of 5 cm.
    est = gt.copy()
    est[5:, 1, 3] += 0.05
    res = rpe_from_poses(est, gt, delta=1)
    assert res.num_pairs == n - 1
    assert res.trans_max == pytest.approx(0.05)
    assert np.count_nonzero(res.trans_errors > 1e-12) == 1
    assert res.trans_rmse == pytest.approx(np.sqrt(0.05**2 / (n - 1)))
    # A 10-degree yaw jump gives a 10-degree rotational error.
    est = gt.copy()
    est[5:, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    res = rpe_from_poses(est, gt, delta=2)
    assert np.degrees(res.rot_max) == pytest.approx(10.0)
    assert res.as_report()["rpe_rot_rmse_deg"] > 0
    with pytest.raises(ValueError):
        rpe_from_poses(gt[:2], gt[:2], delta=2)


def test_evaluate_rpe_associates():
    gt = random_poses(20, seed=5)
    stamps = np.arange(20) * 1.0
    res = evaluate_rpe(Trajectory(stamps, gt), Trajectory(stamps + 0.001, gt), delta=3)
    assert res.num_pairs == 17 and res.trans_max == pytest.approx(0.0, abs=1e-9)
