"""Point-to-plane association against a depth frame: signed distances along the right
normals, no match off the image, at depth edges or beyond the distance limit; the compiled
kernel and the numpy reference agree."""

import numpy as np
import pytest

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.plane_target import PlaneTarget

from .corner_scene import CAM as CORNER_CAM
from .corner_scene import look, render

BOTH = pytest.mark.parametrize("compiled", [False, True], ids=["reference", "compiled"])

CAM = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)


def plane_depth(normal: np.ndarray, offset: float) -> np.ndarray:
    """Depth [H,W] of the plane n . x = offset (camera frame) seen by CAM at the identity."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    rays = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)
    return (offset / (rays @ normal)).astype(np.float32)


@BOTH
def test_distances_along_the_tilted_plane_normal(compiled):
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 2.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.2, 1.0]  # the reference camera somewhere in the world
    target = PlaneTarget(depth, pose, CAM, compiled)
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


@BOTH
def test_no_planes_at_depth_edges_or_invalid_depth(compiled):
    depth = np.full((CAM.height, CAM.width), 2.0, np.float32)
    depth[:, 40:] = 1.0  # a step edge between columns 39 and 40
    depth[10, 10] = 0.0  # one invalid pixel
    target = PlaneTarget(depth, np.eye(4), CAM, compiled)
    u = np.array([20, 39, 40, 60, 10, 11])
    v = np.array([30, 30, 30, 30, 10, 10])
    z = depth[v, u].astype(np.float64)
    z[4] = 2.0
    q = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], 1)
    m = target.match(q, max_distance=0.1)
    assert m.ok.tolist() == [True, False, False, True, False, False]
    np.testing.assert_allclose(m.r, 0.0, atol=1e-6)


def test_the_compiled_match_is_the_reference():
    """A textured corner (three planes, edges, invalid pixels) and points around it, some off
    the image, behind the camera or NaN: the same associations, distances and normals."""
    ref_pose = look(0.0, 0.0, 0.0, 0.05, 0.03)
    _, depth = render(ref_pose)
    depth = depth.copy()
    depth[::7, ::5] = 0.0  # holes
    rng = np.random.default_rng(3)
    _, moved = render(look(0.02, -0.01, 0.01, 0.08, 0.0))
    v, u = np.nonzero(moved > 0)
    pick = rng.choice(len(v), 3000, replace=False)
    z = moved[v[pick], u[pick]].astype(np.float64)
    pts = np.stack([(u[pick] - CORNER_CAM.cx) / CORNER_CAM.fx * z, (v[pick] - CORNER_CAM.cy) / CORNER_CAM.fy * z,
                    z], 1)
    c2w = look(0.02, -0.01, 0.01, 0.08, 0.0)
    q = pts @ c2w[:3, :3].T + c2w[:3, 3] + rng.normal(0.0, 0.01, (len(pts), 3))
    q[:20] = [0.0, 0.0, -5.0]  # behind the reference camera
    q[20:25] = np.nan
    q[25:40] *= 30.0  # far off the image
    ref = PlaneTarget(depth, ref_pose, CORNER_CAM, compiled=False).match(q, 0.05)
    got = PlaneTarget(depth, ref_pose, CORNER_CAM, compiled=True).match(q, 0.05)
    assert ref.ok.sum() > 1000 and not ref.ok.all()
    np.testing.assert_array_equal(got.ok, ref.ok)
    np.testing.assert_allclose(got.r, ref.r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.n, ref.n, rtol=0, atol=1e-12)
