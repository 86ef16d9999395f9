"""TF of the tracking node, as a ROS 2 robot stack expects it (REP 105).

The tracker estimates ``T_map_camera`` [4,4] (camera-to-map, OpenCV optical axes) per frame.
:class:`TfPublisher` turns it into ``tf2_msgs/TFMessage`` on ``topics.tf`` (stamped like the
image) by ``tf_mode``:

* ``base``: ``map -> odom`` (identity: this node is the only pose source, its poses are the
  odometry) and ``odom -> base_frame = T_map_camera @ inv(T_base_camera)`` on /tf, and the
  static ``base_frame -> camera`` (``base_to_camera``) on ``topics.tf_static`` (reliable,
  transient local: late joiners get it). With the default identity extrinsic base_frame is
  the camera's optical frame.
* ``map_odom``: an external odometry (wheels, VIO) owns ``odom -> base_frame`` on /tf; this
  node reads it (:class:`OdomTransforms`, interpolated at the image stamp) and publishes
  only ``map -> odom = T_map_base @ inv(T_odom_base)``, as RTAB-Map does. A frame with no
  odometry transform within ``odom_tf_tolerance`` s is a counted drop (``no_odom_tf``): its
  pose is still published, its TF is not.
* ``camera``: ``map -> camera`` directly (no robot body).
* ``off``: nothing.

The camera frame is ``camera_frame`` or, when empty, the colour images' ``header.frame_id``.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque

import numpy as np
from geometry_msgs.msg import Quaternion, Transform, TransformStamped, Vector3
from scipy.spatial.transform import Rotation, Slerp
from tf2_msgs.msg import TFMessage

from nis_slam_core.geometry import quat_to_rotmat, rotmat_to_quat

from . import conversions as cv
from .node_config import TrackingNodeConfig, base_to_camera, qos_profile

#: Camera frame used when neither ``camera_frame`` nor the images name one.
DEFAULT_CAMERA_FRAME = "camera"
#: External odometry transforms kept for the stamp look-up (a few seconds at 100 Hz).
ODOM_HISTORY = 1000


def transform_stamped(T: np.ndarray, stamp_ns: int, parent: str, child: str) -> TransformStamped:
    """[4,4] pose of ``child`` in ``parent`` -> geometry_msgs/TransformStamped."""
    x, y, z, w = rotmat_to_quat(np.asarray(T, np.float64)[:3, :3])
    return TransformStamped(
        header=cv.make_header(stamp_ns, parent), child_frame_id=child,
        transform=Transform(translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                            rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))))


def transform_to_matrix(t: Transform) -> np.ndarray:
    """geometry_msgs/Transform -> [4,4]; ConversionError for a non-finite translation or a
    zero / non-finite quaternion."""
    v, q = t.translation, t.rotation
    trans = np.array([v.x, v.y, v.z], np.float64)
    if not np.all(np.isfinite(trans)):
        raise cv.ConversionError(f"transform translation is not finite: {trans.tolist()}")
    try:
        rot = quat_to_rotmat(np.array([q.x, q.y, q.z, q.w], np.float64))
    except ValueError:
        raise cv.ConversionError("transform rotation must be a finite non-zero quaternion") from None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, trans
    return T


class OdomTransforms:
    """The newest ``odom -> base`` transforms of /tf (thread-safe), looked up at a stamp by
    linear / spherical interpolation between the two around it."""

    def __init__(self, odom_frame: str, base_frame: str, tolerance_ns: int):
        self.odom_frame, self.base_frame, self.tolerance_ns = odom_frame, base_frame, tolerance_ns
        self._lock = threading.Lock()
        self._stamps: deque[int] = deque(maxlen=ODOM_HISTORY)
        self._poses: deque[np.ndarray] = deque(maxlen=ODOM_HISTORY)
        self.received = 0

    def add_message(self, msg: TFMessage) -> int:
        """Keep the message's odom -> base transforms (in stamp order; older ones than the
        newest kept are ignored). Returns how many were malformed."""
        bad = 0
        for t in msg.transforms:
            if t.header.frame_id.lstrip("/") != self.odom_frame or t.child_frame_id.lstrip("/") != self.base_frame:
                continue
            try:
                T = transform_to_matrix(t.transform)
            except cv.ConversionError:
                bad += 1
                continue
            stamp = cv.stamp_to_ns(t.header.stamp)
            with self._lock:
                self.received += 1
                if self._stamps and stamp <= self._stamps[-1]:
                    if stamp == self._stamps[-1]:
                        self._poses[-1] = T
                    continue
                self._stamps.append(stamp)
                self._poses.append(T)
        return bad

    def lookup(self, stamp_ns: int) -> np.ndarray | None:
        """[4,4] T_odom_base at ``stamp_ns``, or None when no transform is within the
        tolerance on both sides (or on one side, for a stamp at either end)."""
        with self._lock:
            stamps, poses = list(self._stamps), list(self._poses)
        if not stamps:
            return None
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return poses[i]
        if i == 0 or i == len(stamps):
            j = 0 if i == 0 else len(stamps) - 1
            return poses[j] if abs(stamps[j] - stamp_ns) <= self.tolerance_ns else None
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > 2 * self.tolerance_ns:
            return None
        a = (stamp_ns - t0) / (t1 - t0)
        p0, p1 = poses[i - 1], poses[i]
        out = np.eye(4)
        out[:3, 3] = (1 - a) * p0[:3, 3] + a * p1[:3, 3]
        out[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([p0[:3, :3], p1[:3, :3]])))(a).as_matrix()
        return out


class TfPublisher:
    """Publishes the TF of every tracked pose (see the module docstring). Created in the
    tracking node's ``__init__``; :meth:`publish` from its worker."""

    def __init__(self, node, cfg: TrackingNodeConfig, counter):
        t = cfg.topics
        self.cfg, self.counter = cfg, counter
        self.mode = cfg.tf_mode
        self.T_base_camera = base_to_camera(cfg)
        self.T_camera_base = np.linalg.inv(self.T_base_camera)
        self.static_for: str | None = None  # the camera frame the static transform was sent for
        self.pub = node.create_publisher(TFMessage, t.tf.name, qos_profile(t.tf)) if self.mode != "off" else None
        self.static_pub = (node.create_publisher(TFMessage, t.tf_static.name, qos_profile(t.tf_static))
                           if self.mode == "base" else None)
        self.odom: OdomTransforms | None = None
        if self.mode == "map_odom":
            self.odom = OdomTransforms(cfg.odom_frame, cfg.base_frame, int(cfg.odom_tf_tolerance * 1e9))
            node.create_subscription(TFMessage, t.tf.name, self._on_tf, qos_profile(t.tf))

    def _on_tf(self, msg: TFMessage) -> None:
        bad = self.odom.add_message(msg)
        if bad:
            self.counter.drop("bad_odom_tf", f"{bad} {self.cfg.odom_frame} -> {self.cfg.base_frame} transform(s) "
                              "with a non-finite translation or a zero quaternion", bad)

    def camera_frame(self, image_frame_id: str) -> str:
        return self.cfg.camera_frame or image_frame_id or DEFAULT_CAMERA_FRAME

    def child_pose(self, T_map_camera: np.ndarray) -> np.ndarray:
        """[4,4] pose in the map of the frame the odometry describes: base_frame, or the
        camera in ``camera`` mode."""
        return T_map_camera if self.mode == "camera" else T_map_camera @ self.T_camera_base

    def child_frame(self, image_frame_id: str) -> str:
        return self.camera_frame(image_frame_id) if self.mode == "camera" else self.cfg.base_frame

    def publish(self, T_map_camera: np.ndarray, stamp_ns: int, image_frame_id: str) -> None:
        """The TF of one tracked pose (camera-to-map [4,4], metres) at the image stamp."""
        if self.pub is None:
            return
        cfg = self.cfg
        camera = self.camera_frame(image_frame_id)
        if self.mode == "camera":
            self.pub.publish(TFMessage(transforms=[transform_stamped(T_map_camera, stamp_ns, cfg.map_frame, camera)]))
            return
        T_map_base = T_map_camera @ self.T_camera_base
        if self.mode == "base":
            if self.static_for != camera:
                self.static_pub.publish(TFMessage(transforms=[
                    transform_stamped(self.T_base_camera, stamp_ns, cfg.base_frame, camera)]))
                self.static_for = camera
            self.pub.publish(TFMessage(transforms=[
                transform_stamped(np.eye(4), stamp_ns, cfg.map_frame, cfg.odom_frame),
                transform_stamped(T_map_base, stamp_ns, cfg.odom_frame, cfg.base_frame)]))
            return
        T_odom_base = self.odom.lookup(stamp_ns)
        if T_odom_base is None:
            self.counter.drop("no_odom_tf", f"no {cfg.odom_frame} -> {cfg.base_frame} transform on {cfg.topics.tf.name}"
                              f" within {cfg.odom_tf_tolerance} s of the frame @ {stamp_ns} ns "
                              f"({self.odom.received} received): map -> odom not published")
            return
        self.pub.publish(TFMessage(transforms=[
            transform_stamped(T_map_base @ np.linalg.inv(T_odom_base), stamp_ns, cfg.map_frame, cfg.odom_frame)]))
