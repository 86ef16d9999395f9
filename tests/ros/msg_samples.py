"""Deterministic, realistic-size samples of every nis_slam_msgs type, and a field comparison.

Used by the DDS peer processes of test_msgs_dds.py: both build the same samples from the same
seed, so the receiving side can check every field of what arrived. Imports the generated
message classes (no rclpy).
"""

from __future__ import annotations

import array
import math

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from nis_slam_msgs.msg import Keyframe, KeyframePoses, MapUpdate, Segmentation, SemanticMesh
from nis_slam_msgs.srv import LoadMap, RenderView, Reset, SaveMap

#: Colour/depth resolution of the keyframe samples, pixels.
WIDTH, HEIGHT = 640, 480

#: Permutohedral lattice of the MapUpdate sample: 16 levels x 2^16 entries x 2 features
#: = 2,097,152 float32 = 8 MiB, plus the decoder MLPs.
LATTICE_SHAPE = (16, 65536, 2)

CLASS_NAMES = ["wall", "floor", "chair"]

#: Every sample: name -> message type. Each name gets its own topic pair.
SAMPLE_TYPES = {
    "keyframe": Keyframe,
    "keyframe_non_keyframe": Keyframe,
    "map_update": MapUpdate,
    "semantic_mesh": SemanticMesh,
    "segmentation": Segmentation,
    "keyframe_poses": KeyframePoses,
}


def _f32(values: np.ndarray) -> array.array:
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def _typed(code: str, dtype: type, values: np.ndarray) -> array.array:
    return array.array(code, np.ascontiguousarray(values, dtype=dtype).tobytes())


def _header(rng: np.random.Generator) -> Header:
    header = Header(frame_id="map")
    header.stamp.sec = int(rng.integers(1, 2**31 - 1))
    header.stamp.nanosec = int(rng.integers(0, 10**9))
    return header


def _pose(rng: np.random.Generator) -> Pose:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    x, y, z = rng.uniform(-5.0, 5.0, 3)
    return Pose(
        position=Point(x=float(x), y=float(y), z=float(z)),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def _image(header: Header, width: int, height: int, encoding: str, pixels: np.ndarray) -> Image:
    data = np.ascontiguousarray(pixels)
    return Image(
        header=header,
        width=width,
        height=height,
        encoding=encoding,
        is_bigendian=0,
        step=data.nbytes // height,
        data=array.array("B", data.tobytes()),
    )


def _semantics(rng: np.random.Generator, width: int, height: int, with_probabilities: bool):
    """(labels, confidence, probabilities or None) with probabilities summing to 1 per pixel."""
    logits = rng.standard_normal((height, width, len(CLASS_NAMES))).astype(np.float32)
    probs = np.exp(logits)
    probs /= probs.sum(axis=2, keepdims=True)
    labels = probs.argmax(axis=2).astype(np.uint16)
    confidence = probs.max(axis=2)
    return labels, confidence, probs if with_probabilities else None


def _keyframe(rng: np.random.Generator, is_keyframe: bool, sem_w: int, sem_h: int,
              with_probabilities: bool) -> Keyframe:
    header = _header(rng)
    color = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 5.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth[rng.random((HEIGHT, WIDTH)) < 0.05] = 0.0  # invalid pixels
    labels, confidence, probs = _semantics(rng, sem_w, sem_h, with_probabilities)
    return Keyframe(
        header=header,
        frame_index=int(rng.integers(0, 100000)),
        pose=_pose(rng),
        fx=525.0, fy=525.5, cx=319.5, cy=239.5,
        color=_image(header, WIDTH, HEIGHT, "rgb8", color),
        depth=_image(header, WIDTH, HEIGHT, "32FC1", depth),
        semantic_width=sem_w,
        semantic_height=sem_h,
        labels=_typed("H", np.uint16, labels),
        confidence=_f32(confidence),
        num_classes=len(CLASS_NAMES),
        class_probabilities=_f32(probs) if probs is not None else array.array("f"),
        is_keyframe=is_keyframe,
    )


def _map_update(rng: np.random.Generator) -> MapUpdate:
    tensors = {
        "encoding.lattice_features": rng.standard_normal(LATTICE_SHAPE) * 1e-4,
        "geometry_mlp.0.weight": rng.standard_normal((32, 80)),
        "geometry_mlp.0.bias": rng.standard_normal(32),
        "geometry_mlp.1.weight": rng.standard_normal((16, 32)),
        "color_mlp.0.weight": rng.standard_normal((32, 47)),
        "sdf_bell_width": np.array(0.1),  # rank-0 scalar
    }
    offsets, counts, dims, ranks, chunks = [], [], [], [], []
    offset = 0
    for value in tensors.values():
        offsets.append(offset)
        counts.append(value.size)
        dims.extend(value.shape)
        ranks.append(value.ndim)
        chunks.append(value.astype(np.float32).ravel())
        offset += value.size
    return MapUpdate(
        header=_header(rng),
        version=int(rng.integers(1, 2**62)),
        encoding_kind="permutohedral",
        names=list(tensors),
        offsets=_typed("I", np.uint32, np.array(offsets)),
        counts=_typed("I", np.uint32, np.array(counts)),
        shape_dims=_typed("I", np.uint32, np.array(dims)),
        shape_ranks=_typed("I", np.uint32, np.array(ranks)),
        data=_f32(np.concatenate(chunks)),
        bounds=np.array([-2.5, -1.0, -0.2, 3.5, 4.0, 2.8]),
    )


def _semantic_mesh(rng: np.random.Generator) -> SemanticMesh:
    n_vertices, n_triangles = 20000, 39000
    return SemanticMesh(
        header=_header(rng),
        vertices=_f32(rng.uniform(-3.0, 3.0, (n_vertices, 3))),
        triangles=_typed("I", np.uint32, rng.integers(0, n_vertices, (n_triangles, 3))),
        colors=_typed("B", np.uint8, rng.integers(0, 256, (n_vertices, 3))),
        labels=_typed("H", np.uint16, rng.integers(0, len(CLASS_NAMES), n_vertices)),
        class_names=list(CLASS_NAMES),
        class_colors=_typed("B", np.uint8, rng.integers(0, 256, (len(CLASS_NAMES), 3))),
        map_version=int(rng.integers(1, 2**62)),
    )


def _segmentation(rng: np.random.Generator) -> Segmentation:
    labels, confidence, probs = _semantics(rng, WIDTH, HEIGHT, True)
    return Segmentation(
        header=_header(rng),
        width=WIDTH,
        height=HEIGHT,
        num_classes=len(CLASS_NAMES),
        labels=_typed("H", np.uint16, labels),
        confidence=_f32(confidence),
        class_probabilities=_f32(probs),
        class_names=list(CLASS_NAMES),
    )


def _keyframe_poses(rng: np.random.Generator) -> KeyframePoses:
    count = 64
    return KeyframePoses(
        header=_header(rng),
        frame_indices=_typed("I", np.uint32, np.sort(rng.choice(10000, count, replace=False))),
        poses=[_pose(rng) for _ in range(count)],
        map_version=int(rng.integers(1, 2**62)),
    )


def build_samples(seed: int) -> dict:
    """Sample name -> message, identical for identical seeds."""
    rng = np.random.default_rng(seed)
    return {
        "keyframe": _keyframe(rng, True, WIDTH, HEIGHT, with_probabilities=True),
        "keyframe_non_keyframe": _keyframe(rng, False, WIDTH // 2, HEIGHT // 2,
                                           with_probabilities=False),
        "map_update": _map_update(rng),
        "semantic_mesh": _semantic_mesh(rng),
        "segmentation": _segmentation(rng),
        "keyframe_poses": _keyframe_poses(rng),
    }


def service_requests(seed: int) -> dict:
    """Service name -> (service type, request)."""
    rng = np.random.default_rng(seed + 1)
    render = RenderView.Request(pose=_pose(rng), fx=60.0, fy=61.0, cx=31.5, cy=23.5,
                                width=64, height=48)
    return {
        "save_map": (SaveMap, SaveMap.Request(path="maps/run 1")),  # a payload only: the test server writes nothing
        "load_map": (LoadMap, LoadMap.Request(path="maps/run 1")),
        "reset": (Reset, Reset.Request()),
        "render_view": (RenderView, render),
    }


def service_response(name: str, request):
    """The response the test server gives to `request`: a pure function of the request."""
    if name == "save_map":
        return SaveMap.Response(success=True, message=f"saved to {request.path}")
    if name == "load_map":
        return LoadMap.Response(success=True, message=f"loaded from {request.path}")
    if name == "reset":
        return Reset.Response(success=True, message="reset")
    if name == "render_view":
        w, h = request.width, request.height
        v, u = np.mgrid[0:h, 0:w]
        shade = (u * 255 // max(w - 1, 1)).astype(np.uint8)
        color = np.stack([shade, shade[::-1], np.full_like(shade, 7)], axis=2)
        depth = (request.pose.position.z + 0.01 * (u + v)).astype(np.float32)
        labels = ((u + v) % len(CLASS_NAMES)).astype(np.uint16)
        header = Header(frame_id="map")
        return RenderView.Response(
            color=_image(header, w, h, "rgb8", color),
            depth=_image(header, w, h, "32FC1", depth),
            labels=_image(header, w, h, "16UC1", labels),
            success=True,
            message="rendered",
        )
    raise KeyError(name)


def payload_bytes(msg) -> int:
    """Bytes held in the array fields of `msg` (recursively), a lower bound of its wire size."""
    total = 0
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, "get_fields_and_field_types"):
            total += payload_bytes(value)
        elif isinstance(value, (array.array, np.ndarray)):
            total += value.itemsize * len(value) if isinstance(value, array.array) else value.nbytes
        elif isinstance(value, list):
            total += sum(payload_bytes(v) if hasattr(v, "get_fields_and_field_types")
                         else len(str(v)) for v in value)
    return total


def field_differences(expected, actual, path: str = "") -> list[str]:
    """Dotted paths of every field whose value differs (exact, bit-for-bit for floats)."""
    if type(expected) is not type(actual):
        return [f"{path or '<root>'}: type {type(actual).__name__} != {type(expected).__name__}"]
    diffs = []
    for name in expected.get_fields_and_field_types():
        where = f"{path}.{name}" if path else name
        a, b = getattr(expected, name), getattr(actual, name)
        if hasattr(a, "get_fields_and_field_types"):
            diffs += field_differences(a, b, where)
        elif isinstance(a, list) and a and hasattr(a[0], "get_fields_and_field_types"):
            if len(a) != len(b):
                diffs.append(f"{where}: length {len(b)} != {len(a)}")
            else:
                for i, (x, y) in enumerate(zip(a, b)):
                    diffs += field_differences(x, y, f"{where}[{i}]")
        elif isinstance(a, (array.array, np.ndarray)):
            x, y = np.asarray(a), np.asarray(b)
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                diffs.append(f"{where}: array {y.dtype}{y.shape} differs from {x.dtype}{x.shape}")
        elif isinstance(a, float):
            if not (a == b or (math.isnan(a) and math.isnan(b))):
                diffs.append(f"{where}: {b!r} != {a!r}")
        elif a != b:
            diffs.append(f"{where}: {b!r} != {a!r}")
    return diffs
