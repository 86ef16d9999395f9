"""AR compositing: object rasterisation, occlusion by the map's rendered depth, the CLI."""

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from nis_slam_core.ar import DEFAULT_OBJECT_COLOR, VirtualObject, composite, load_virtual_object, rasterize_object
from nis_slam_core.cli import main
from nis_slam_core.datasets import open_sequence
from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory
from nis_slam_core.geometry import Intrinsics, look_at_pose
from nis_slam_core.model import save_checkpoint
from nis_slam_core.synthetic import generate_scene

_spec = importlib.util.spec_from_file_location("view_render_tests", Path(__file__).with_name("test_view_render.py"))
_vr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_vr)
plane_map = _vr.plane_map  # a map whose SDF is exactly a plane

CAM = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)
POSE = look_at_pose(np.zeros(3), np.array([0.0, 0.0, 1.0]), up=(0.0, -1.0, 0.0))  # identity-like: looks down +z


def box(size: float, at, rgb=(10, 200, 30)) -> VirtualObject:
    b = trimesh.creation.box(extents=(size, size, size))
    return VirtualObject(b.vertices, b.faces, np.tile(np.array(rgb, np.uint8), (len(b.vertices), 1))).placed(at)


@pytest.fixture(scope="module")
def wall():
    torch.set_num_threads(1)
    return plane_map((0.0, 0.0, 1.0), (0.0, 0.0, 2.0))  # the wall z = 2 m


def test_rasterize_a_box():
    r = rasterize_object(box(0.4, (0.0, 0.0, 1.5)), POSE, CAM)
    assert r.depth.shape == (60, 80) and r.color.shape == (60, 80, 3)
    assert abs(float(r.depth[30, 40]) - 1.3) < 1e-4  # the front face, 0.2 m before the centre
    # the front face spans +-0.2 m at 1.3 m: 60 px * 0.4 / 1.3 = 18.5 px square
    cols = np.nonzero(r.mask[30])[0]
    assert abs(len(cols) - 0.4 / 1.3 * 60) <= 1.5
    assert np.all(np.isinf(r.depth[~r.mask])) and np.all(r.color[~r.mask] == 0)
    # head-on face: full Lambert shading of the vertex colour
    assert np.array_equal(r.color[30, 40], [10, 200, 30])
    behind = rasterize_object(box(0.4, (0.0, 0.0, -2.0)), POSE, CAM)
    assert not behind.mask.any()


def test_object_behind_the_wall_is_hidden_in_front_visible(wall):
    frame = np.full((60, 80, 3), 50, np.uint8)
    front = composite(wall, POSE, CAM, frame, [box(0.4, (0.0, 0.0, 1.2))])
    assert front.visible.sum() > 200 and not front.hidden.any()
    assert np.all(front.image[front.visible] != 50) and np.all(front.image[~front.visible] == 50)
    assert np.allclose(front.map_depth[front.visible], 2.0, atol=1e-3)
    back = composite(wall, POSE, CAM, frame, [box(0.4, (0.0, 0.0, 2.6))])
    assert back.hidden.sum() >= 80 and not back.visible.any()
    assert np.array_equal(back.image, frame)
    # a bar through the wall, from near-left to far-right: its near half shows, the far half not
    bar = trimesh.creation.box(extents=(1.6, 0.25, 0.25))
    bar.apply_transform(trimesh.transformations.rotation_matrix(-0.9, [0, 1, 0]))
    tilted = VirtualObject(bar.vertices + [0.0, 0.0, 2.0], bar.faces, np.full((len(bar.vertices), 3), 200, np.uint8))
    both = composite(wall, POSE, CAM, frame, [tilted])
    assert both.visible.sum() > 40 and both.hidden.sum() > 40
    cols = np.nonzero(both.visible.any(0))[0], np.nonzero(both.hidden.any(0))[0]
    assert cols[0].max() < cols[1].min() + 3  # shown on the left, hidden on the right
    r = rasterize_object(tilted, POSE, CAM)
    assert np.all(r.depth[both.visible] < 2.0) and np.all(r.depth[both.hidden] >= 2.0 - 1e-3)
    report = both.as_report()
    assert report["object_pixels"] == int(r.mask.sum()) == report["visible_pixels"] + report["hidden_pixels"]
    # two objects: the nearer one wins where they overlap
    two = composite(wall, POSE, CAM, frame, [box(0.4, (0.0, 0.0, 1.6), (200, 0, 0)), box(0.2, (0.0, 0.0, 1.0), (0, 0, 200))])
    assert two.image[30, 40, 2] > 150 and two.image[30, 40, 0] == 0


def test_load_meshes_with_and_without_colours(tmp_path):
    b = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    b.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(b.vertices), 1))
    b.export(tmp_path / "red.ply")
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "plain.obj")
    red = load_virtual_object(tmp_path / "red.ply")
    assert np.all(red.colors == [255, 0, 0]) and red.faces.shape == (12, 3)
    plain = load_virtual_object(tmp_path / "plain.obj")
    assert np.all(plain.colors == DEFAULT_OBJECT_COLOR)
    assert np.all(load_virtual_object(tmp_path / "red.ply", color=(1, 2, 3)).colors == [1, 2, 3])
    placed = red.placed((5.0, 0.0, 1.0), scale=2.0)
    lo, hi = placed.vertices.min(0), placed.vertices.max(0)
    assert np.allclose((lo + hi) / 2, [5, 0, 1]) and np.allclose(hi - lo, [2, 4, 1])
    with pytest.raises(FileNotFoundError):
        load_virtual_object(tmp_path / "missing.ply")
    (tmp_path / "bad.ply").write_text("not a mesh")
    with pytest.raises(ValueError):
        load_virtual_object(tmp_path / "bad.ply")
    with pytest.raises(ValueError, match="scale"):
        red.placed((0, 0, 0), scale=0.0)


def test_cli_ar_into_a_real_frame(tmp_path, capsys):
    room = tmp_path / "room"
    generate_scene(room, seed=1, n_frames=2, width=80, height=60, room_size=(4, 3.5, 2.6), texture_size=64)
    seq = open_sequence(room)
    pose = seq.poses_gt[1]
    axis, centre = pose[:3, 2], pose[:3, 3]
    model = plane_map(axis, centre + 1.5 * axis)  # a wall 1.5 m in front of frame 1's camera
    cam = seq.intrinsics
    ckpt = tmp_path / "run" / "map.npz"
    ckpt.parent.mkdir()
    save_checkpoint(ckpt, model, 1, extra={"intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height]})
    trimesh.creation.box(extents=(0.3, 0.3, 0.3)).export(tmp_path / "cube.ply")
    near, far = centre + 1.0 * axis, centre + 2.2 * axis
    side = pose[:3, 0]  # the near cube left of the image centre, the far one right
    args = ["ar", str(ckpt), "--frame", "1", "--sequence", str(room), "--out", str(tmp_path / "ar.png"),
            "--object", str(tmp_path / "cube.ply"), "--at=" + ",".join(map(str, near - 0.4 * side)),
            "--object", str(tmp_path / "cube.ply"), "--at=" + ",".join(map(str, far + 0.6 * side)),
            "--color", "255,0,255"]
    capsys.readouterr()
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["pose"] == "ground truth" and report["background"] == "sequence"
    image = cv2.imread(str(tmp_path / "ar.png"))[..., ::-1]
    frame = seq[1].color
    changed = np.any(image != frame, axis=-1)
    near_px = rasterize_object(box(0.3, near - 0.4 * side), pose, cam).mask
    far_px = rasterize_object(box(0.3, far + 0.6 * side), pose, cam).mask
    assert near_px.sum() > 20 and far_px.sum() > 10
    assert np.array_equal(changed, near_px)  # the far cube is behind the wall: nothing of it shows
    assert report["visible_pixels"] == near_px.sum() and report["hidden_pixels"] == far_px.sum()
    # the run's trajectory.txt next to the checkpoint is preferred; without a sequence the map's
    # own rendering is the background
    write_tum_trajectory(ckpt.parent / "trajectory.txt", Trajectory(seq.timestamps, np.stack(seq.poses_gt)))
    assert main(args[:4] + args[6:]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["pose"].endswith("trajectory.txt") and report["background"] == "map"
    assert report["visible_pixels"] == near_px.sum()
    # errors: exit 2 with a message, never a traceback
    assert main(args[:3] + ["7"] + args[4:]) == 2  # no such frame
    assert main(args + ["--at", "0,0,0"]) == 2  # positions do not match objects
