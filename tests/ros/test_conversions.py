"""Message <-> core conversions: images (every encoding, step padding, endianness), camera
info, poses, map updates (a real ImplicitMap snapshot), meshes and markers, segmentation and
keyframes, and their errors. Imports the generated message classes only (no rclpy init)."""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from geometry_msgs.msg import Pose, Quaternion
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import Marker

from nis_slam_core.geometry import Intrinsics, look_at_pose, make_pose, so3_exp
from nis_slam_core.mesh import UNKNOWN_LABEL, SemanticMesh, default_palette
from nis_slam_core.model import MapSnapshot
from nis_slam_core.segmentation.result import SegmentationResult
from nis_slam_ros import conversions as cv
from nis_slam_ros.conversions import ConversionError, KeyframeData

RNG_SEED = 20240611
H, W = 6, 5
T_NS = 1_305_031_452_791_720_000


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


@pytest.fixture
def rgb(rng):
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def _image(pixels: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False) -> Image:
    """A hand-packed image (independent of the code under test), rows padded by ``pad`` bytes."""
    h = pixels.shape[0]
    if bigendian:
        pixels = pixels.astype(pixels.dtype.newbyteorder(">"))
    rows = pixels.reshape(h, -1).view(np.uint8)
    rows = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1)
    return Image(height=h, width=pixels.shape[1], encoding=encoding, is_bigendian=int(bigendian),
                 step=rows.shape[1], data=array.array("B", rows.tobytes()))


# --------------------------------------------------------------------------- colour


@pytest.mark.parametrize("encoding, order", [
    ("rgb8", [0, 1, 2]), ("bgr8", [2, 1, 0]), ("rgba8", [0, 1, 2, None]),
    ("bgra8", [2, 1, 0, None])])
@pytest.mark.parametrize("pad", [0, 3])
def test_colour_decodes_every_encoding_with_padding(rgb, encoding, order, pad):
    channels = [rgb[..., c] if c is not None else np.full((H, W), 77, np.uint8) for c in order]
    msg = _image(np.stack(channels, -1), encoding, pad)
    out = cv.image_to_rgb(msg)
    assert out.dtype == np.uint8 and out.shape == (H, W, 3)
    np.testing.assert_array_equal(out, rgb)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_round_trips(rgb, encoding):
    msg = cv.rgb_to_image(rgb, T_NS, "cam", encoding)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}[encoding]
    assert (msg.encoding, msg.width, msg.height, msg.step) == (encoding, W, H, W * channels)
    assert cv.stamp_to_ns(msg.header.stamp) == T_NS and msg.header.frame_id == "cam"
    np.testing.assert_array_equal(cv.image_to_rgb(msg), rgb)
    if channels == 4:
        assert bytes(msg.data)[3::4] == b"\xff" * (H * W)


def test_mono8_decodes_to_grey_rgb_and_round_trips_grey_images(rng):
    grey = rng.integers(0, 256, (H, W), dtype=np.uint8)
    out = cv.image_to_rgb(_image(grey[..., None], "mono8", pad=2))
    np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, axis=2))
    msg = cv.rgb_to_image(out, encoding="mono8")
    assert msg.step == W and bytes(msg.data) == grey.tobytes()


def test_decoded_colour_does_not_alias_the_message(rgb):
    msg = cv.rgb_to_image(rgb)
    out = cv.image_to_rgb(msg)
    out[:] = 0
    np.testing.assert_array_equal(cv.image_to_rgb(msg), rgb)


def test_colour_errors(rgb):
    msg = cv.rgb_to_image(rgb)
    with pytest.raises(ConversionError, match="unsupported colour encoding 'yuv422'"):
        cv.image_to_rgb(Image(height=H, width=W, encoding="yuv422", step=2 * W,
                              data=array.array("B", bytes(2 * W * H))))
    with pytest.raises(ConversionError, match="unsupported colour encoding '16UC1'"):
        cv.image_to_rgb(cv.depth_to_image(np.ones((H, W)), encoding="16UC1"))
    short = Image(height=H, width=W, encoding="rgb8", step=W * 3,
                  data=array.array("B", bytes(msg.data)[:-1]))
    with pytest.raises(ConversionError, match="data holds"):
        cv.image_to_rgb(short)
    with pytest.raises(ConversionError, match="step 14 is less than"):
        cv.image_to_rgb(Image(height=H, width=W, encoding="rgb8", step=14,
                              data=array.array("B", bytes(14 * H))))
    with pytest.raises(ConversionError, match="0x6"):
        cv.image_to_rgb(Image(height=H, width=0, encoding="rgb8", step=0))
    with pytest.raises(ConversionError, match=r"\[H, W, 3\] uint8"):
        cv.rgb_to_image(rgb.astype(np.float32))
    with pytest.raises(ConversionError):
        cv.rgb_to_image(rgb[..., :2])
    with pytest.raises(ConversionError, match="unsupported colour encoding"):
        cv.rgb_to_image(rgb, encoding="8UC3")


# --------------------------------------------------------------------------- depth


@pytest.mark.parametrize("pad", [0, 2])
@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_16uc1_millimetres(rng, pad, bigendian):
    mm = rng.integers(0, 65536, (H, W), dtype=np.uint16)
    mm[0, 0] = 0
    depth = cv.image_to_depth(_image(mm[..., None], "16UC1", pad, bigendian))
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_allclose(depth, mm.astype(np.float64) / 1000.0, rtol=1e-6)
    assert depth[0, 0] == 0.0


@pytest.mark.parametrize("pad", [0, 4])
@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_32fc1_metres_invalid_to_zero(rng, pad, bigendian):
    metres = rng.uniform(0.1, 8.0, (H, W)).astype(np.float32)
    raw = metres.copy()
    raw[0, :4] = [np.nan, np.inf, -1.0, 0.0]
    depth = cv.image_to_depth(_image(raw[..., None], "32FC1", pad, bigendian))
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(depth[0, :4], 0.0)
    np.testing.assert_array_equal(depth[1:], metres[1:])


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_depth_round_trips(rng, encoding):
    metres = rng.uniform(0.2, 6.0, (H, W)).astype(np.float32)
    metres[2, 2] = 0.0
    metres[3, 3] = np.nan
    msg = cv.depth_to_image(metres, T_NS, "cam", encoding)
    assert msg.encoding == encoding and msg.step == W * (2 if encoding == "16UC1" else 4)
    out = cv.image_to_depth(msg)
    expected = np.nan_to_num(metres, nan=0.0)
    if encoding == "16UC1":
        np.testing.assert_allclose(out, expected, atol=0.5e-3 + 1e-6)
    else:
        np.testing.assert_array_equal(out, expected)
    assert out[3, 3] == 0.0
    far = cv.image_to_depth(cv.depth_to_image(np.full((2, 2), 70.0), encoding="16UC1"))
    np.testing.assert_array_equal(far, 0.0)  # beyond 65.535 m: invalid, not wrapped


def test_depth_errors():
    with pytest.raises(ConversionError, match="unsupported depth encoding 'rgb8'"):
        cv.image_to_depth(cv.rgb_to_image(np.zeros((2, 2, 3), np.uint8)))
    with pytest.raises(ConversionError, match="data holds 7 bytes"):
        cv.image_to_depth(Image(height=2, width=2, encoding="16UC1", step=4,
                                data=array.array("B", bytes(7))))
    with pytest.raises(ConversionError, match="float"):
        cv.depth_to_image(np.zeros((2, 2), np.uint16))
    with pytest.raises(ConversionError, match="unsupported depth encoding"):
        cv.depth_to_image(np.zeros((2, 2)), encoding="mono16")


# --------------------------------------------------------------------------- camera info


def test_camera_info_round_trip_and_errors():
    k = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    msg = cv.intrinsics_to_camera_info(k, T_NS, "cam")
    assert msg.distortion_model == "plumb_bob" and len(msg.d) == 5
    np.testing.assert_array_equal(np.reshape(msg.k, (3, 3)), k.K)
    np.testing.assert_array_equal(np.reshape(msg.p, (3, 4))[:, :3], k.K)
    assert cv.camera_info_to_intrinsics(msg) == k
    plain = cv.camera_info_to_intrinsics(cv.intrinsics_to_camera_info(k.undistorted()))
    assert plain.distortion == (0.0,) * 5 and not plain.has_distortion

    binned = cv.intrinsics_to_camera_info(k)
    binned.binning_x = binned.binning_y = 2
    assert cv.camera_info_to_intrinsics(binned) == Intrinsics(
        k.fx / 2, k.fy / 2, k.cx / 2, k.cy / 2, 320, 240, k.distortion)
    roi = cv.intrinsics_to_camera_info(k)
    roi.roi.x_offset, roi.roi.y_offset, roi.roi.width, roi.roi.height = 100, 50, 200, 100
    assert cv.camera_info_to_intrinsics(roi) == Intrinsics(
        k.fx, k.fy, k.cx - 100, k.cy - 50, 200, 100, k.distortion)

    with pytest.raises(ConversionError, match="zero focal length"):
        cv.camera_info_to_intrinsics(CameraInfo(width=640, height=480))
    zero_size = cv.intrinsics_to_camera_info(k)
    zero_size.width = 0
    with pytest.raises(ConversionError, match="image size"):
        cv.camera_info_to_intrinsics(zero_size)
    fisheye = cv.intrinsics_to_camera_info(k)
    fisheye.distortion_model = "equidistant"
    with pytest.raises(ConversionError, match="unsupported distortion model 'equidistant'"):
        cv.camera_info_to_intrinsics(fisheye)


# --------------------------------------------------------------------------- poses


def _random_pose(rng) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(size=3) * 2.0), rng.uniform(-5, 5, 3))


def test_pose_round_trips_and_quaternion_order(rng):
    for _ in range(20):
        T = _random_pose(rng)
        msg = cv.matrix_to_pose_stamped(T, T_NS)
        assert msg.header.frame_id == "map" and cv.stamp_to_ns(msg.header.stamp) == T_NS
        q = msg.pose.orientation
        assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0) and q.w >= 0
        np.testing.assert_allclose(cv.pose_stamped_to_matrix(msg), T, atol=1e-12)
    # A 90 degree turn about z: quaternion (0, 0, sin 45, cos 45) in x, y, z, w fields.
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose = cv.matrix_to_pose(make_pose(Rz, np.array([1.0, 2.0, 3.0])))
    o = pose.orientation
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], [0, 0, math.sqrt(0.5), math.sqrt(0.5)])
    assert (pose.position.x, pose.position.y, pose.position.z) == (1.0, 2.0, 3.0)


def test_pose_normalises_and_rejects_bad_quaternions():
    pose = Pose(orientation=Quaternion(x=0.0, y=0.0, z=2.0, w=2.0))
    np.testing.assert_allclose(cv.pose_to_matrix(pose)[:3, :3],
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    for bad in ((0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)):
        with pytest.raises(ConversionError, match="quaternion"):
            cv.pose_to_matrix(Pose(orientation=Quaternion(x=bad[0], y=bad[1], z=bad[2],
                                                          w=bad[3])))
    with pytest.raises(ConversionError, match="rigid"):
        cv.matrix_to_pose(np.diag([2.0, 1.0, 1.0, 1.0]))
    # A rotation stored with 4 decimals (as pose files hold) converts to a unit quaternion.
    T = np.round(make_pose(so3_exp(np.array([0.3, -1.2, 0.7])), np.ones(3)), 4)
    q = cv.matrix_to_pose(T).orientation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    np.testing.assert_allclose(cv.pose_to_matrix(cv.matrix_to_pose(T)), T, atol=1e-4)
    with pytest.raises(ConversionError, match="rigid"):
        cv.matrix_to_pose(np.full((4, 4), np.nan))
    with pytest.raises(ConversionError, match=">= 0"):
        cv.ns_to_stamp(-1)


# --------------------------------------------------------------------------- map updates


def _hand_snapshot(rng) -> MapSnapshot:
    shapes = [(2, 3), (16, 8, 2), (32, 80), (32,), ()]
    names = ["bounds", "grid.table", "geo.0.weight", "geo.0.bias", "scalar"]
    data = rng.normal(size=sum(math.prod(s) for s in shapes)).astype(np.float32)
    return MapSnapshot(version=7, names=names, shapes=shapes, data=data,
                       bounds=np.array([[-1.0, -2.0, -0.5], [3.0, 2.0, 2.5]]))


def _assert_same_snapshot(a: MapSnapshot, b: MapSnapshot) -> None:
    assert a.version == b.version and a.names == b.names
    assert [tuple(s) for s in a.shapes] == [tuple(s) for s in b.shapes]
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(np.reshape(a.bounds, (2, 3)), b.bounds)


def test_map_update_round_trip_of_a_hand_built_snapshot(rng):
    snap = _hand_snapshot(rng)
    msg = cv.snapshot_to_map_update(snap, "permutohedral", T_NS)
    assert msg.encoding_kind == "permutohedral" and msg.version == 7
    assert list(msg.shape_ranks) == [2, 3, 2, 1, 0]
    assert list(msg.offsets) == [0, 6, 262, 2822, 2854]
    assert list(msg.counts) == [6, 256, 2560, 32, 1]
    assert list(msg.shape_dims) == [2, 3, 16, 8, 2, 32, 80, 32]
    assert msg.data.typecode == "f" and len(msg.data) == snap.data.size
    back = cv.map_update_to_snapshot(msg)
    _assert_same_snapshot(snap, back)
    assert back.data.flags.writeable and back.data.dtype == np.float32


def test_map_update_round_trip_of_a_real_implicit_map():
    import torch

    from nis_slam_core.config import config_from_dict
    from nis_slam_core.model import ImplicitMap

    torch.set_num_threads(1)
    cfg = config_from_dict({"encoding": {"log2_hashmap_size": 10, "backend": "reference"}})
    bounds = [[-1.0, -1.0, -1.0], [1.0, 2.0, 1.5]]
    source = ImplicitMap(cfg, bounds, n_classes=4)
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    snap = source.snapshot(version=12)
    msg = cv.snapshot_to_map_update(snap, cfg.encoding.kind)
    back = cv.map_update_to_snapshot(msg)
    _assert_same_snapshot(snap, back)

    target = ImplicitMap(cfg, bounds, n_classes=4)
    target.load_snapshot(back)
    points = torch.rand(64, 3) * 2 - 1
    with torch.no_grad():
        a, b = source.query(points), target.query(points)
    torch.testing.assert_close(a.sdf, b.sdf, rtol=0, atol=0)
    torch.testing.assert_close(a.sem_logits, b.sem_logits, rtol=0, atol=0)


def test_map_update_layout_errors(rng):
    snap = _hand_snapshot(rng)

    def broken(**fields):
        msg = cv.snapshot_to_map_update(snap, "permutohedral")
        for name, value in fields.items():
            setattr(msg, name, value)
        return msg

    cases = {
        "6 names, 5 offsets": dict(names=snap.names + ["extra"]),
        "duplicate tensor names": dict(names=["a", "a", "b", "c", "d"]),
        "shape ranks sum": dict(shape_ranks=array.array("I", [2, 3, 2, 1, 1])),
        "has shape": dict(counts=array.array("I", [6, 256, 2560, 33, 1])),
        "contiguously": dict(offsets=array.array("I", [0, 6, 262, 2822, 2855])),
        "non-finite": dict(data=array.array("f", [math.nan] * snap.data.size)),
        "bounds": dict(bounds=np.array([0.0, 0, 0, 0, 1, 1])),
    }
    for match, fields in cases.items():
        with pytest.raises(ConversionError, match=match):
            cv.map_update_to_snapshot(broken(**fields))
    short = MapSnapshot(1, snap.names, snap.shapes, snap.data[:-1], snap.bounds)
    with pytest.raises(ConversionError, match="shapes need"):
        cv.snapshot_to_map_update(short, "permutohedral")


# --------------------------------------------------------------------------- meshes


def _mesh(rng, n_classes=3) -> SemanticMesh:
    vertices = rng.uniform(-1, 1, (7, 3)).astype(np.float32)
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 0, 3]])
    labels = np.array([0, 1, 2, UNKNOWN_LABEL, 1, 0, 2])
    return SemanticMesh(vertices, faces, rng.integers(0, 256, (7, 3), dtype=np.uint8), labels,
                        ("wall", "floor", "chair")[:n_classes], default_palette(n_classes))


def test_semantic_mesh_message_round_trip(rng):
    mesh = _mesh(rng)
    msg = cv.semantic_mesh_to_msg(mesh, map_version=5, stamp_ns=T_NS)
    assert msg.header.frame_id == "map" and msg.map_version == 5
    assert list(msg.labels) == [0, 1, 2, cv.MSG_UNKNOWN_LABEL, 1, 0, 2]
    assert list(msg.triangles) == mesh.faces.reshape(-1).tolist()
    back = cv.msg_to_semantic_mesh(msg)
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.colors, mesh.colors)
    np.testing.assert_array_equal(back.labels, mesh.labels)
    assert back.class_names == mesh.class_names
    np.testing.assert_array_equal(back.class_colors, mesh.class_colors)


def test_semantic_mesh_message_errors(rng):
    msg = cv.semantic_mesh_to_msg(_mesh(rng))
    msg.triangles = array.array("I", [0, 1, 99])
    with pytest.raises(ConversionError, match="out of range"):
        cv.msg_to_semantic_mesh(msg)
    msg = cv.semantic_mesh_to_msg(_mesh(rng))
    msg.vertices = array.array("f", [0.0] * 20)
    with pytest.raises(ConversionError, match="multiples of 3"):
        cv.msg_to_semantic_mesh(msg)
    msg = cv.semantic_mesh_to_msg(_mesh(rng))
    msg.class_colors = array.array("B", [1, 2, 3])
    with pytest.raises(ConversionError, match="1 class colours for 3 classes"):
        cv.msg_to_semantic_mesh(msg)
    with pytest.raises(ConversionError, match="-1..65534"):
        cv.semantic_mesh_to_msg(SemanticMesh(np.zeros((1, 3)), np.zeros((0, 3)),
                                             labels=np.array([70000])))


@pytest.mark.parametrize("color_by", ["rgb", "semantic"])
def test_marker_triangle_list_has_a_coloured_point_per_corner(rng, color_by):
    mesh = _mesh(rng)
    marker = cv.semantic_mesh_to_marker(mesh, color_by=color_by, stamp_ns=T_NS)
    assert marker.type == Marker.TRIANGLE_LIST and marker.action == Marker.ADD
    assert marker.header.frame_id == "map" and cv.stamp_to_ns(marker.header.stamp) == T_NS
    assert marker.pose.orientation.w == 1.0 and marker.scale.x == 1.0
    corners = mesh.faces.reshape(-1)
    assert len(marker.points) == len(marker.colors) == 3 * mesh.num_faces
    xyz = np.array([[p.x, p.y, p.z] for p in marker.points])
    np.testing.assert_allclose(xyz, mesh.vertices[corners], rtol=1e-7)
    rgb = np.array([[c.r, c.g, c.b] for c in marker.colors])
    if color_by == "rgb":
        expected = mesh.colors[corners] / 255.0
    else:
        palette = np.vstack([mesh.class_colors, [[0, 0, 0]]])  # unknown -> black
        expected = palette[mesh.labels[corners]] / 255.0
    np.testing.assert_allclose(rgb, expected, atol=1e-6)
    assert all(c.a == 1.0 for c in marker.colors)
    with pytest.raises(ConversionError, match="color_by"):
        cv.semantic_mesh_to_marker(mesh, color_by="depth")


@pytest.mark.parametrize("color_by", ["rgb", "semantic"])
def test_marker_cdr_equals_the_object_marker(rng, color_by):
    from rclpy.serialization import deserialize_message

    mesh = _mesh(rng)
    for frame_id, ns in (("map", "nis_slam_mesh"), ("a_longer_frame", "n")):  # other offsets
        raw = cv.semantic_mesh_to_marker_cdr(mesh, color_by, T_NS, frame_id, ns, 3)
        expected = cv.semantic_mesh_to_marker(mesh, color_by, T_NS, frame_id, ns, 3)
        assert deserialize_message(raw, Marker) == expected
    empty = SemanticMesh(np.zeros((0, 3)), np.zeros((0, 3)))
    assert deserialize_message(cv.semantic_mesh_to_marker_cdr(empty), Marker) == \
        cv.semantic_mesh_to_marker(empty)


def test_marker_cdr_of_a_large_mesh_is_fast(rng):
    import time

    from rclpy.serialization import deserialize_message

    n, m = 50_000, 100_000
    mesh = SemanticMesh(rng.uniform(-1, 1, (n, 3)), rng.integers(0, n, (m, 3)),
                        labels=rng.integers(0, 10, n))
    t0 = time.perf_counter()
    raw = cv.semantic_mesh_to_marker_cdr(mesh)
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0, elapsed  # the object form takes several seconds here
    assert len(raw) > 3 * m * (24 + 16)
    small = SemanticMesh(mesh.vertices, mesh.faces[:100], labels=mesh.labels)
    back = deserialize_message(cv.semantic_mesh_to_marker_cdr(small), Marker)
    corners = small.faces.reshape(-1)
    np.testing.assert_array_equal([[p.x, p.y, p.z] for p in back.points],
                                  small.vertices[corners].astype(np.float64))


# --------------------------------------------------------------------------- segmentation


def _semantics(rng, h, w, c):
    logits = rng.normal(size=(h, w, c))
    probs = (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).astype(np.float32)
    return probs.argmax(-1).astype(np.uint16), probs.max(-1), probs


def test_segmentation_round_trip_and_errors(rng):
    labels, conf, probs = _semantics(rng, 4, 6, 3)
    names = ("wall", "floor", "chair")
    msg = cv.segmentation_to_msg(SegmentationResult(labels, conf, probs), names, T_NS, "cam")
    assert (msg.width, msg.height, msg.num_classes) == (6, 4, 3)
    result, back_names = cv.msg_to_segmentation(msg)
    assert back_names == names
    np.testing.assert_array_equal(result.labels, labels)
    np.testing.assert_array_equal(result.confidence, conf)
    np.testing.assert_array_equal(result.probabilities, probs)

    without = cv.segmentation_to_msg(SegmentationResult(labels, conf, None), names)
    assert len(without.class_probabilities) == 0
    assert cv.msg_to_segmentation(without)[0].probabilities is None

    with pytest.raises(ConversionError, match="labels' resolution"):
        cv.segmentation_to_msg(SegmentationResult(labels, conf, probs[::2, ::2]), names)
    with pytest.raises(ConversionError, match="labels must be in 0..1"):
        cv.segmentation_to_msg(SegmentationResult(labels, conf, None), names[:2])
    bad = cv.segmentation_to_msg(SegmentationResult(labels, conf, probs), names)
    bad.class_probabilities = array.array("f", probs.reshape(-1)[:-1].tolist())
    with pytest.raises(ConversionError, match="71 class probabilities"):
        cv.msg_to_segmentation(bad)
    bad = cv.segmentation_to_msg(SegmentationResult(labels, conf, probs), names)
    bad.class_names = ["wall"]
    with pytest.raises(ConversionError, match="1 class names"):
        cv.msg_to_segmentation(bad)
    bad = cv.segmentation_to_msg(SegmentationResult(labels, conf, probs), names)
    bad.width = 5
    with pytest.raises(ConversionError, match="for 5x4 pixels"):
        cv.msg_to_segmentation(bad)


# --------------------------------------------------------------------------- keyframes


def test_keyframe_round_trip_with_semantics_at_a_lower_resolution(rng):
    h, w = 12, 16
    color = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 4.0, (h, w)).astype(np.float32)
    depth[0, 0] = 0.0
    labels, conf, probs = _semantics(rng, 3, 4, 5)
    pose = look_at_pose(np.array([1.0, -2.0, 1.5]), np.zeros(3))
    kf = KeyframeData(index=41, stamp_ns=T_NS, color=color, depth=depth, pose=pose,
                      intrinsics=Intrinsics(20.0, 21.0, 7.5, 5.5, w, h), is_keyframe=False,
                      num_classes=5, labels=labels, confidence=conf, probabilities=probs)
    msg = cv.keyframe_to_msg(kf)
    assert (msg.color.encoding, msg.depth.encoding) == ("rgb8", "32FC1")
    assert (msg.semantic_width, msg.semantic_height, msg.frame_index) == (4, 3, 41)
    back = cv.msg_to_keyframe(msg)
    assert (back.index, back.stamp_ns, back.is_keyframe, back.num_classes) == (41, T_NS, False, 5)
    np.testing.assert_array_equal(back.color, color)
    np.testing.assert_array_equal(back.depth, depth)
    np.testing.assert_allclose(back.pose, pose, atol=1e-12)
    assert back.intrinsics == kf.intrinsics
    np.testing.assert_array_equal(back.labels, labels)
    np.testing.assert_array_equal(back.confidence, conf)
    np.testing.assert_array_equal(back.probabilities, probs)

    plain = KeyframeData(index=0, stamp_ns=0, color=color, depth=depth, pose=np.eye(4),
                         intrinsics=kf.intrinsics)
    back = cv.msg_to_keyframe(cv.keyframe_to_msg(plain))
    assert back.labels is None and back.probabilities is None and back.is_keyframe

    with pytest.raises(ConversionError, match="intrinsics are not at the colour"):
        cv.keyframe_to_msg(KeyframeData(0, 0, color, depth, np.eye(4),
                                        Intrinsics(20.0, 21.0, 7.5, 5.5, 8, 6)))
    with pytest.raises(ConversionError, match="differ"):
        cv.keyframe_to_msg(KeyframeData(0, 0, color, depth[:-1], np.eye(4), kf.intrinsics))
    bad = cv.keyframe_to_msg(kf)
    bad.fx = 0.0
    with pytest.raises(ConversionError, match="focal"):
        cv.msg_to_keyframe(bad)
    bad = cv.keyframe_to_msg(kf)
    bad.semantic_width = 0
    with pytest.raises(ConversionError, match="zero semantic size"):
        cv.msg_to_keyframe(bad)


def test_big_arrays_convert_without_python_loops(rng):
    """A 640x480 keyframe with 10-class probabilities and an 8 MiB map update convert in well
    under a second each (a per-element Python loop would take several seconds)."""
    import time

    h, w = 480, 640
    labels, conf, probs = _semantics(rng, h // 4, w // 4, 10)
    kf = KeyframeData(0, T_NS, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                      rng.uniform(0.3, 4, (h, w)).astype(np.float32), np.eye(4),
                      Intrinsics(500.0, 500.0, 319.5, 239.5, w, h), True, 10, labels, conf, probs)
    snap = MapSnapshot(1, ["grid.table"], [(16, 65536, 2)],
                       rng.normal(size=16 * 65536 * 2).astype(np.float32),
                       np.array([[0.0, 0, 0], [1, 1, 1]]))
    t0 = time.perf_counter()
    back = cv.msg_to_keyframe(cv.keyframe_to_msg(kf))
    snap_back = cv.map_update_to_snapshot(cv.snapshot_to_map_update(snap, "permutohedral"))
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(back.probabilities, probs)
    np.testing.assert_array_equal(snap_back.data, snap.data)
    assert elapsed < 1.0, elapsed


def test_every_built_message_survives_rclpy_serialization(rng):
    """What the converters build is valid for the ROS type support (field types, fixed array
    sizes): rclpy's CDR serialiser takes it and the round trip decodes to the same content."""
    from rclpy.serialization import deserialize_message, serialize_message

    labels, conf, probs = _semantics(rng, 3, 4, 3)
    kf = KeyframeData(3, T_NS, rng.integers(0, 256, (12, 16, 3), dtype=np.uint8),
                      rng.uniform(0.3, 4, (12, 16)).astype(np.float32), np.eye(4),
                      Intrinsics(20.0, 21.0, 7.5, 5.5, 16, 12), True, 3, labels, conf, probs)
    mesh = _mesh(rng)
    built = [
        (cv.rgb_to_image(rng.integers(0, 256, (4, 5, 3), dtype=np.uint8), T_NS, "c"),
         cv.image_to_rgb),
        (cv.depth_to_image(rng.uniform(0.5, 2, (4, 5)), T_NS, "c", "16UC1"), cv.image_to_depth),
        (cv.intrinsics_to_camera_info(Intrinsics(500.0, 500.0, 2.0, 1.5, 5, 4)),
         cv.camera_info_to_intrinsics),
        (cv.matrix_to_pose_stamped(_random_pose(rng), T_NS), cv.pose_stamped_to_matrix),
        (cv.snapshot_to_map_update(_hand_snapshot(rng), "permutohedral", T_NS),
         lambda m: cv.map_update_to_snapshot(m).data),
        (cv.semantic_mesh_to_msg(mesh, 2, T_NS), lambda m: cv.msg_to_semantic_mesh(m).labels),
        (cv.semantic_mesh_to_marker(mesh), lambda m: [(p.x, p.y, p.z) for p in m.points]),
        (cv.segmentation_to_msg(SegmentationResult(labels, conf, probs), "abc", T_NS),
         lambda m: cv.msg_to_segmentation(m)[0].probabilities),
        (cv.keyframe_to_msg(kf), lambda m: cv.msg_to_keyframe(m).probabilities),
    ]
    for msg, decode in built:
        back = deserialize_message(serialize_message(msg), type(msg))
        assert back == msg, type(msg).__name__
        a, b = decode(msg), decode(back)
        np.testing.assert_array_equal(np.asarray(a if not isinstance(a, Intrinsics) else a.K),
                                      np.asarray(b if not isinstance(b, Intrinsics) else b.K))


def test_path_poses_rebuilds_only_new_and_refined_poses():
    poses = np.stack([make_pose(so3_exp(np.array([0.0, 0.05 * i, 0.0])), np.array([0.1 * i, 0, 0]))
                      for i in range(8)])
    stamps = np.arange(8, dtype=np.int64) * 33_000_000
    path = cv.PathPoses(max_length=5)
    first = path.update(stamps[:6], poses[:6])
    assert [cv.stamp_to_ns(m.header.stamp) for m in first] == list(stamps[1:6])  # the newest five
    refined = poses.copy()
    refined[4, 0, 3] += 0.01  # bundle adjustment moved one pose
    second = path.update(stamps, refined)
    assert [cv.stamp_to_ns(m.header.stamp) for m in second] == list(stamps[3:8])
    assert second[0] is first[2] and second[2] is first[4]  # unchanged: the same messages
    assert second[1] is not first[3]  # pose 4 rebuilt
    for m, T in zip(second, refined[3:]):
        np.testing.assert_allclose(cv.pose_stamped_to_matrix(m), T, atol=1e-9)
    after_reset = path.update(stamps[:2] + 5, poses[:2])  # a new map: other stamps, all rebuilt
    assert [cv.stamp_to_ns(m.header.stamp) for m in after_reset] == list(stamps[:2] + 5)
    assert path.update(stamps[:0], poses[:0]) == []
