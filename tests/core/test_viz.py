"""Mesh previews: the object is drawn with its colours and shading, the background stays."""

import numpy as np
import trimesh

from nis_slam_core.geometry import Intrinsics, look_at_pose
from nis_slam_core.mesh import SemanticMesh
from nis_slam_core.viz import mesh_preview, overview_pose


def test_box_preview():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide().subdivide()
    colors = np.tile(np.array([[200, 30, 30]], np.uint8), (len(box.vertices), 1))
    mesh = SemanticMesh(box.vertices.astype(np.float32), box.faces, colors=colors)
    cam = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
    img = mesh_preview(mesh, look_at_pose(np.array([2.5, 1.5, 2.0]), np.zeros(3)), cam)
    assert img.shape == (120, 160, 3)
    assert np.all(img[0, 0] == 255) and np.all(img[-1, -1] == 255)  # background
    centre = img[60, 80].astype(int)
    assert centre[0] > 2 * centre[1] and centre[0] > 2 * centre[2]  # red, shaded
    faces_lit = {tuple(img[y, x]) for y, x in [(40, 80), (60, 60), (75, 95)]}
    assert len(faces_lit) > 1  # different faces get different shading
    assert overview_pose(mesh).shape == (4, 4)


def test_empty_mesh_gives_background():
    mesh = SemanticMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
    img = mesh_preview(mesh, np.eye(4), Intrinsics(10.0, 10.0, 4.5, 4.5, 10, 10))
    assert np.all(img == 255)
