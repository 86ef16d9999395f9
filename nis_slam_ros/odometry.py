"""nav_msgs/Odometry and TF of every tracked pose, and the tracking state, for the tracking node.

:class:`PoseOutputs` is what the tracking node calls once per published pose: it publishes
the TF (:class:`~nis_slam_ros.tf_publisher.TfPublisher`) and ``nav_msgs/Odometry`` on
``topics.odometry``:

* header: the image stamp, ``map_frame``; child: ``base_frame`` (or the camera frame with
  ``tf_mode: camera``), its pose in the map;
* pose covariance (x, y, z, rot X, rot Y, rot Z; m^2, rad^2, map axes) from the tracker's
  information matrix of the frame (:func:`nis_slam_core.covariance.pose_covariance`):
  grows in the directions the depth does not constrain (a single plane: the in-plane
  translations and the rotation about its normal), capped at ``odometry_max_variance``, and
  gets ``odometry_max_variance`` more along the directions the tracker reports weak; a
  frame whose tracker reports no information matrix gets ``odometry_max_variance``
  everywhere;
* twist: the velocity from the previous pose (child frame axes, m/s and rad/s; zero after a
  stamp that went back), covariance ``odometry_max_variance`` (a finite difference, not an
  estimate).

The tracking state of the newest frame (``initialising`` before the first frame, then the
tracker's: ``tracking``, ``lost``, ``relocalised`` ...) and the counts of each are in
:meth:`PoseOutputs.status`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import Twist, TwistWithCovariance, Vector3
from geometry_msgs.msg import PoseWithCovariance
from nav_msgs.msg import Odometry

from nis_slam_core.covariance import pose_covariance
from nis_slam_core.degeneracy import twist_directions
from nis_slam_core.geometry import body_twist

from . import conversions as cv
from .node_config import TrackingNodeConfig, qos_profile
from .tf_publisher import TfPublisher

@dataclass
class _Previous:
    stamp_ns: int
    pose: np.ndarray  # [4,4] child frame in the map


def odometry_message(pose: np.ndarray, covariance: np.ndarray, stamp_ns: int, frame: str, child: str,
                     twist: tuple[np.ndarray, np.ndarray] | None, twist_variance: float) -> Odometry:
    """nav_msgs/Odometry of a [4,4] pose with its [6,6] covariance (zero twist when None)."""
    msg = Odometry(header=cv.make_header(stamp_ns, frame), child_frame_id=child)
    msg.pose = PoseWithCovariance(pose=cv.matrix_to_pose(pose), covariance=covariance.reshape(-1).tolist())
    lin, ang = twist if twist is not None else (np.zeros(3), np.zeros(3))
    msg.twist = TwistWithCovariance(
        twist=Twist(linear=Vector3(x=float(lin[0]), y=float(lin[1]), z=float(lin[2])),
                    angular=Vector3(x=float(ang[0]), y=float(ang[1]), z=float(ang[2]))),
        covariance=(np.eye(6) * twist_variance).reshape(-1).tolist())
    return msg


class PoseOutputs:
    """TF + odometry + tracking state of the tracking node (see the module docstring)."""

    def __init__(self, node, cfg: TrackingNodeConfig, counter):
        self.cfg = cfg
        self.tf = TfPublisher(node, cfg, counter)
        self.pub = node.create_publisher(Odometry, cfg.topics.odometry.name, qos_profile(cfg.topics.odometry))
        self.state = "initialising"
        self.states: Counter[str] = Counter()
        self.prev: _Previous | None = None

    def publish(self, T_map_camera: np.ndarray, stamp_ns: int, image_frame_id: str, state: str,
                information: np.ndarray | None = None, weak: np.ndarray | None = None) -> None:
        """One tracked pose ([4,4] camera-to-map, metres) at the image stamp, its tracking
        state, the tracker's twist information matrix [6,6] (None: unknown) and the directions
        it reported weak ([K,6] camera-centred, see nis_slam_core.degeneracy)."""
        self.state = state
        self.states[state] += 1
        self.tf.publish(T_map_camera, stamp_ns, image_frame_id)
        pose = self.tf.child_pose(T_map_camera)
        max_var = self.cfg.odometry_max_variance
        weak_twists = None if weak is None or not len(weak) else twist_directions(weak, T_map_camera)
        cov = pose_covariance(information, pose[:3, 3], max_var, weak_twists)
        twist = None
        if self.prev is not None and stamp_ns > self.prev.stamp_ns:
            twist = body_twist(self.prev.pose, pose, (stamp_ns - self.prev.stamp_ns) / 1e9)
        self.prev = _Previous(stamp_ns, pose)
        self.pub.publish(odometry_message(pose, cov, stamp_ns, self.cfg.map_frame,
                                          self.tf.child_frame(image_frame_id), twist, max_var))

    def status(self) -> dict:
        """Status fields: the count of frames in each tracking state and the TF mode (the
        newest frame's state is the node's own ``tracking_state``)."""
        return {"tracking_states": dict(self.states), "tf_mode": self.tf.mode}
