import numpy as np
import pytest
import trimesh

from nis_slam_core.eval.mesh_metrics import (
    cull_reconstruction,
    mesh_metrics,
    point_cloud_metrics,
    sample_surface,
)
from nis_slam_core.eval.raster import render_depth
from nis_slam_core.mesh import SemanticMesh

K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
SIZE = (60, 80)


def plane(x0=0.0, x1=1.0, y0=0.0, y1=1.0, z=0.0, n=2):
    """Grid of (n-1)^2 quads in the plane z (faces facing +z)."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n), indexing="ij")
    verts = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, float(z))], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return trimesh.Trimesh(verts, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]),
                           process=False)


def test_sample_surface_uniform_by_area_and_seeded():
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [3, 0, 5], [0, 1, 5.0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 1.5
    pts = sample_surface(verts, faces, 40_000, seed=3)
    frac_big = np.mean(np.isclose(pts[:, 2], 5.0))
    assert frac_big == pytest.approx(0.75, abs=0.01)
    small = pts[np.isclose(pts[:, 2], 0.0)]
    assert np.all(small[:, 0] >= -1e-12) and np.all(small[:, 1] >= -1e-12)
    assert np.all(small[:, 0] + small[:, 1] <= 1 + 1e-12)
    # Uniform inside a triangle: a quarter of the points in the corner triangle of half size.
    assert np.mean(small[:, 0] + small[:, 1] < 0.5) == pytest.approx(0.25, abs=0.02)
    np.testing.assert_array_equal(pts, sample_surface(verts, faces, 40_000, seed=3))
    assert not np.array_equal(pts, sample_surface(verts, faces, 40_000, seed=4))
    with pytest.raises(ValueError):
        sample_surface(verts, np.zeros((0, 3), int), 10)
    with pytest.raises(ValueError, match="zero area"):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)


def test_identical_meshes_score_zero():
    m = trimesh.creation.icosphere(subdivisions=3)
    res = mesh_metrics(m, m, num_points=20_000)
    assert res.accuracy == 0.0 and res.completion == 0.0
    assert res.completion_ratio == 1.0 and res.fscore == 1.0


def test_mesh_offset_by_one_cm():
    gt = plane(n=5)
    rec = plane(z=0.01, n=5)
    res = mesh_metrics(rec, gt)  # paper default: 200k points
    assert res.num_points == 200_000
    assert res.accuracy == pytest.approx(0.01, rel=0.02)
    assert res.completion == pytest.approx(0.01, rel=0.02)
    assert res.completion_ratio == 1.0
    rep = res.as_report()
    assert rep["accuracy_cm"] == pytest.approx(1.0, rel=0.02)
    assert rep["completion_ratio_percent"] == 100.0
    # Threshold below the offset: nothing is complete, precision/recall/F-score all 0.
    tight = mesh_metrics(rec, gt, num_points=20_000, completion_ratio_threshold=0.005,
                         fscore_threshold=0.005)
    assert tight.completion_ratio == 0.0 and tight.fscore == 0.0


def test_missing_half_of_the_scene():
    gt_a = plane(n=3)
    gt_b = plane(z=1.0, n=3)  # a second, parallel surface 1 m away, not reconstructed
    gt = trimesh.util.concatenate([gt_a, gt_b])
    res = mesh_metrics(gt_a, gt, num_points=50_000)
    assert res.accuracy == pytest.approx(0.0, abs=0.005)
    assert res.completion == pytest.approx(0.5, abs=0.02)
    assert res.completion_ratio == pytest.approx(0.5, abs=0.01)
    assert res.precision == pytest.approx(1.0, abs=1e-3)
    assert res.recall == pytest.approx(0.5, abs=0.01)
    assert res.fscore == pytest.approx(2 * 0.5 / 1.5, abs=0.01)


def test_point_cloud_metrics_by_hand():
    rec = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    gt = np.array([[0.0, 0, 0.03], [0.0, 0, 0.1]])
    res = point_cloud_metrics(rec, gt, completion_ratio_threshold=0.05, fscore_threshold=0.05)
    # rec -> gt: 0.03 and sqrt(1 + 0.03^2); gt -> rec: 0.03 and 0.1.
    assert res.accuracy == pytest.approx((0.03 + np.hypot(1, 0.03)) / 2)
    assert res.completion == pytest.approx(0.065)
    assert res.completion_ratio == 0.5 and res.precision == 0.5 and res.recall == 0.5
    with pytest.raises(ValueError):
        point_cloud_metrics(np.zeros((0, 3)), gt)
    with pytest.raises(ValueError):
        point_cloud_metrics(np.array([[np.nan, 0, 0]]), gt)


def test_render_depth_planes():
    wall = plane(-5, 5, -5, 5, z=2.0)
    d = render_depth(wall.vertices, wall.faces, np.eye(4), K, SIZE)
    assert d.shape == SIZE and d.dtype == np.float32
    np.testing.assert_allclose(d, 2.0, rtol=1e-6)
    # Tilted plane z = 2 + 0.5 x: perspective-correct depth z = 2 / (1 - 0.5 (u - cx) / fx).
    verts = np.array([[-3, -3, 0.5], [3, -3, 3.5], [3, 3, 3.5], [-3, 3, 0.5]])
    d = render_depth(verts, np.array([[0, 1, 2], [0, 2, 3]]), np.eye(4), K, SIZE)
    u = np.arange(SIZE[1])
    expected = 2.0 / (1 - 0.5 * (u - K[0, 2]) / K[0, 0])
    np.testing.assert_allclose(d[30], expected, rtol=1e-5)
    # The nearer of two surfaces wins; empty pixels are inf; camera pose is honoured.
    near = plane(-0.2, 0.2, -0.2, 0.2, z=1.0)
    both = trimesh.util.concatenate([wall, near])
    d = render_depth(both.vertices, both.faces, np.eye(4), K, SIZE)
    assert d[29, 39] == pytest.approx(1.0) and d[0, 0] == pytest.approx(2.0)
    pose = np.eye(4)
    pose[2, 3] = -1.0  # camera 1 m further back
    d = render_depth(near.vertices, near.faces, pose, K, SIZE)
    assert d[29, 39] == pytest.approx(2.0) and np.isinf(d[0, 0])
    assert np.all(np.isinf(render_depth(near.vertices, near.faces[:0], pose, K, SIZE)))


def test_render_depth_matches_ray_casting_on_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    pose = np.eye(4)
    pose[2, 3] = -2.0
    d = render_depth(sphere.vertices, sphere.faces, pose, K, SIZE)
    # Exact intersection of each pixel ray with the triangles (Moller-Trumbore, vectorised).
    vs, us = np.mgrid[20:40:3, 30:50:3]
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], -1)
    rays = rays.reshape(-1, 3)
    tri = sphere.vertices[sphere.faces] - pose[:3, 3]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(rays[:, None], e2[None])
    det = (e1[None] * p).sum(-1)
    s = -tri[None, :, 0]
    bu = (s * p).sum(-1) / det
    q = np.cross(s, e1[None])
    bv = (rays[:, None] * q).sum(-1) / det
    t = (e2[None] * q).sum(-1) / det
    hit = (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
    expected = np.where(hit, t, np.inf).min(1)
    got = d[vs.ravel(), us.ravel()]
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_cull_reconstruction_frustum_and_occlusion():
    gt_wall = plane(-1, 1, -1, 1, z=2.0, n=11)
    # Reconstruction: the visible wall plus a strip far outside the view (x in 6..8).
    outside = plane(6, 8, -1, 1, z=2.0, n=11)
    rec = trimesh.util.concatenate([gt_wall, outside])
    before = mesh_metrics(rec, gt_wall, num_points=20_000)
    culled = cull_reconstruction(rec, np.eye(4)[None], K, SIZE)
    assert isinstance(culled, SemanticMesh)
    assert culled.vertices[:, 0].max() < 2.0 and culled.num_faces > 0
    after = mesh_metrics(culled, gt_wall, num_points=20_000)
    assert after.accuracy < 0.01 < before.accuracy
    # Occlusion: a surface hidden 1 m behind the GT wall is seen by the frustum, but culled
    # against the GT mesh's rendered depth or against GT depth maps.
    hidden = plane(-0.3, 0.3, -0.3, 0.3, z=3.0, n=5)
    rec2 = SemanticMesh(*_cat(gt_wall, hidden))
    rec2.labels[len(gt_wall.vertices):] = 1
    rec2.labels[: len(gt_wall.vertices)] = 0
    frustum_only = cull_reconstruction(rec2, np.eye(4)[None], K, SIZE)
    assert 1 in frustum_only.labels
    by_mesh = cull_reconstruction(rec2, np.eye(4)[None], K, SIZE, occluder=gt_wall)
    assert set(np.unique(by_mesh.labels)) == {0}
    depth = render_depth(gt_wall.vertices, gt_wall.faces, np.eye(4), K, SIZE)
    by_depth = cull_reconstruction(rec2, np.eye(4)[None], K, SIZE, depth_maps=depth[None])
    np.testing.assert_array_equal(by_depth.faces, by_mesh.faces)
    with pytest.raises(ValueError):
        cull_reconstruction(rec2, np.eye(4)[None], K, SIZE, depth_maps=depth[None], occluder=gt_wall)


def _cat(a, b):
    return np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, b.faces + len(a.vertices)])
