"""Round trips and conventions of nis_slam_core.geometry."""

import numpy as np
import pytest
import torch

from nis_slam_core import geometry as g

torch.set_num_threads(1)


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return g.quat_to_rotmat(q)


def test_quat_known_values_tum_order():
    # 90 degrees about z: qx qy qz qw = 0 0 sin45 cos45
    s = np.sqrt(0.5)
    R = g.quat_to_rotmat([0.0, 0.0, s, s])
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rotmat([0, 0, 0, 1.0]), np.eye(3), atol=1e-15)
    # non-unit input is normalised
    np.testing.assert_allclose(g.quat_to_rotmat([0, 0, 0, 3.0]), np.eye(3), atol=1e-15)


def test_quat_rotmat_round_trip_including_180_degrees():
    R = random_rotations(500)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    q = g.rotmat_to_quat(R)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(g.quat_to_rotmat(q), R, atol=1e-12)
    # 180-degree rotations about each axis and a diagonal (trace = -1: the hard case)
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        R180 = g.so3_exp(np.pi * axis)
        np.testing.assert_allclose(g.quat_to_rotmat(g.rotmat_to_quat(R180)), R180, atol=1e-12)
        np.testing.assert_allclose(g.rotation_angle(R180), np.pi, atol=1e-9)


def test_quat_rejects_zero_and_nan():
    with pytest.raises(ValueError):
        g.quat_to_rotmat([0, 0, 0, 0.0])
    with pytest.raises(ValueError):
        g.quat_to_rotmat([np.nan, 0, 0, 1.0])


def test_tum_pose_round_trip():
    rng = np.random.default_rng(1)
    T = g.make_pose(random_rotations(50, 1), rng.normal(size=(50, 3)))
    tum = g.pose_to_tum(T)
    assert tum.shape == (50, 7)
    np.testing.assert_allclose(g.tum_to_pose(tum), T, atol=1e-12)
    with pytest.raises(ValueError):
        g.tum_to_pose(np.ones(6))


def test_so3_exp_log_round_trip_and_small_angles():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(200, 3))
    w *= (rng.uniform(0, np.pi - 1e-3, 200) / np.linalg.norm(w, axis=1))[:, None]
    np.testing.assert_allclose(g.so3_log(g.so3_exp(w)), w, atol=1e-9)
    tiny = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(g.so3_log(g.so3_exp(tiny)), tiny, atol=1e-15)
    np.testing.assert_allclose(g.so3_exp(np.zeros(3)), np.eye(3))


def test_so3_exp_torch_matches_numpy_and_is_differentiable_at_zero():
    w = np.random.default_rng(3).normal(size=(20, 3))
    np.testing.assert_allclose(g.so3_exp(torch.from_numpy(w)).numpy(), g.so3_exp(w), atol=1e-12)
    w0 = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    g.so3_exp(w0).sum().backward()
    assert torch.all(torch.isfinite(w0.grad))
    Rt = g.quat_to_rotmat(torch.tensor([0.1, -0.2, 0.3, 0.9], dtype=torch.float64))
    np.testing.assert_allclose(Rt.numpy(), g.quat_to_rotmat([0.1, -0.2, 0.3, 0.9]), atol=1e-12)


def test_invert_and_transform_points():
    rng = np.random.default_rng(4)
    T = g.make_pose(random_rotations(1, 4)[0], rng.normal(size=3))
    np.testing.assert_allclose(T @ g.invert_pose(T), np.eye(4), atol=1e-12)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(
        g.transform_points(g.invert_pose(T), g.transform_points(T, p)), p, atol=1e-12
    )
    Tt = torch.from_numpy(T)
    np.testing.assert_allclose(g.invert_pose(Tt).numpy(), g.invert_pose(T), atol=1e-12)
    np.testing.assert_allclose(
        g.transform_points(Tt, torch.from_numpy(p)).numpy(), g.transform_points(T, p)
    )
    bad = T.copy()
    bad[0, 0] += 0.1
    assert g.is_rigid_transform(T) and not g.is_rigid_transform(bad)
    assert not g.is_rigid_transform(np.full((4, 4), np.inf))


def test_pixel_ray_project_round_trip_opencv_convention():
    K = g.Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)
    d = g.ray_directions_grid(K)
    assert d.shape == (480, 640, 3)
    np.testing.assert_allclose(d[..., 2], 1.0)
    # the principal point's ray is the optical axis; +u is +x, +v is +y (down)
    np.testing.assert_allclose(g.ray_directions(K, 319.5, 239.5), [0, 0, 1])
    assert g.ray_directions(K, 400.0, 239.5)[0] > 0 and g.ray_directions(K, 319.5, 300.0)[1] > 0
    depth = np.random.default_rng(5).uniform(0.5, 4.0, (480, 640))
    pts = g.backproject_depth(depth, K)
    uv, z = g.project_points(pts, K)
    u, v = g.pixel_grid(640, 480)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    np.testing.assert_allclose(z, depth)
    unit = g.ray_directions(K, torch.tensor([0.0, 639.0]), torch.tensor([0.0, 479.0]), True)
    np.testing.assert_allclose(torch.linalg.norm(unit, dim=-1).numpy(), 1.0)
    with pytest.raises(ValueError):
        g.backproject_depth(depth[:10], K)


def test_camera_rays_world_and_look_at():
    T = g.look_at_pose([1.0, 2.0, 1.5], [4.0, 2.0, 1.5])
    assert g.is_rigid_transform(T)
    # camera z looks along +x world, camera y (down) is world -z
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)
    o, d = g.camera_rays_world(T, np.array([[0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(o + d, [[3.0, 2.0, 1.5]], atol=1e-12)
    with pytest.raises(ValueError):
        g.look_at_pose([0, 0, 0], [0, 0, 1])


def test_intrinsics_resize_and_validation():
    K = g.Intrinsics(1170.0, 1170.0, 647.5, 483.5, 1296, 968)
    half = K.resized(648, 484)
    assert half.fx == 585.0 and half.cx == pytest.approx(323.5) and half.cy == pytest.approx(241.5)
    np.testing.assert_allclose(K.K, [[1170, 0, 647.5], [0, 1170, 483.5], [0, 0, 1]])
    assert g.Intrinsics.from_matrix(K.K, 1296, 968) == K
    assert not K.has_distortion
    assert g.Intrinsics(1, 1, 0, 0, 2, 2, (0.1, 0, 0, 0)).has_distortion
    for bad in ((0, 1, 0, 0, 2, 2), (1, 1, np.nan, 0, 2, 2), (1, 1, 0, 0, 0, 2)):
        with pytest.raises(ValueError):
            g.Intrinsics(*bad)


def test_backproject_pixels_inverts_project_points_in_numpy_and_torch():
    K = g.Intrinsics(fx=500.0, fy=480.0, cx=319.5, cy=239.5, width=640, height=480)
    rng = np.random.default_rng(3)
    u, v, z = rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(0.3, 6.0, 50)
    pts = g.backproject_pixels(K, u, v, z)
    assert pts.shape == (50, 3)
    np.testing.assert_allclose(pts[:, 2], z)
    uv, depth = g.project_points(pts, K)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-9)
    np.testing.assert_allclose(depth, z)
    t = g.backproject_pixels(K, torch.from_numpy(u), torch.from_numpy(v), torch.from_numpy(z))
    np.testing.assert_allclose(t.numpy(), pts)
    grid = g.backproject_pixels(K, *g.pixel_grid(4, 3), np.full((3, 4), 2.0))  # image-shaped input
    assert grid.shape == (3, 4, 3) and np.allclose(grid[..., 2], 2.0)


def test_one_rotation_to_quaternion_is_the_batched_result():
    """The float path for a single [3,3] (every published pose) and the array path agree,
    180-degree turns and the identity included."""
    from scipy.spatial.transform import Rotation

    from nis_slam_core.geometry import rotmat_to_quat

    rs = np.concatenate([Rotation.random(500, random_state=4).as_matrix(),
                         np.stack([np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)])])
    batched = rotmat_to_quat(rs)
    np.testing.assert_array_equal(np.stack([rotmat_to_quat(r) for r in rs]), batched)
    assert np.all(batched[:, 3] >= 0) and np.allclose(np.linalg.norm(batched, axis=1), 1.0)
