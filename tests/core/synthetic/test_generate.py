"""generate_scene: files, determinism, and consistency of depth/labels with the GT mesh."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from nis_slam_core import geometry as g
from nis_slam_core.datasets import SyntheticSequence, open_sequence
from nis_slam_core.mesh import read_ply
from nis_slam_core.synthetic import CLASSES, generate_scene

FILES = ["scene.yaml", "poses.txt", "mesh_gt.ply", "README.md", "preview.png"]


def test_layout_and_reader(small_scene):
    path, info = small_scene
    for name in FILES:
        assert (path / name).is_file(), name
    for sub in ("rgb", "depth", "labels"):
        assert len(list((path / sub).glob("*.png"))) == 30
    seq = open_sequence(path)
    assert isinstance(seq, SyntheticSequence) and len(seq) == 30
    meta = yaml.safe_load((path / "scene.yaml").read_text())
    assert meta["seed"] == 3 and meta["depth_scale"] == 5000.0 and meta["fps"] == 30.0
    assert seq.intrinsics == info.intrinsics
    assert (seq.intrinsics.width, seq.intrinsics.height, seq.intrinsics.fx) == (160, 120, 131.25)
    assert seq.class_names == tuple(c.name for c in CLASSES)
    np.testing.assert_array_equal(seq.room_bounds, [[-3.5, -3.0, 0.0], [3.5, 3.0, 3.0]])
    np.testing.assert_allclose(seq.timestamps, np.arange(30) / 30.0, atol=1e-9)
    f = seq[7]
    assert f.color.shape == (120, 160, 3) and f.color.dtype == np.uint8
    assert f.labels_gt.shape == (120, 160) and f.labels_gt.dtype == np.int32
    assert np.all(f.depth > 0) and f.depth.max() < 10.0  # closed room: every ray hits
    assert set(np.unique(f.labels_gt)) <= {c.id for c in CLASSES}
    assert f.color.std() > 20  # textured, not flat
    preview = cv2.imread(str(path / "preview.png"))
    assert preview.shape[1] == 3 * 160 and preview.shape[0] > 2 * 120
    readme = (path / "README.md").read_text()
    assert "rgb/%06d.png" in readme and "camera-to-world" in readme


def test_deterministic_per_seed(tmp_path: Path):
    kw = dict(n_frames=4, width=64, height=48, texture_size=64, mesh_max_edge=0.5)
    a = generate_scene(tmp_path / "a", seed=11, **kw).path
    b = generate_scene(tmp_path / "b", seed=11, **kw).path
    c = generate_scene(tmp_path / "c", seed=12, **kw).path
    files = [
        p.relative_to(a) for p in sorted(a.rglob("*")) if p.is_file() and p.name != "README.md"
    ]
    assert len(files) == 3 * 4 + 4
    for rel in files:
        if rel.name == "scene.yaml":  # holds the folder name
            continue
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "poses.txt").read_text() != (c / "poses.txt").read_text()
    assert (a / "mesh_gt.ply").read_bytes() != (c / "mesh_gt.ply").read_bytes()


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Exact distance (M,) from points p (M, 3) to triangles tri (M, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    plane = np.einsum("ij,ij->i", p - a, n)
    q = p - plane[:, None] * n
    inside = np.ones(len(p), bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0

    def seg(u, v):
        t = np.clip(np.einsum("ij,ij->i", p - u, v - u) / np.einsum("ij,ij->i", v - u, v - u), 0, 1)
        return np.linalg.norm(p - (u + t[:, None] * (v - u)), axis=1)

    edge = np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(c, a))
    return np.where(inside, np.abs(plane), edge)


def nearest_faces(points: np.ndarray, tri: np.ndarray, eps: float = 0.005):
    """Distance to the mesh and the nearest face for each point (candidates: faces whose
    bounding box is within eps)."""
    lo, hi = tri.min(1) - eps, tri.max(1) + eps
    dist = np.full(len(points), np.inf)
    face = np.full(len(points), -1)
    for i, p in enumerate(points):
        cand = np.nonzero(np.all((p >= lo) & (p <= hi), axis=1))[0]
        if cand.size:
            d = point_triangle_distance(np.repeat(p[None], cand.size, 0), tri[cand])
            dist[i], face[i] = d.min(), cand[np.argmin(d)]
    return dist, face


def test_depth_lies_on_gt_mesh_and_labels_match_its_classes(small_scene):
    path, _ = small_scene
    seq = SyntheticSequence(path)
    mesh = read_ply(path / "mesh_gt.ply")
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    face_label = mesh.labels[mesh.faces]
    assert np.all(face_label == face_label[:, :1])  # a face's vertices share its class
    assert mesh.class_names == tuple(c.name for c in CLASSES)
    rng = np.random.default_rng(0)
    pts, labels = [], []
    for i in (0, 14, 29):
        f = seq[i]
        v, u = np.nonzero(f.depth > 0)
        pick = rng.choice(len(u), 120, replace=False)
        cam = g.ray_directions(seq.intrinsics, u[pick], v[pick]) * f.depth[v[pick], u[pick], None]
        pts.append(g.transform_points(f.pose_gt, cam))
        labels.append(f.labels_gt[v[pick], u[pick]])
    pts, labels = np.concatenate(pts), np.concatenate(labels)
    dist, face = nearest_faces(pts, tri)
    assert np.all(face >= 0)
    assert dist.max() < 1e-3, dist.max()  # depth quantisation is 0.2 mm at 5000 units/m
    agree = face_label[face, 0] == labels
    assert agree.mean() > 0.98, agree.mean()  # ties only where two objects touch


def test_colour_is_view_consistent(small_scene):
    """A surface point has (nearly) the same colour in two frames: the texture is fixed to
    the world and the shading does not depend on the view."""
    path, _ = small_scene
    seq = SyntheticSequence(path)
    K = seq.intrinsics
    f0, f1 = seq[0], seq[12]
    u, v = g.pixel_grid(K.width, K.height)
    p0 = g.backproject_depth(f0.depth, K).reshape(-1, 3)
    p1 = g.transform_points(g.invert_pose(f1.pose_gt) @ f0.pose_gt, p0)
    uv, z = g.project_points(p1, K)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (z > 0) & (ui >= 1) & (ui < K.width - 1) & (vi >= 1) & (vi < K.height - 1)
    ok[ok] &= np.abs(f1.depth[vi[ok], ui[ok]] - z[ok]) < 0.005  # visible in both
    # compare at pixels that land near pixel centres, away from label edges
    near = np.hypot(uv[:, 0] - ui, uv[:, 1] - vi) < 0.2
    same = (
        f0.labels_gt.reshape(-1)
        == f1.labels_gt[np.clip(vi, 0, K.height - 1), np.clip(ui, 0, K.width - 1)]
    )
    sel = ok & near & same
    assert sel.sum() > 200
    diff = np.abs(f0.color.reshape(-1, 3)[sel].astype(int) - f1.color[vi[sel], ui[sel]].astype(int))
    assert np.median(diff) <= 3 and np.percentile(diff, 90) <= 12


def test_poses_are_smooth_and_inside_the_room(small_scene):
    path, info = small_scene
    seq = SyntheticSequence(path)
    T = np.stack(seq.poses_gt)
    assert all(g.is_rigid_transform(t, 1e-9) for t in T)
    fps = 30.0
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * fps
    w = g.rotation_angle(np.swapaxes(T[:-1, :3, :3], 1, 2) @ T[1:, :3, :3]) * fps
    acc = np.linalg.norm(np.diff(T[:, :3, 3], 2, axis=0), axis=1) * fps**2
    assert 0.1 < v.mean() < 0.7 and v.max() < 0.8
    assert w.max() < np.radians(45)
    assert acc.max() < 3.0  # m/s^2: smooth, hand-held
    lo, hi = seq.room_bounds
    assert np.all(T[:, :3, 3] > lo + 0.4) and np.all(T[:, :3, 3] < hi - 0.4)
    assert info.trajectory_length_m == pytest.approx(v.sum() / fps, rel=1e-6)


def test_generate_refuses_to_clobber_and_validates(tmp_path: Path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        generate_scene(tmp_path / "other", n_frames=2, width=32, height=24)
    with pytest.raises(FileExistsError, match="holds no scene.yaml"):
        generate_scene(tmp_path / "other", n_frames=2, width=32, height=24, overwrite=True)
    assert (tmp_path / "other" / "keep.txt").is_file()
    with pytest.raises(ValueError, match="n_frames"):
        generate_scene(tmp_path / "x", n_frames=0)
    with pytest.raises(ValueError, match="room_size"):
        generate_scene(tmp_path / "y", n_frames=2, width=32, height=24, room_size=(2.0, 6.0, 3.0))
