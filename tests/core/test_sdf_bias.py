"""Regression guard for the SDF's offset at observed surface points (benchmarks/bench_sdf_bias.py).

A small closed box (floor, ceiling, walls; every pose direction observable) seen by a few
cameras with exact depth is mapped with its ground-truth poses. The learnt SDF at the
back-projected depth pixels of a held-out view must stay near zero (the SDF tracker aligns
points to its zero level), and bundle adjustment must not walk the exact poses away.
"""

import numpy as np
import torch

from nis_slam_core.config import config_from_dict
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mapping import KeyframeInput, Mapper

CAM = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)
LO, HI = np.array([-1.0, -0.8, -1.0]), np.array([1.0, 0.8, 2.0])  # the box, world metres
POSITIONS = [(0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (-0.1, 0.05, 0.0), (0.0, -0.05, 0.1), (0.05, 0.05, -0.1)]
TRUNC = 0.05


def box_frame(index: int, position) -> KeyframeInput:
    """The box seen from ``position`` looking down +z (exact depth, smooth texture)."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    d = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)
    o = np.asarray(position, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.stack([np.where(d[..., k] > 0, (HI[k] - o[k]) / d[..., k], (LO[k] - o[k]) / d[..., k]) for k in range(3)])
    depth = np.min(np.where(t > 0, t, np.inf), axis=0)
    p = o + depth[..., None] * d
    color = 0.5 + 0.4 * np.sin(7 * p + np.array([0.0, 1.0, 2.0]))
    pose = np.eye(4)
    pose[:3, 3] = o
    return KeyframeInput(index, (color * 255).astype(np.uint8), depth.astype(np.float32), pose)


def map_box(optimize_poses: bool, **render) -> tuple[Mapper, np.ndarray]:
    """(mapper, SDF in metres at a held-out view's depth points) after mapping the box."""
    cfg = config_from_dict({
        "seed": 0,
        "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 256, "rays_per_keyframe": 512, "first_frame_iterations": 60, "iterations": 15,
                    "optimize_poses": optimize_poses, "map_half_extent": 3.0},
        "render": {"far": 4.0, "n_uniform": 16, "n_surface": 8, **render},
    })
    torch.manual_seed(0)
    mapper = Mapper(cfg, CAM, n_classes=2)
    for i, position in enumerate(POSITIONS):
        mapper.add_keyframe(box_frame(i, position))
        mapper.optimize()
    view = box_frame(9, (0.03, 0.02, 0.05))
    v, u = np.mgrid[2:CAM.height:2, 2:CAM.width:2].reshape(2, -1)
    d = view.depth[v, u]
    pts = np.stack([(u - CAM.cx) / CAM.fx * d, (v - CAM.cy) / CAM.fy * d, d], 1) + view.pose[:3, 3]
    with torch.no_grad():
        sdf = mapper.model.sdf(torch.tensor(pts, dtype=torch.float32)).numpy() * TRUNC
    return mapper, sdf


def test_sdf_is_unbiased_at_observed_points():
    # default sampling: measured +1.04 mm mean, +0.89 mm median (all M_f samples out to one
    # truncation, render.surface_inner_range 0: +2.62 / +2.53 mm)
    _, sdf = map_box(False)
    assert abs(float(sdf.mean())) < 1.2e-3, float(sdf.mean())
    assert abs(float(np.median(sdf))) < 1.2e-3, float(np.median(sdf))
    assert float(np.abs(sdf).mean()) < 5e-3


def test_bundle_adjustment_keeps_exact_poses():
    # default pose learning rate: measured 0.9 mm largest drift (pose_lr 1e-3: 4.0 mm)
    mapper, sdf = map_box(True)
    drift = np.linalg.norm(mapper.keyframe_poses()[:, :3, 3] - np.array(POSITIONS), axis=1)
    assert float(drift.max()) < 2.5e-3, drift
    assert abs(float(np.median(sdf))) < 1.5e-3, float(np.median(sdf))


def test_outermost_walls_mesh_without_holes():
    """The box's walls are its outermost observed surfaces: marching cubes must sample behind
    them too (Mapper.mesh_bounds pads the observed box), or the mesh is full of holes there."""
    import trimesh

    from nis_slam_core.slam import map_mesh

    mapper, _ = map_box(False)
    mesh = map_mesh(mapper, voxel_size=0.04)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    view = box_frame(9, (0.03, 0.02, 0.05))
    v, u = np.mgrid[1:CAM.height:2, 1:CAM.width:2].reshape(2, -1)
    dirs = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(len(u))], 1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    _, hit, _ = tm.ray.intersects_location(np.tile(view.pose[:3, 3], (len(dirs), 1)), dirs, multiple_hits=False)
    assert len(np.unique(hit)) / len(dirs) > 0.99  # measured 1.0; 0.875 without the pad


def test_first_keyframe_map_fits_its_whole_image():
    """The first keyframe initialises the map from rays drawn over its whole image, not only
    from the few it keeps in the ray database (with those alone the SDF is smooth guesswork
    between them: it sat ~1 cm behind the surface on the demo scene and biased the first
    tracked frames by ~2 cm)."""
    cfg = config_from_dict({
        "seed": 0,
        "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 256, "rays_per_keyframe": 64, "first_frame_iterations": 100, "map_half_extent": 3.0},
        "render": {"far": 4.0, "n_uniform": 16, "n_surface": 8},
    })
    torch.manual_seed(0)
    mapper = Mapper(cfg, CAM, n_classes=2)
    frame = box_frame(0, POSITIONS[0])
    mapper.add_keyframe(frame)
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].reshape(2, -1)
    d = frame.depth[v, u]
    pts = np.stack([(u - CAM.cx) / CAM.fx * d, (v - CAM.cy) / CAM.fy * d, d], 1) + frame.pose[:3, 3]
    with torch.no_grad():
        sdf = mapper.model.sdf(torch.tensor(pts, dtype=torch.float32)).numpy() * TRUNC
    assert float(np.median(np.abs(sdf))) < 3e-3, float(np.median(np.abs(sdf)))  # measured 1.65 mm; 20.7 from the database alone
