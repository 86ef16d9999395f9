"""Conversions between ROS 2 messages and the core's numpy / dataclass types.

Pure functions, no node, no rclpy initialisation. Units: metres, seconds as integer
nanoseconds (``stamp_ns``), images ``[H, W, 3]`` uint8 RGB and ``[H, W]`` float32 metres
(0 = invalid). Poses are 4x4 float64 camera-to-world matrices (``nis_slam_core.geometry``
conventions: OpenCV camera axes, quaternions ``(qx, qy, qz, qw)``).

Array fields are built with one buffer copy (``array.array`` from the numpy buffer: rclpy's
fast path) and read with ``np.frombuffer`` (no per-element Python loop), except the Marker's
``points`` / ``colors``, which ROS defines as lists of message objects: for large meshes
:func:`semantic_mesh_to_marker_cdr` writes the serialized Marker with numpy instead.

Bad input raises :class:`ConversionError` naming the field. The core modules holding torch or
onnxruntime (``model``, ``mesh``, ``segmentation``) are imported only by the functions that
need them, so an image-only user (the bag converter, the segmentation node) does not pay for
them.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker

from nis_slam_core.datasets.base import POSE_RIGID_ATOL
from nis_slam_core.geometry import Intrinsics, is_rigid_transform, quat_to_rotmat, rotmat_to_quat
from nis_slam_msgs.msg import Keyframe as KeyframeMsg
from nis_slam_msgs.msg import MapUpdate as MapUpdateMsg
from nis_slam_msgs.msg import Segmentation as SegmentationMsg
from nis_slam_msgs.msg import SemanticMesh as SemanticMeshMsg

if TYPE_CHECKING:
    from nis_slam_core.mesh import SemanticMesh
    from nis_slam_core.model import MapSnapshot
    from nis_slam_core.segmentation.result import SegmentationResult

MAP_FRAME = "map"

#: Colour encodings accepted by :func:`image_to_rgb`: channels and the order of R, G, B in them.
COLOR_ENCODINGS: dict[str, tuple[int, tuple[int, int, int]]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
    "mono8": (1, (0, 0, 0)),
}

#: Depth encodings accepted by :func:`image_to_depth`: pixel type and metres per unit.
DEPTH_ENCODINGS: dict[str, tuple[np.dtype, float]] = {
    "16UC1": (np.dtype(np.uint16), 1e-3),  # millimetres, 0 = invalid
    "32FC1": (np.dtype(np.float32), 1.0),  # metres, 0 / NaN / inf / negative = invalid
}

#: Label value a SemanticMesh message uses for an unlabelled vertex (core ``UNKNOWN_LABEL``).
MSG_UNKNOWN_LABEL = 0xFFFF



class ConversionError(ValueError):
    """A message or array that cannot be converted: unsupported encoding, inconsistent sizes,
    step or data length, non-finite values, uncalibrated camera."""


# --------------------------------------------------------------------------- stamps, headers


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> builtin_interfaces/Time."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ConversionError(f"stamp must be >= 0 ns, got {stamp_ns}")
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    if sec >= 2**31:
        raise ConversionError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time")
    return Time(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int = 0, frame_id: str = "") -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# --------------------------------------------------------------------------- array fields


def _to_array(typecode: str, values: np.ndarray, dtype: type) -> array.array:
    """numpy -> array.array of ``typecode`` (native byte order) with a single copy."""
    out = array.array(typecode)
    out.frombytes(np.ascontiguousarray(values, dtype=dtype).reshape(-1).view(np.uint8).data)
    return out


def _from_field(values, dtype: type, name: str) -> np.ndarray:
    """A message array field (array.array, numpy, bytes or list) -> 1-D numpy ``dtype`` view
    or copy. Integer fields must already fit ``dtype``."""
    dtype = np.dtype(dtype)
    if isinstance(values, np.ndarray):
        return values.reshape(-1).astype(dtype, copy=False)
    if isinstance(values, array.array):
        if values.itemsize != dtype.itemsize:
            raise ConversionError(f"{name}: array typecode {values.typecode!r} is not {dtype}")
        return np.frombuffer(values, dtype=dtype)
    if isinstance(values, (bytes, bytearray, memoryview)):
        return np.frombuffer(values, dtype=dtype)
    return np.asarray(values, dtype=dtype).reshape(-1)


# --------------------------------------------------------------------------- images


def _pixels(msg: Image, dtype: np.dtype, channels: int) -> np.ndarray:
    """The [H, W, channels] pixels of ``msg`` (a view into msg.data when rows are unpadded),
    honouring ``step`` and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ConversionError(f"image is {w}x{h} pixels")
    row_bytes = w * channels * dtype.itemsize
    if step < row_bytes:
        raise ConversionError(
            f"{msg.encoding} image: step {step} is less than width * pixel size = {row_bytes}")
    buf = _from_field(msg.data, np.uint8, "data")
    if buf.size != step * h:
        raise ConversionError(
            f"{msg.encoding} image: data holds {buf.size} bytes, step * height = {step * h}")
    if step != row_bytes:
        buf = np.ascontiguousarray(buf.reshape(h, step)[:, :row_bytes])
    order = ">" if msg.is_bigendian else "<"
    return buf.view(dtype.newbyteorder(order) if dtype.itemsize > 1 else dtype).reshape(
        h, w, channels)


def image_to_rgb(msg: Image) -> np.ndarray:
    """sensor_msgs/Image in any of ``COLOR_ENCODINGS`` -> new [H, W, 3] uint8 RGB array."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise ConversionError(
            f"unsupported colour encoding {msg.encoding!r}; expected one of "
            f"{sorted(COLOR_ENCODINGS)}")
    channels, order = COLOR_ENCODINGS[msg.encoding]
    pixels = _pixels(msg, np.dtype(np.uint8), channels)
    if channels == 3 and order == (0, 1, 2):
        return pixels.copy()  # rgb8: a plain copy (a channel gather costs ~10x as much)
    if channels == 3 and order == (2, 1, 0):
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(pixels[..., list(order)])


def rgb_to_image(rgb: np.ndarray, stamp_ns: int = 0, frame_id: str = "",
                 encoding: str = "rgb8") -> Image:
    """[H, W, 3] uint8 RGB -> sensor_msgs/Image in ``encoding`` (one of ``COLOR_ENCODINGS``;
    rgba8/bgra8 get alpha 255, mono8 is OpenCV's luma, lossy unless the image is grey)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or rgb.size == 0:
        raise ConversionError(
            f"colour image must be [H, W, 3] uint8, got {rgb.dtype} {list(rgb.shape)}")
    if encoding not in COLOR_ENCODINGS:
        raise ConversionError(f"unsupported colour encoding {encoding!r}")
    if encoding == "mono8":
        pixels = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)[..., None]
    else:
        channels, order = COLOR_ENCODINGS[encoding]
        pixels = np.empty(rgb.shape[:2] + (channels,), np.uint8)
        pixels[..., list(order)] = rgb
        if channels == 4:
            pixels[..., 3] = 255
    return _image_msg(pixels, stamp_ns, frame_id, encoding)


def _image_msg(pixels: np.ndarray, stamp_ns: int, frame_id: str, encoding: str) -> Image:
    h, w = pixels.shape[:2]
    return Image(header=make_header(stamp_ns, frame_id), height=h, width=w, encoding=encoding,
                 is_bigendian=0, step=pixels.nbytes // h,
                 data=_to_array("B", pixels.view(np.uint8), np.uint8))


def labels_to_image(labels: np.ndarray, stamp_ns: int = 0, frame_id: str = "") -> Image:
    """[H,W] integer class ids (0..65535) -> 16UC1 sensor_msgs/Image."""
    return _image_msg(np.ascontiguousarray(labels, dtype=np.uint16), stamp_ns, frame_id, "16UC1")


def image_to_depth(msg: Image) -> np.ndarray:
    """16UC1 (millimetres) or 32FC1 (metres) sensor_msgs/Image -> new [H, W] float32 metres,
    invalid pixels (0, NaN, inf, negative) 0."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise ConversionError(
            f"unsupported depth encoding {msg.encoding!r}; expected one of "
            f"{sorted(DEPTH_ENCODINGS)}")
    dtype, scale = DEPTH_ENCODINGS[msg.encoding]
    raw = _pixels(msg, dtype, 1)[..., 0]
    depth = raw.astype(np.float32)  # always a native-order copy
    if scale != 1.0:
        depth *= np.float32(scale)
    if not np.issubdtype(dtype, np.unsignedinteger):  # unsigned millimetres are finite and >= 0
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def depth_to_image(depth: np.ndarray, stamp_ns: int = 0, frame_id: str = "",
                   encoding: str = "32FC1") -> Image:
    """[H, W] metres -> 32FC1 (metres) or 16UC1 (rounded millimetres) sensor_msgs/Image.
    Invalid pixels (non-finite, <= 0) become 0; 16UC1 also writes 0 beyond 65.535 m."""
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0 or not np.issubdtype(depth.dtype, np.floating):
        raise ConversionError(f"depth must be a float [H, W] array, got {depth.dtype} "
                              f"{list(depth.shape)}")
    if encoding not in DEPTH_ENCODINGS:
        raise ConversionError(f"unsupported depth encoding {encoding!r}")
    metres = depth.astype(np.float32)
    metres[~np.isfinite(metres) | (metres <= 0)] = 0.0
    if encoding == "16UC1":
        mm = np.rint(metres * np.float32(1000.0))
        mm[mm > np.iinfo(np.uint16).max] = 0
        pixels = mm.astype(np.uint16)
    else:
        pixels = metres
    return _image_msg(pixels[..., None], stamp_ns, frame_id, encoding)


# --------------------------------------------------------------------------- camera info

#: CameraInfo distortion models whose coefficients are OpenCV's (k1, k2, p1, p2[, k3, ...]).
_OPENCV_DISTORTION_MODELS = {"plumb_bob", "rational_polynomial"}


def camera_info_to_intrinsics(msg: CameraInfo) -> Intrinsics:
    """sensor_msgs/CameraInfo -> Intrinsics of the published image.

    Binning and a region of interest are applied (as ROS image_geometry does: the K matrix is
    of the full-resolution sensor). Raises ConversionError for an uncalibrated camera (zero
    focal length), a zero image size or a non-OpenCV distortion model with non-zero terms.
    """
    k = _from_field(msg.k, np.float64, "k")
    if k.size != 9:
        raise ConversionError(f"camera info k must have 9 entries, got {k.size}")
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if fx == 0.0 or fy == 0.0:
        raise ConversionError(f"camera info has zero focal length (fx={fx}, fy={fy}): "
                              "the camera is not calibrated")
    d = tuple(float(x) for x in _from_field(msg.d, np.float64, "d"))
    model = msg.distortion_model
    if any(d) and model not in _OPENCV_DISTORTION_MODELS:
        raise ConversionError(f"unsupported distortion model {model!r} (expected one of "
                              f"{sorted(_OPENCV_DISTORTION_MODELS)})")
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    roi = msg.roi
    x0, y0, width, height = 0, 0, int(msg.width), int(msg.height)
    if roi.width and roi.height and (roi.width, roi.height) != (width, height):
        x0, y0, width, height = (int(roi.x_offset), int(roi.y_offset), int(roi.width),
                                 int(roi.height))
    try:
        return Intrinsics(fx / bx, fy / by, (cx - x0) / bx, (cy - y0) / by,
                          width // bx, height // by, d)
    except ValueError as e:
        raise ConversionError(f"camera info: {e}") from None


def intrinsics_to_camera_info(intrinsics: Intrinsics, stamp_ns: int = 0,
                              frame_id: str = "") -> CameraInfo:
    """Intrinsics -> sensor_msgs/CameraInfo (plumb_bob with up to 5 coefficients,
    rational_polynomial with more; identity R; P = [K | 0])."""
    k = intrinsics.K
    p = np.zeros((3, 4))
    p[:, :3] = k
    d = np.asarray(intrinsics.distortion, dtype=np.float64)
    model = "rational_polynomial" if d.size > 5 else "plumb_bob"
    if d.size < 5:
        d = np.concatenate([d, np.zeros(5 - d.size)])
    return CameraInfo(
        header=make_header(stamp_ns, frame_id), height=intrinsics.height,
        width=intrinsics.width, distortion_model=model, d=_to_array("d", d, np.float64),
        k=k.reshape(-1), r=np.eye(3).reshape(-1), p=p.reshape(-1))


# --------------------------------------------------------------------------- poses


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 float64 camera-to-world. The quaternion is normalised;
    a zero or non-finite quaternion or position is a ConversionError."""
    p, q = pose.position, pose.orientation
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ConversionError(f"pose position is not finite: {t.tolist()}")
    try:
        rot = quat_to_rotmat(quat)  # normalises
    except ValueError:
        raise ConversionError(f"pose orientation must be a finite non-zero quaternion, got "
                              f"{quat.tolist()}") from None
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = t
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    """4x4 rigid transform -> geometry_msgs/Pose (unit quaternion, w >= 0). Rotations need
    only be as orthonormal as the dataset readers accept (``POSE_RIGID_ATOL``: pose files
    hold few decimals); the quaternion is always unit."""
    T = np.asarray(T, dtype=np.float64)
    if not is_rigid_transform(T, atol=POSE_RIGID_ATOL):
        raise ConversionError("pose must be a finite 4x4 rigid transform")
    x, y, z, w = rotmat_to_quat(T[:3, :3])
    return Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def matrix_to_pose_stamped(T: np.ndarray, stamp_ns: int = 0,
                           frame_id: str = MAP_FRAME) -> PoseStamped:
    return PoseStamped(header=make_header(stamp_ns, frame_id), pose=matrix_to_pose(T))


class PathPoses:
    """The PoseStamped list of a nav_msgs/Path over the newest ``max_length`` poses of a
    trajectory that grows and whose poses get refined. Messages are kept between calls and
    built again only for poses (or stamps) that changed, so publishing a long path costs
    its new and refined poses, not its length."""

    def __init__(self, max_length: int, frame_id: str = MAP_FRAME):
        self.max_length = max_length
        self.frame_id = frame_id
        self._stamps = np.zeros(0, np.int64)
        self._poses = np.zeros((0, 4, 4))
        self._msgs: list[PoseStamped] = []

    def update(self, stamps_ns: np.ndarray, poses: np.ndarray) -> list[PoseStamped]:
        """``stamps_ns`` [N] (increasing), ``poses`` [N,4,4] camera-to-map (m): the messages
        of the newest ``max_length``."""
        stamps = np.asarray(stamps_ns, np.int64)[-self.max_length:]
        poses = np.asarray(poses, np.float64)[-self.max_length:]
        start = int(np.searchsorted(self._stamps, stamps[0])) if len(stamps) else 0
        kept = min(len(self._stamps) - start, len(stamps))
        if kept > 0 and np.array_equal(self._stamps[start:start + kept], stamps[:kept]):
            msgs = self._msgs[start:start + kept]
            moved = ~np.all(self._poses[start:start + kept] == poses[:kept], axis=(1, 2))
            for i in np.flatnonzero(moved):
                msgs[i] = matrix_to_pose_stamped(poses[i], int(stamps[i]), self.frame_id)
        else:
            kept, msgs = 0, []
        msgs += [matrix_to_pose_stamped(poses[i], int(stamps[i]), self.frame_id) for i in range(kept, len(stamps))]
        self._stamps, self._poses, self._msgs = stamps.copy(), poses.copy(), msgs
        return list(msgs)


def pose_stamped_to_matrix(msg: PoseStamped) -> np.ndarray:
    """geometry_msgs/PoseStamped -> 4x4 (its stamp: ``stamp_to_ns(msg.header.stamp)``)."""
    return pose_to_matrix(msg.pose)


# --------------------------------------------------------------------------- map updates


def snapshot_to_map_update(snap: MapSnapshot, encoding_kind: str, stamp_ns: int = 0,
                           frame_id: str = MAP_FRAME) -> MapUpdateMsg:
    """MapSnapshot (flat float32 data + layout) -> nis_slam_msgs/MapUpdate."""
    if len(snap.names) != len(snap.shapes):
        raise ConversionError(f"{len(snap.names)} names but {len(snap.shapes)} shapes")
    counts = np.array([math.prod(s) for s in snap.shapes], dtype=np.int64)
    data = np.asarray(snap.data).reshape(-1)
    if int(counts.sum()) != data.size:
        raise ConversionError(f"snapshot holds {data.size} values, its shapes need "
                              f"{int(counts.sum())}")
    if data.size >= 2**32:
        raise ConversionError(f"snapshot of {data.size} values does not fit uint32 offsets")
    bounds = np.asarray(snap.bounds, dtype=np.float64).reshape(-1)
    if bounds.size != 6:
        raise ConversionError(f"bounds must have 6 values, got {bounds.size}")
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else counts
    dims = [int(d) for s in snap.shapes for d in s]
    return MapUpdateMsg(
        header=make_header(stamp_ns, frame_id), version=int(snap.version),
        encoding_kind=encoding_kind, names=list(snap.names),
        offsets=_to_array("I", offsets, np.uint32), counts=_to_array("I", counts, np.uint32),
        shape_dims=_to_array("I", np.array(dims, dtype=np.int64), np.uint32),
        shape_ranks=_to_array("I", np.array([len(s) for s in snap.shapes]), np.uint32),
        data=_to_array("f", data, np.float32), bounds=bounds)


def map_update_to_snapshot(msg: MapUpdateMsg) -> MapSnapshot:
    """nis_slam_msgs/MapUpdate -> MapSnapshot, validating the layout (tensors contiguous in
    ``names`` order, ranks/dims/counts consistent) and that every value is finite."""
    from nis_slam_core.model import MapSnapshot

    names = [str(n) for n in msg.names]
    offsets = _from_field(msg.offsets, np.uint32, "offsets").astype(np.int64)
    counts = _from_field(msg.counts, np.uint32, "counts").astype(np.int64)
    ranks = _from_field(msg.shape_ranks, np.uint32, "shape_ranks").astype(np.int64)
    dims = _from_field(msg.shape_dims, np.uint32, "shape_dims").astype(np.int64)
    data = _from_field(msg.data, np.float32, "data")
    p = len(names)
    if not (offsets.size == counts.size == ranks.size == p):
        raise ConversionError(f"map update layout: {p} names, {offsets.size} offsets, "
                              f"{counts.size} counts, {ranks.size} shape ranks")
    if len(set(names)) != p:
        raise ConversionError("map update layout: duplicate tensor names")
    if int(ranks.sum()) != dims.size:
        raise ConversionError(f"map update layout: shape ranks sum to {int(ranks.sum())}, "
                              f"shape_dims has {dims.size}")
    starts = np.concatenate([[0], np.cumsum(ranks)])
    shapes = [tuple(int(d) for d in dims[starts[i]:starts[i + 1]]) for i in range(p)]
    for name, shape, count in zip(names, shapes, counts):
        if math.prod(shape) != count:
            raise ConversionError(f"map update layout: {name} has shape {shape} but count "
                                  f"{count}")
    expected = np.concatenate([[0], np.cumsum(counts)[:-1]]) if p else offsets
    if not np.array_equal(offsets, expected) or int(counts.sum()) != data.size:
        raise ConversionError("map update layout: tensors must be stored contiguously in "
                              f"names order covering all {data.size} values")
    if not np.all(np.isfinite(data)):
        raise ConversionError("map update data contains non-finite values")
    bounds = _from_field(msg.bounds, np.float64, "bounds")
    if not np.all(np.isfinite(bounds)) or not np.all(bounds[3:] > bounds[:3]):
        raise ConversionError(f"map update bounds must be finite with max > min, got "
                              f"{bounds.tolist()}")
    return MapSnapshot(version=int(msg.version), names=names, shapes=shapes,
                       data=data.copy(), bounds=bounds.reshape(2, 3).copy())


# --------------------------------------------------------------------------- meshes


def semantic_mesh_to_msg(mesh: SemanticMesh, map_version: int = 0, stamp_ns: int = 0,
                         frame_id: str = MAP_FRAME) -> SemanticMeshMsg:
    """core SemanticMesh -> nis_slam_msgs/SemanticMesh (unknown labels -> 0xFFFF)."""
    labels = np.asarray(mesh.labels, dtype=np.int64)
    if labels.size and (labels.max() >= MSG_UNKNOWN_LABEL or labels.min() < -1):
        raise ConversionError("mesh labels must be in -1..65534")
    labels = np.where(labels < 0, MSG_UNKNOWN_LABEL, labels)
    if mesh.num_vertices >= 2**32:
        raise ConversionError("mesh has too many vertices for uint32 indices")
    names = list(mesh.class_names or ())
    class_colors = (np.zeros((0, 3), np.uint8) if mesh.class_colors is None
                    else np.asarray(mesh.class_colors, np.uint8))
    return SemanticMeshMsg(
        header=make_header(stamp_ns, frame_id),
        vertices=_to_array("f", mesh.vertices, np.float32),
        triangles=_to_array("I", mesh.faces, np.uint32),
        colors=_to_array("B", mesh.colors, np.uint8),
        labels=_to_array("H", labels, np.uint16),
        class_names=names, class_colors=_to_array("B", class_colors, np.uint8),
        map_version=int(map_version))


def msg_to_semantic_mesh(msg: SemanticMeshMsg) -> SemanticMesh:
    """nis_slam_msgs/SemanticMesh -> core SemanticMesh (0xFFFF labels -> UNKNOWN_LABEL)."""
    from nis_slam_core.mesh import UNKNOWN_LABEL, SemanticMesh

    vertices = _from_field(msg.vertices, np.float32, "vertices")
    faces = _from_field(msg.triangles, np.uint32, "triangles")
    colors = _from_field(msg.colors, np.uint8, "colors")
    labels = _from_field(msg.labels, np.uint16, "labels").astype(np.int32)
    class_colors = _from_field(msg.class_colors, np.uint8, "class_colors")
    if vertices.size % 3 or faces.size % 3 or colors.size % 3 or class_colors.size % 3:
        raise ConversionError("mesh vertices, triangles, colours and class colours must hold "
                              "multiples of 3 values")
    if not np.all(np.isfinite(vertices)):
        raise ConversionError("mesh vertices are not finite")
    n_classes = len(msg.class_names)
    if class_colors.size and class_colors.size != 3 * n_classes:
        raise ConversionError(f"{class_colors.size // 3} class colours for {n_classes} classes")
    labels[labels == MSG_UNKNOWN_LABEL] = UNKNOWN_LABEL
    try:
        return SemanticMesh(
            vertices.reshape(-1, 3).copy(), faces.reshape(-1, 3).astype(np.int64),
            colors.reshape(-1, 3).copy(), labels,
            tuple(msg.class_names) if n_classes else None,
            class_colors.reshape(-1, 3).copy() if class_colors.size else None)
    except ValueError as e:
        raise ConversionError(str(e)) from None


def _marker_template(stamp_ns: int, frame_id: str, ns: str, marker_id: int) -> Marker:
    """A TRIANGLE_LIST Marker without points: identity pose, unit scale, opaque white."""
    marker = Marker(header=make_header(stamp_ns, frame_id), ns=ns, id=int(marker_id),
                    type=Marker.TRIANGLE_LIST, action=Marker.ADD)
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = 1.0
    marker.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    return marker


def _marker_corners(mesh: SemanticMesh, color_by: str) -> tuple[np.ndarray, np.ndarray]:
    """(xyz [3M,3] float64 metres, rgba [3M,4] float32 0..1): one row per triangle corner,
    coloured by vertex colour (``"rgb"``) or class (``"semantic"``)."""
    if color_by not in ("rgb", "semantic"):
        raise ConversionError(f"color_by must be 'rgb' or 'semantic', got {color_by!r}")
    if color_by == "semantic":
        from nis_slam_core.mesh import semantic_colored

        mesh = semantic_colored(mesh)
    corners = mesh.faces.reshape(-1)
    rgba = np.ones((corners.size, 4), np.float32)
    rgba[:, :3] = mesh.colors[corners].astype(np.float32) / np.float32(255.0)
    return mesh.vertices[corners].astype(np.float64), rgba


def semantic_mesh_to_marker(mesh: SemanticMesh, color_by: str = "semantic", stamp_ns: int = 0,
                            frame_id: str = MAP_FRAME, ns: str = "nis_slam_mesh",
                            marker_id: int = 0) -> Marker:
    """core SemanticMesh -> visualization_msgs/Marker TRIANGLE_LIST for RViz: one point per
    triangle corner, each with its vertex's colour (``color_by="rgb"``) or class colour
    (``"semantic"``: the mesh palette, else the core default palette; unknown = black).

    ROS defines ``points`` / ``colors`` as lists of message objects: ~10 us per corner to
    build and as much again to publish. For large meshes publish
    :func:`semantic_mesh_to_marker_cdr` instead."""
    xyz, rgba = _marker_corners(mesh, color_by)
    marker = _marker_template(stamp_ns, frame_id, ns, marker_id)
    marker.points = [Point(x=x, y=y, z=z) for x, y, z in xyz.tolist()]
    marker.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in rgba.tolist()]
    return marker


def semantic_mesh_to_marker_cdr(mesh: SemanticMesh, color_by: str = "semantic",
                                stamp_ns: int = 0, frame_id: str = MAP_FRAME,
                                ns: str = "nis_slam_mesh", marker_id: int = 0) -> bytes:
    """The Marker of :func:`semantic_mesh_to_marker` as serialized CDR bytes, for
    ``Publisher.publish(bytes)`` on a Marker publisher: the corner arrays are written with
    numpy into rclpy's own serialization of the point-less marker (building one Point message
    per corner is far too slow for a large mesh). Byte-compatible with rclpy's serialization of the object form."""
    from rclpy.serialization import serialize_message

    xyz, rgba = _marker_corners(mesh, color_by)
    template = _marker_template(stamp_ns, frame_id, ns, marker_id)
    # Serialize with 0, 1 and 2 dummy corners to find where the points count sits (the
    # fields before it have variable-length strings); the colors count follows it directly.
    probes = []
    for k in range(3):
        template.points = [Point(x=1.0)] * k
        template.colors = [ColorRGBA(r=1.0)] * k
        probes.append(serialize_message(template))
    empty = probes[0]
    if empty[:2] != b"\x00\x01":
        raise ConversionError(f"unexpected CDR encapsulation {empty[:4].hex()}")
    at = next((i for i in range(4, len(empty) - 7, 4)
               if np.frombuffer(empty, "<u4", 2, i).tolist() == [0, 0]
               and all(np.frombuffer(p, "<u4", 1, i)[0] == k for k, p in enumerate(probes))),
              None)
    if at is None:
        raise ConversionError("could not locate Marker.points in its CDR serialization")
    count = np.array([xyz.shape[0]], "<u4").tobytes()
    pad = bytes(-at % 8)  # float64 points are 8-aligned from the payload start (at - 4 + 4)
    return b"".join([empty[:at], count, pad, xyz.astype("<f8").tobytes(), count,
                     rgba.astype("<f4").tobytes(), empty[at + 8:]])


# --------------------------------------------------------------------------- segmentation


def _semantic_arrays(labels, confidence, probabilities, width: int, height: int,
                     num_classes: int, what: str):
    """Message semantic fields -> (labels [h,w] uint16, confidence [h,w] float32,
    probabilities [h,w,C] float32 or None), validated."""
    n = width * height
    lab = _from_field(labels, np.uint16, "labels")
    conf = _from_field(confidence, np.float32, "confidence")
    prob = _from_field(probabilities, np.float32, "class_probabilities")
    if lab.size != n or conf.size != n:
        raise ConversionError(f"{what}: {lab.size} labels and {conf.size} confidences for "
                              f"{width}x{height} pixels")
    if n and not num_classes:
        raise ConversionError(f"{what}: semantic arrays with num_classes 0")
    if lab.size and lab.max() >= num_classes:
        raise ConversionError(f"{what}: label {int(lab.max())} >= num_classes {num_classes}")
    if not np.all(np.isfinite(conf)):
        raise ConversionError(f"{what}: confidence is not finite")
    if prob.size not in (0, n * num_classes):
        raise ConversionError(f"{what}: {prob.size} class probabilities for {width}x{height} "
                              f"pixels and {num_classes} classes")
    if prob.size and not np.all(np.isfinite(prob)):
        raise ConversionError(f"{what}: class probabilities are not finite")
    return (lab.reshape(height, width).copy(), conf.reshape(height, width).copy(),
            prob.reshape(height, width, num_classes).copy() if prob.size else None)


def _check_semantics(labels: np.ndarray, confidence: np.ndarray,
                     probabilities: np.ndarray | None, num_classes: int) -> tuple[int, int]:
    """(width, height) of consistent [h,w] labels (< num_classes), confidence and [h,w,C]
    probabilities."""
    labels, confidence = np.asarray(labels), np.asarray(confidence)
    if labels.ndim != 2 or confidence.shape != labels.shape:
        raise ConversionError(f"labels {list(labels.shape)} and confidence "
                              f"{list(confidence.shape)} must be the same [h, w]")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ConversionError(f"labels must be integer class ids, got {labels.dtype}")
    if not 0 < num_classes < 2**16:
        raise ConversionError(f"num_classes must be in 1..65535, got {num_classes}")
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise ConversionError(f"labels must be in 0..{num_classes - 1}, got "
                              f"{int(labels.min())}..{int(labels.max())}")
    if probabilities is not None and np.shape(probabilities) != labels.shape + (num_classes,):
        raise ConversionError(f"probabilities {list(np.shape(probabilities))} must be "
                              f"{list(labels.shape) + [num_classes]} (labels' resolution)")
    return labels.shape[1], labels.shape[0]


def segmentation_to_msg(result: SegmentationResult, class_names, stamp_ns: int = 0,
                        frame_id: str = "") -> SegmentationMsg:
    """core SegmentationResult (+ its class names) -> nis_slam_msgs/Segmentation. The message
    holds one resolution: probabilities, if present, must be at the labels' resolution."""
    names = [str(n) for n in class_names]
    width, height = _check_semantics(result.labels, result.confidence, result.probabilities,
                                     len(names))
    probs = np.zeros(0, np.float32) if result.probabilities is None else result.probabilities
    return SegmentationMsg(
        header=make_header(stamp_ns, frame_id), width=width, height=height,
        num_classes=len(names), labels=_to_array("H", result.labels, np.uint16),
        confidence=_to_array("f", result.confidence, np.float32),
        class_probabilities=_to_array("f", probs, np.float32), class_names=names)


def msg_to_segmentation(msg: SegmentationMsg) -> tuple[SegmentationResult, tuple[str, ...]]:
    """nis_slam_msgs/Segmentation -> (SegmentationResult, class names)."""
    from nis_slam_core.segmentation.result import SegmentationResult

    if len(msg.class_names) != msg.num_classes:
        raise ConversionError(f"segmentation: {len(msg.class_names)} class names for "
                              f"num_classes {msg.num_classes}")
    labels, confidence, probs = _semantic_arrays(
        msg.labels, msg.confidence, msg.class_probabilities, int(msg.width), int(msg.height),
        int(msg.num_classes), "segmentation")
    return SegmentationResult(labels, confidence, probs), tuple(msg.class_names)


# --------------------------------------------------------------------------- keyframes


@dataclass
class KeyframeData:
    """A Keyframe message's content in core types.

    color: [H,W,3] uint8 RGB; depth: [H,W] float32 metres (0 = invalid); pose: [4,4]
    camera-to-world; intrinsics: at the colour resolution (no distortion: keyframe images are
    used as pinhole images). Semantics at the semantic resolution [h,w]: labels uint16,
    confidence float32, probabilities [h,w,C] float32 or None; all None when unknown.
    """

    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    intrinsics: Intrinsics
    is_keyframe: bool = True
    num_classes: int = 0
    labels: np.ndarray | None = None
    confidence: np.ndarray | None = None
    probabilities: np.ndarray | None = None


def keyframe_to_msg(kf: KeyframeData, frame_id: str = MAP_FRAME) -> KeyframeMsg:
    """KeyframeData -> nis_slam_msgs/Keyframe (colour rgb8, depth 32FC1)."""
    color = rgb_to_image(kf.color, kf.stamp_ns, frame_id)
    depth = depth_to_image(kf.depth, kf.stamp_ns, frame_id)
    if (color.width, color.height) != (depth.width, depth.height):
        raise ConversionError(f"colour {color.width}x{color.height} and depth "
                              f"{depth.width}x{depth.height} differ")
    if (kf.intrinsics.width, kf.intrinsics.height) != (color.width, color.height):
        raise ConversionError("keyframe intrinsics are not at the colour image resolution")
    msg = KeyframeMsg(header=make_header(kf.stamp_ns, frame_id), frame_index=int(kf.index),
                      pose=matrix_to_pose(kf.pose), fx=kf.intrinsics.fx, fy=kf.intrinsics.fy,
                      cx=kf.intrinsics.cx, cy=kf.intrinsics.cy, color=color, depth=depth,
                      is_keyframe=bool(kf.is_keyframe), num_classes=int(kf.num_classes))
    if kf.labels is not None:
        confidence = (np.ones(np.shape(kf.labels), np.float32) if kf.confidence is None
                      else kf.confidence)
        width, height = _check_semantics(kf.labels, confidence, kf.probabilities,
                                         int(kf.num_classes))
        msg.semantic_width, msg.semantic_height = width, height
        msg.labels = _to_array("H", kf.labels, np.uint16)
        msg.confidence = _to_array("f", confidence, np.float32)
        if kf.probabilities is not None:
            msg.class_probabilities = _to_array("f", kf.probabilities, np.float32)
    elif kf.probabilities is not None or kf.confidence is not None:
        raise ConversionError("keyframe semantics need labels")
    return msg


def msg_to_keyframe(msg: KeyframeMsg) -> KeyframeData:
    """nis_slam_msgs/Keyframe -> KeyframeData (validated)."""
    color, depth = image_to_rgb(msg.color), image_to_depth(msg.depth)
    if color.shape[:2] != depth.shape:
        raise ConversionError(f"keyframe colour {color.shape[1]}x{color.shape[0]} and depth "
                              f"{depth.shape[1]}x{depth.shape[0]} differ")
    try:
        intrinsics = Intrinsics(msg.fx, msg.fy, msg.cx, msg.cy, color.shape[1], color.shape[0])
    except ValueError as e:
        raise ConversionError(f"keyframe intrinsics: {e}") from None
    kf = KeyframeData(index=int(msg.frame_index), stamp_ns=stamp_to_ns(msg.header.stamp),
                      color=color, depth=depth, pose=pose_to_matrix(msg.pose),
                      intrinsics=intrinsics, is_keyframe=bool(msg.is_keyframe),
                      num_classes=int(msg.num_classes))
    if msg.semantic_width and msg.semantic_height:
        kf.labels, kf.confidence, kf.probabilities = _semantic_arrays(
            msg.labels, msg.confidence, msg.class_probabilities, int(msg.semantic_width),
            int(msg.semantic_height), int(msg.num_classes), "keyframe")
    elif len(msg.labels) or len(msg.confidence) or len(msg.class_probabilities):
        raise ConversionError("keyframe has semantic arrays but a zero semantic size")
    return kf
