"""nis-slam-view: the running node system in a local web viewer (Rerun, served from the wheel).

    nis-slam-view [--params launch_scripts/params.yaml] [--port 9090] [--image-every 3]

Subscribes, with the topic names and QoS of the tracking and mapping nodes' configuration in
``--params`` (the shipped defaults without it), to the colour images and their camera info,
/nis_slam/pose, /nis_slam/path (the refined trajectory), /nis_slam/semantic_mesh and the
nodes' status, and logs them through :class:`nis_slam_core.viewer.LiveViewer`: the camera
and its image (every ``--image-every``-th pose whose image is still held), the trajectory,
the semantic mesh in class colours, the newest status of each node. Prints the viewer's URL
as one JSON line, then serves until SIGINT / SIGTERM. Runs beside the nodes on any machine on
the same ROS domain; nothing it does slows them down (it only subscribes).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from . import conversions as cv
from .node_config import TrackingNodeConfig, config_from_params_file, qos_profile
from .node_runtime import exit_with_parent

NODE_NAME = "nis_slam_viewer"
HELD_IMAGES = 60  # colour images waiting for their pose (about 2 s at 30 Hz)


class ViewerBridge:
    """ROS messages -> :class:`~nis_slam_core.viewer.LiveViewer` calls (thread-safe: the
    executor may run callbacks concurrently)."""

    def __init__(self, viewer, image_every: int = 3):
        self.viewer = viewer
        self.image_every = max(1, image_every)
        self.camera = None
        self.images: OrderedDict[int, np.ndarray] = OrderedDict()  # stamp ns -> RGB
        self.poses = 0
        self.statuses: dict[str, dict] = {}
        self.mesh_version = -1
        self.lock = threading.Lock()

    def on_camera_info(self, msg) -> None:
        try:
            camera = cv.camera_info_to_intrinsics(msg)
        except cv.ConversionError:
            return
        with self.lock:
            self.camera = camera

    def on_color(self, msg) -> None:
        try:
            rgb = cv.image_to_rgb(msg)
        except cv.ConversionError:
            return
        with self.lock:
            self.images[cv.stamp_to_ns(msg.header.stamp)] = rgb
            while len(self.images) > HELD_IMAGES:
                self.images.popitem(last=False)

    def on_pose(self, msg) -> None:
        pose = cv.pose_stamped_to_matrix(msg)
        stamp = cv.stamp_to_ns(msg.header.stamp)
        with self.lock:
            index = self.poses
            self.poses += 1
            show = index % self.image_every == 0
            color = self.images.get(stamp) if show else None
            self.viewer.frame(index, pose, self.camera if show else None, color)

    def on_path(self, msg) -> None:
        positions = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in msg.poses])
        with self.lock:
            if len(positions):
                self.viewer.trajectory(max(0, self.poses - 1), positions)

    def on_mesh(self, msg) -> None:
        from nis_slam_core.mesh import semantic_colored

        try:
            mesh = cv.msg_to_semantic_mesh(msg)
        except (cv.ConversionError, ValueError):
            return
        with self.lock:
            if msg.map_version <= self.mesh_version or mesh.is_empty:
                return
            self.mesh_version = msg.map_version
            coloured = semantic_colored(mesh)
            self.viewer.mesh(max(0, self.poses - 1), coloured.vertices, coloured.faces, coloured.colors)

    def on_status(self, msg) -> None:
        try:
            fields = json.loads(msg.data)
        except ValueError:
            return
        if not isinstance(fields, dict):
            return
        with self.lock:
            self.statuses[str(fields.get("node", "?"))] = fields
            self.viewer.status(max(0, self.poses - 1), dict(sorted(self.statuses.items())))


def subscribe(node, bridge: ViewerBridge, tracking: TrackingNodeConfig) -> None:
    """The viewer's subscriptions on ``node`` with the topics of ``tracking``'s config."""
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    from geometry_msgs.msg import PoseStamped
    from nis_slam_msgs.msg import SemanticMesh

    t = tracking.topics
    for kind, topic, callback in ((Image, t.color, bridge.on_color), (CameraInfo, t.camera_info, bridge.on_camera_info),
                                  (PoseStamped, t.pose, bridge.on_pose), (PathMsg, t.path, bridge.on_path),
                                  (SemanticMesh, t.semantic_mesh, bridge.on_mesh), (String, t.status, bridge.on_status)):
        node.create_subscription(kind, topic.name, callback, qos_profile(topic))


def main(argv: list[str] | None = None) -> int:
    from nis_slam_core.viewer import LiveViewer

    from . import dds

    ap = argparse.ArgumentParser(prog="nis-slam-view", description=__doc__.splitlines()[0])
    ap.add_argument("--params", type=Path, help="the nodes' ROS 2 params file (topic names and QoS)")
    ap.add_argument("--port", type=int, default=9090, help="web viewer port (PORT + 1: its data stream)")
    ap.add_argument("--image-every", type=int, default=3, help="log the camera image of every n-th pose")
    args, ros_args = ap.parse_known_args(argv)
    if not 1 <= args.port <= 65534:
        ap.error(f"--port must be in 1..65534, got {args.port}")
    if args.image_every < 1:
        ap.error(f"--image-every must be >= 1, got {args.image_every}")
    try:
        tracking = (config_from_params_file(args.params, "tracking_node")[0] if args.params is not None
                    else TrackingNodeConfig())
    except (OSError, ValueError) as exc:
        print(f"nis-slam-view: {exc}", file=sys.stderr)
        return 2
    dds.apply_dds_environment()
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=[sys.argv[0], *ros_args])
    exit_with_parent()  # started by nis-slam-launch --viewer: never outlives it
    viewer = LiveViewer(web_port=args.port, grpc_port=args.port + 1)
    print(json.dumps({"viewer": viewer.url}), flush=True)
    node = rclpy.create_node(NODE_NAME)
    subscribe(node, ViewerBridge(viewer, args.image_every), tracking)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        viewer.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
