"""Point-to-plane association against a depth frame: signed distances along the right
normals, no match off the image, at depth edges or beyond the distance limit."""

import numpy as np

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.plane_target import PlaneTarget

CAM = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)


def plane_depth(normal: np.ndarray, offset: float) -> np.ndarray:
    """Depth [H,W] of the plane n . x = offset (camera frame) seen by CAM at the identity."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    rays = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)
    return (offset / (rays @ normal)).astype(np.float32)


def test_distances_along_the_tilted_plane_normal():
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 2.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.2, 1.0]  # the reference camera somewhere in the world
    target = PlaneTarget(depth, pose, CAM)
    rng = np.random.default_rng(0)
    pix = rng.uniform([5, 5], [CAM.width - 5, CAM.height - 5], (200, 2))
    d = 2.0 / (np.stack([(pix[:, 0] - CAM.cx) / CAM.fx, (pix[:, 1] - CAM.cy) / CAM.fy, np.ones(200)], 1) @ n)
    on = np.stack([(pix[:, 0] - CAM.cx) / CAM.fx * d, (pix[:, 1] - CAM.cy) / CAM.fy * d, d], 1)
    offset = rng.uniform(-0.03, 0.03, 200)
    q = on + offset[:, None] * -n + pose[:3, 3]  # moved toward (+) / away from (-) the camera
    m = target.match(q, max_distance=0.1)
    assert m.ok.all()
    np.testing.assert_allclose(m.n, np.tile(-n, (200, 1)), atol=1e-4)  # facing the camera
    np.testing.assert_allclose(m.r, offset, atol=1e-4)
    # beyond max_distance, or projecting outside the image: no match
    far = target.match(on + pose[:3, 3] + 0.2 * n, max_distance=0.1)
    assert not far.ok.any() and len(far.r) == 0
    behind = target.match(np.array([[0.5, -0.2, -1.0], [50.0, 0.0, 2.0], [np.nan, 0.0, 2.0]]), 0.1)
    assert not behind.ok.any()


def test_no_planes_at_depth_edges_or_invalid_depth():
    depth = np.full((CAM.height, CAM.width), 2.0, np.float32)
    depth[:, 40:] = 1.0  # a step edge between columns 39 and 40
    depth[10, 10] = 0.0  # one invalid pixel
    target = PlaneTarget(depth, np.eye(4), CAM)
    u = np.array([20, 39, 40, 60, 10, 11])
    v = np.array([30, 30, 30, 30, 10, 10])
    z = depth[v, u].astype(np.float64)
    z[4] = 2.0
    q = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], 1)
    m = target.match(q, max_distance=0.1)
    assert m.ok.tolist() == [True, False, False, True, False, False]
    np.testing.assert_allclose(m.r, 0.0, atol=1e-6)
