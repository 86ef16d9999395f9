import logging

import numpy as np
import pytest
import torch
import trimesh

from nis_slam_core.mesh import (
    UNKNOWN_LABEL,
    SemanticMesh,
    cull_mesh,
    default_palette,
    empty_mesh,
    extract_mesh,
    face_label_components,
    grid_shape,
    read_ply,
    semantic_colored,
    split_objects,
    visible_mask,
    write_ply,
)

torch.set_num_threads(1)

CUBE = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def sphere_sdf(radius=0.5, centre=(0.0, 0.0, 0.0)):
    c = torch.tensor(centre, dtype=torch.float32)
    return lambda p: (p - c).norm(dim=1) - radius


def test_sphere_vertices_on_radius_within_half_voxel():
    voxel = 0.05
    m = extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=voxel)
    assert m.num_faces > 1000
    r = np.linalg.norm(m.vertices, axis=1)
    assert np.abs(r - 0.5).max() < voxel / 2
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int64
    # Faces wound outward (counter-clockwise seen from outside).
    tri = m.vertices[m.faces].astype(np.float64)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all((normals * tri.mean(axis=1)).sum(axis=1) > 0)
    # Closed sphere: trimesh agrees it is watertight with the right volume.
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight
    assert tm.volume == pytest.approx(4 / 3 * np.pi * 0.5**3, rel=0.02)


def test_off_centre_sphere_in_world_coordinates():
    bounds = np.array([[1.0, 2.0, -3.0], [2.0, 3.2, -2.0]])
    m = extract_mesh(sphere_sdf(0.3, (1.5, 2.5, -2.5)), bounds, resolution=41)
    r = np.linalg.norm(m.vertices - np.array([1.5, 2.5, -2.5]), axis=1)
    _, voxel = grid_shape(bounds, resolution=41)
    assert voxel == pytest.approx(1.2 / 40)
    assert np.abs(r - 0.3).max() < voxel / 2


def test_grid_shape_rules():
    shape, voxel = grid_shape(np.array([[0, 0, 0], [1.0, 0.5, 0.25]]), voxel_size=0.1)
    assert shape == (11, 6, 4) and voxel == 0.1
    with pytest.raises(ValueError):
        grid_shape(CUBE, voxel_size=0.1, resolution=10)
    with pytest.raises(ValueError):
        grid_shape(CUBE[::-1], voxel_size=0.1)


def test_chunk_size_does_not_change_result():
    a = extract_mesh(sphere_sdf(0.5), CUBE, resolution=17, chunk=7)
    b = extract_mesh(sphere_sdf(0.5), CUBE, resolution=17, chunk=1 << 20)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_colors_and_labels_propagated():
    color_fn = lambda p: (p + 1.0) / 2.0  # noqa: E731
    logits_fn = lambda p: torch.stack([p[:, 0], -p[:, 0], torch.zeros_like(p[:, 0]) - 5], 1)  # noqa: E731
    m = extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=0.1, color_fn=color_fn, label_fn=logits_fn,
                     class_names=("right", "left", "never"))
    expected = np.round(np.clip((m.vertices + 1) / 2, 0, 1) * 255).astype(np.uint8)
    assert np.abs(m.colors.astype(int) - expected.astype(int)).max() <= 1
    np.testing.assert_array_equal(m.labels, np.where(m.vertices[:, 0] >= 0, 0, 1))  # ties: first
    assert m.class_names == ("right", "left", "never")
    ids_fn = lambda p: (p[:, 2] > 0).to(torch.int64) + 3  # noqa: E731
    m2 = extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=0.1, label_fn=ids_fn)
    np.testing.assert_array_equal(m2.labels, np.where(m2.vertices[:, 2] > 0, 4, 3))
    assert np.all(m2.colors == 128)  # default grey without color_fn


def test_defaults_without_color_or_label_fn():
    m = extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=0.1)
    assert np.all(m.labels == UNKNOWN_LABEL)
    assert m.colors.shape == (m.num_vertices, 3) and m.colors.dtype == np.uint8


def test_no_zero_crossing_gives_empty_mesh_and_log(caplog):
    with caplog.at_level(logging.WARNING, logger="nis_slam_core.mesh"):
        m = extract_mesh(lambda p: p.norm(dim=1) + 1.0, CUBE, resolution=9)
    assert m.is_empty and m.num_vertices == 0
    assert "no crossing" in caplog.text


def test_nan_sdf_treated_as_outside_and_counted(caplog):
    base = sphere_sdf(0.5)

    def sdf(p):
        s = base(p)
        return torch.where(p[:, 0] > 0.3, torch.full_like(s, float("nan")), s)

    with caplog.at_level(logging.WARNING, logger="nis_slam_core.mesh"):
        m = extract_mesh(sdf, CUBE, resolution=21)
    n_grid = 21**3
    xs = np.linspace(-1, 1, 21)
    n_nan = int((xs > 0.3).sum()) * 21 * 21
    assert f"{n_nan} of {n_grid} SDF values were non-finite" in caplog.text
    assert m.num_faces > 0 and np.all(np.isfinite(m.vertices))
    # The sphere is cut open where the SDF is NaN: no vertex beyond the last finite sample.
    assert m.vertices[:, 0].max() <= 0.3 + 1e-6


def test_bad_callable_output_raises():
    with pytest.raises(ValueError):
        extract_mesh(lambda p: p.norm(dim=1)[:-1], CUBE, resolution=5)
    with pytest.raises(ValueError):
        extract_mesh(sphere_sdf(0.5), CUBE, resolution=9, color_fn=lambda p: p[:, :2])
    with pytest.raises(ValueError):
        extract_mesh(sphere_sdf(0.5), CUBE, resolution=9, label_fn=lambda p: p[:, 0])


def _labelled_mesh():
    return extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=0.1, color_fn=lambda p: (p + 1) / 2,
                     label_fn=lambda p: (p[:, 0] > 0).to(torch.int64) * 7,
                     class_names=tuple(f"class {i}" for i in range(8)),
                     class_colors=default_palette(8))


def test_ply_round_trip_with_labels(tmp_path):
    m = _labelled_mesh()
    path = tmp_path / "mesh.ply"
    write_ply(path, m)
    raw = path.read_bytes()
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header
    assert "property int label" in header and "property uchar red" in header
    # The label values really are in the file: decode the vertex block independently.
    dt = np.dtype([("xyz", "<f4", (3,)), ("rgb", "u1", (3,)), ("label", "<i4")])
    vert = np.frombuffer(raw, dt, count=m.num_vertices, offset=len(header))
    np.testing.assert_array_equal(vert["label"], m.labels)
    np.testing.assert_array_equal(vert["xyz"], m.vertices)
    back = read_ply(path)
    np.testing.assert_array_equal(back.vertices, m.vertices)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_array_equal(back.colors, m.colors)
    np.testing.assert_array_equal(back.labels, m.labels)
    assert back.class_names == m.class_names
    np.testing.assert_array_equal(back.class_colors, m.class_colors)
    # A third-party reader sees the same mesh and the label property.
    tm = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(tm.faces), m.faces)
    assert "label" in tm.metadata["_ply_raw"]["vertex"]["data"].dtype.names


def test_ply_empty_mesh_and_bad_files(tmp_path):
    write_ply(tmp_path / "e.ply", empty_mesh())
    e = read_ply(tmp_path / "e.ply")
    assert e.num_vertices == 0 and e.num_faces == 0
    (tmp_path / "bad.ply").write_bytes(b"not a ply\n")
    with pytest.raises(ValueError):
        read_ply(tmp_path / "bad.ply")
    m = _labelled_mesh()
    write_ply(tmp_path / "t.ply", m)
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-10])
    with pytest.raises(ValueError, match="truncated"):
        read_ply(tmp_path / "trunc.ply")


def test_semantic_colored_uses_palette():
    m = _labelled_mesh()
    palette = np.array([[255, 0, 0]] * 7 + [[0, 0, 255]], np.uint8)
    s = semantic_colored(m, palette)
    np.testing.assert_array_equal(s.colors[m.labels == 7], np.tile([0, 0, 255], ((m.labels == 7).sum(), 1)))
    np.testing.assert_array_equal(s.colors[m.labels == 0], np.tile([255, 0, 0], ((m.labels == 0).sum(), 1)))
    # Default: the mesh's own class colours.
    np.testing.assert_array_equal(semantic_colored(m).colors[m.labels == 7][0], default_palette(8)[7])
    assert len({tuple(c) for c in default_palette(20)}) == 20


def test_semantic_mesh_validates():
    with pytest.raises(ValueError):
        SemanticMesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError):
        SemanticMesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), labels=np.zeros(2))


def _plane(x0, x1, y0, y1, z, n=20):
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n), indexing="ij")
    verts = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, faces


K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
SIZE = (48, 64)


def test_cull_removes_region_no_camera_sees():
    verts, faces = _plane(-4, 4, -1, 1, 2.0)
    m = SemanticMesh(verts, faces)
    pose = np.eye(4)  # at origin looking along +z: sees |x| <= ~1.3 at z=2
    culled = cull_mesh(m, pose[None], K, SIZE)
    assert 0 < culled.num_faces < m.num_faces
    half_width = 2.0 * (SIZE[1] / 2) / K[0, 0]
    assert np.abs(culled.vertices[:, 0]).max() <= half_width + 1e-6
    # Geometry well inside the view is kept.
    inner = np.all(np.abs(verts[faces][:, :, 0]) < 1.0, axis=1)
    assert culled.num_faces >= inner.sum()
    # A second camera shifted by +3 m in x sees the right part too.
    pose2 = np.eye(4)
    pose2[0, 3] = 3.0
    both = cull_mesh(m, np.stack([pose, pose2]), K, SIZE)
    assert both.vertices[:, 0].max() > 3.5 and both.num_faces > culled.num_faces
    # Behind the camera: nothing seen.
    back = np.eye(4)
    back[:3, :3] = np.diag([1.0, -1.0, -1.0])
    assert cull_mesh(m, back[None], K, SIZE).is_empty
    # Beyond max_depth: nothing seen.
    assert cull_mesh(m, pose[None], K, SIZE, max_depth=1.5).is_empty


def test_cull_with_depth_maps_removes_occluded_geometry():
    front_v, front_f = _plane(-0.4, 0.4, -0.4, 0.4, 1.0)
    back_v, back_f = _plane(-0.3, 0.3, -0.3, 0.3, 3.0)
    verts = np.concatenate([front_v, back_v])
    faces = np.concatenate([front_f, back_f + len(front_v)])
    m = SemanticMesh(verts, faces, labels=np.r_[np.zeros(len(front_v)), np.ones(len(back_v))])
    depth = np.full(SIZE, 1.0, np.float32)  # observed: a wall at 1 m everywhere
    no_occ = cull_mesh(m, np.eye(4)[None], K, SIZE)
    assert no_occ.num_faces == m.num_faces
    occ = cull_mesh(m, np.eye(4)[None], K, SIZE, depth_maps=depth[None], depth_margin=0.05)
    assert set(np.unique(occ.labels)) == {0}
    # Missing depth (0) sees nothing; +inf (rendered background) sees everything.
    assert cull_mesh(m, np.eye(4)[None], K, SIZE, depth_maps=np.zeros((1, *SIZE))).is_empty
    inf = np.full((1, *SIZE), np.inf)
    assert cull_mesh(m, np.eye(4)[None], K, SIZE, depth_maps=inf).num_faces == m.num_faces


def test_visible_mask_pixel_bounds():
    # Points projecting to u = -0.4 (inside pixel 0) and u = -0.6 (outside).
    z = 2.0
    pts = np.array([[(-0.4 - K[0, 2]) * z / K[0, 0], 0, z], [(-0.6 - K[0, 2]) * z / K[0, 0], 0, z]])
    np.testing.assert_array_equal(visible_mask(pts, np.eye(4)[None], K, SIZE), [True, False])
    with pytest.raises(ValueError):
        visible_mask(pts, np.eye(4)[None], K, SIZE, depth_maps=np.ones((2, *SIZE)))


def test_face_label_components_by_hand():
    # Two triangles sharing an edge (label 1), one sharing a vertex with them but label 2,
    # and an isolated one with label 1.
    faces = np.array([[0, 1, 2], [1, 3, 2], [3, 4, 5], [6, 7, 8]])
    labels = np.array([1, 1, 2, 1])
    comp = face_label_components(faces, labels)
    assert comp[0] == comp[1]
    assert len({comp[0], comp[2], comp[3]}) == 3


def test_split_objects_components():
    def sdf(p):
        a = (p - torch.tensor([-0.5, 0.0, 0.0])).norm(dim=1) - 0.3
        b = (p - torch.tensor([0.5, 0.0, 0.0])).norm(dim=1) - 0.3
        c = (p - torch.tensor([0.0, 0.0, 0.75])).norm(dim=1) - 0.15
        return torch.minimum(torch.minimum(a, b), c)

    def labels(p):  # left sphere class 2; right sphere and the small top one class 5
        return torch.where((p[:, 0] < 0) & (p[:, 2] < 0.5), 2, 5).to(torch.int64)

    m = extract_mesh(sdf, CUBE, voxel_size=0.05, label_fn=labels)
    objs = split_objects(m, min_faces=10)
    assert [o.class_id for o in objs] == [2, 5, 5]
    centres = [o.vertices.mean(0) for o in objs]
    np.testing.assert_allclose(centres[0], [-0.5, 0, 0], atol=0.02)
    np.testing.assert_allclose(centres[1], [0.5, 0, 0], atol=0.02)
    np.testing.assert_allclose(centres[2], [0, 0, 0.75], atol=0.02)
    assert objs[1].mesh.num_faces > objs[2].mesh.num_faces
    assert np.all(objs[0].mesh.labels == 2)
    # The small sphere is dropped by a larger minimum size.
    big = split_objects(m, min_faces=objs[2].mesh.num_faces + 1)
    assert [o.class_id for o in big] == [2, 5]
    # Unlabelled meshes have no objects.
    assert split_objects(extract_mesh(sdf, CUBE, voxel_size=0.1)) == []


def test_non_finite_class_scores_give_unknown_label(caplog):
    def scores(p):
        s = torch.stack([p[:, 0], -p[:, 0]], 1)
        return torch.where((p[:, 2] > 0)[:, None], torch.full_like(s, float("nan")), s)

    with caplog.at_level(logging.WARNING, logger="nis_slam_core.mesh"):
        m = extract_mesh(sphere_sdf(0.5), CUBE, voxel_size=0.1, label_fn=scores)
    top = m.vertices[:, 2] > 0
    assert np.all(m.labels[top] == UNKNOWN_LABEL) and np.all(m.labels[~top] >= 0)
    assert f"{int(top.sum())} vertices with non-finite class scores" in caplog.text


def test_ply_unicode_class_names_and_malformed_header(tmp_path):
    m = SemanticMesh(np.eye(3), np.array([[0, 1, 2]]), labels=np.array([0, 1, 1]),
                     class_names=("chaise longue", "étagère"))
    write_ply(tmp_path / "u.ply", m)
    back = read_ply(tmp_path / "u.ply")
    assert back.class_names == ("chaise longue", "étagère") and back.class_colors is None
    np.testing.assert_array_equal(back.labels, [0, 1, 1])
    with pytest.raises(ValueError, match="line break"):
        write_ply(tmp_path / "n.ply", SemanticMesh(np.eye(3), np.array([[0, 1, 2]]),
                                                   class_names=("a\nb",)))
    (tmp_path / "h.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
                                     b"property quux x\nend_header\n")
    with pytest.raises(ValueError, match="malformed PLY header"):
        read_ply(tmp_path / "h.ply")


def test_cameras_given_as_intrinsics_objects():
    from nis_slam_core.geometry import Intrinsics

    intr = Intrinsics.from_matrix(K, width=SIZE[1], height=SIZE[0])
    verts, faces = _plane(-4, 4, -1, 1, 2.0)
    m = SemanticMesh(verts, faces)
    by_matrix = cull_mesh(m, np.eye(4)[None], K, SIZE)
    by_object = cull_mesh(m, np.eye(4)[None], intr)
    np.testing.assert_array_equal(by_object.faces, by_matrix.faces)
    assert cull_mesh(m, np.eye(4)[None], [intr], SIZE).num_faces == by_matrix.num_faces
    with pytest.raises(ValueError, match="image_size"):
        cull_mesh(m, np.eye(4)[None], intr, (SIZE[1], SIZE[0]))  # (W, H) by mistake
    with pytest.raises(ValueError, match="image_size"):
        cull_mesh(m, np.eye(4)[None], K)
    with pytest.raises(ValueError):
        cull_mesh(m, np.stack([np.eye(4)] * 2), np.stack([K] * 3), SIZE)


def test_default_palette_is_distinct_and_never_black():
    pal = default_palette(64)
    assert len({tuple(c) for c in pal}) == 64
    assert not np.any(np.all(pal == 0, axis=1))
    np.testing.assert_array_equal(pal[:2], [[128, 0, 0], [0, 128, 0]])


def test_visible_mask_marks_the_points_some_camera_sees_between_near_and_far():
    from nis_slam_core.geometry import Intrinsics

    cam = Intrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)
    ahead = np.eye(4)  # at the origin looking along +z
    pts = np.array([[0.0, 0.0, 1.0],  # in front, in the image
                    [0.0, 0.0, -1.0],  # behind
                    [2.0, 0.0, 1.0],  # in front, outside the image (u = 250)
                    [0.0, 0.0, 9.0]])  # beyond far
    assert visible_mask(pts, ahead[None], cam, min_depth=0.1, max_depth=5.0).mean() == pytest.approx(0.25)
    back = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned about y: looking along -z
    both = np.stack([ahead, back])
    assert visible_mask(pts, both, cam, min_depth=0.1, max_depth=5.0).mean() == pytest.approx(0.5)
    assert not visible_mask(pts, np.zeros((0, 4, 4)), cam, min_depth=0.1, max_depth=5.0).any()
    assert visible_mask(np.zeros((0, 3)), ahead[None], cam, min_depth=0.1, max_depth=5.0).shape == (0,)
