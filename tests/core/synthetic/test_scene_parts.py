"""Layout, renderer, textures, trajectory and depth noise of the synthetic generator."""

import math

import numpy as np

from nis_slam_core import geometry as g
from nis_slam_core.synthetic import (
    CLASS_IDS,
    Renderer,
    TrajectoryParams,
    build_scene,
    kinect_depth_noise,
    make_trajectory,
)
from nis_slam_core.synthetic.textures import fourier_noise, make_texture, sample_texture
from nis_slam_core.synthetic.trajectory import CLEARANCE, clearance


def test_layout_has_furniture_of_many_classes():
    scene = build_scene(np.random.default_rng(0), texture_size=32)
    classes = {c for _, c, _ in scene.instances}
    assert {CLASS_IDS[n] for n in ("wall", "floor", "ceiling", "door", "picture")} <= classes
    assert len(classes) >= 9
    lo, hi = scene.bounds
    v, f, owner = scene.triangles()
    assert np.all(v >= lo - 0.01) and np.all(v <= hi + 0.01)  # parts embed at most 1 mm
    assert f.max() < len(v) and len(owner) == len(f)
    assert len(scene.lights) >= 1 and len(scene.interest_points) > 5


def test_render_depth_is_exact_against_the_floor_plane():
    scene = build_scene(np.random.default_rng(1), texture_size=32)
    K = g.Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)
    r = Renderer(scene, K)
    # camera 1.4 m above the floor looking straight down (x right = +x world)
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    for xy in ((0.0, 0.0), (1.0, -1.0), (-2.0, 1.5)):
        view = r.render(g.make_pose(R, [xy[0], xy[1], 1.4]))
        floor = view.labels == CLASS_IDS["floor"]
        assert floor.any()
        np.testing.assert_allclose(view.depth[floor], 1.4, atol=1e-9)
        assert np.all(view.depth[~floor] < 1.4)  # everything else stands on the floor
        assert np.all(view.face >= 0) and view.color.dtype == np.uint8
    # cast() gives the same hits and distances for arbitrary rays
    T = g.make_pose(R, [0.5, 0.5, 1.4])
    view = r.render(T)
    v, u = np.mgrid[0:60:7, 0:80:9]
    o, d = g.camera_rays_world(T, g.ray_directions(K, u.ravel(), v.ravel()))
    t, face = r.cast(o, d)
    np.testing.assert_array_equal(face, view.face[v.ravel(), u.ravel()])
    np.testing.assert_allclose(t, view.depth[v.ravel(), u.ravel()], atol=1e-9)


def test_textures_tile_and_sample_consistently():
    rng = np.random.default_rng(2)
    n = fourier_noise(rng, 64, 4)
    assert abs(n.mean()) < 1e-5 and abs(n.std() - 1) < 1e-4
    # periodic: the jump across the wrap is like any neighbour step
    assert np.abs(n[:, 0] - n[:, -1]).mean() < 2 * np.abs(np.diff(n, axis=1)).mean()
    tex = make_texture("planks", rng, 64)
    u = rng.random(100) * 5 - 2
    v = rng.random(100) * 5 - 2
    lod = rng.random(100) * 3
    a = sample_texture(tex, u, v, lod)
    np.testing.assert_allclose(sample_texture(tex, u + 3.0, v - 2.0, lod), a, atol=1e-4)
    # level 0 at a texel centre is that texel
    s = tex.size
    px = sample_texture(tex, np.array([(5 + 0.5) / s]), np.array([(9 + 0.5) / s]), np.zeros(1))
    np.testing.assert_allclose(px[0], tex.levels[0][9, 5], atol=1e-5)


def test_long_trajectory_speeds_and_clearance():
    rng = np.random.default_rng(4)
    scene = build_scene(rng, texture_size=16)
    T = make_trajectory(rng, scene, 2000, 30.0)
    assert T.shape == (2000, 4, 4)
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 30
    w = np.degrees(g.rotation_angle(np.swapaxes(T[:-1, :3, :3], 1, 2) @ T[1:, :3, :3])) * 30
    assert 0.25 < v.mean() < 0.6 and v.max() < 0.75
    assert 5 < w.mean() < 30 and w.max() < 45
    assert v.sum() / 30 > 15  # metres: it explores the room
    assert clearance(T[:, :3, 3], scene).min() > CLEARANCE - 0.02
    heights = T[:, 2, 3]
    p = TrajectoryParams()
    assert heights.min() > p.height_range[0] - 0.1 and heights.max() < p.height_range[1] + 0.1
    # looking down rather than up on average, never far from level roll
    assert np.mean(T[:, 2, 2]) < 0  # camera z axis points down on average
    assert np.all(np.abs(T[:, 2, 0]) < math.sin(math.radians(5)))  # image x stays level


def test_kinect_depth_noise_statistics():
    rng = np.random.default_rng(5)
    depth = np.full((200, 200), 2.0)
    depth[:10] = 0.0
    cos = np.ones_like(depth)
    cos[:, :5] = 0.05  # grazing
    noisy = kinect_depth_noise(depth, cos, rng)
    assert np.all(noisy[:10] == 0) and np.all(noisy[:, :5] == 0)
    body = noisy[10:, 5:]
    valid = body > 0
    assert 0.97 < valid.mean() < 1.0  # ~1 % random dropouts
    expected_sigma = 0.0012 + 0.0019 * (2.0 - 0.4) ** 2
    assert abs(np.std(body[valid] - 2.0) / expected_sigma - 1) < 0.05
    again = kinect_depth_noise(depth, cos, np.random.default_rng(5))
    np.testing.assert_array_equal(noisy, again)
