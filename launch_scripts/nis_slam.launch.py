"""ROS 2 launch file of the NIS-SLAM node system (the ``ros2 launch`` twin of nis-slam-launch).

    ros2 launch nis_slam_ros nis_slam.launch.py [params_file:=FILE] [bag:=BAG] [rate:=R]
                                                [use_segmentation:=true|false]

Starts segmentation_node (unless ``use_segmentation:=false``), tracking_node and mapping_node
with the params file and the project's Fast DDS settings, and, when ``bag`` is given, plays
its camera topics with the project's player (``nis-slam-bag play``, run as
``python -m nis_slam_ros.bag_cli`` with this interpreter) once the nodes subscribed. Saving results is a
service call: ``ros2 service call /nis_slam/save_map nis_slam_msgs/srv/SaveMap "{path: DIR}"``
(DIR inside the nodes' ``output_root``, default ``~/.ros/nis_slam``; ``overwrite: true`` to
replace earlier results) and ``/nis_slam/save_trajectory`` likewise. Only this file imports
``launch`` / ``launch_ros``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch_ros.actions import Node

PACKAGE = "nis_slam_ros"


def _default_params() -> str:
    """params.yaml beside this file (source checkout), else in the package's share folder."""
    here = Path(__file__).resolve().with_name("params.yaml")
    if here.is_file():
        return str(here)
    try:
        from ament_index_python.packages import get_package_share_directory

        return str(Path(get_package_share_directory(PACKAGE)) / "launch" / "params.yaml")
    except (ImportError, LookupError):
        return str(here)


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("true", "1", "yes", "on")


def _actions(context) -> list:
    from nis_slam_ros.bag import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC
    from nis_slam_ros.dds import dds_environ

    cfg = context.launch_configurations
    params = cfg["params_file"]
    segmentation = _truthy(cfg.get("use_segmentation", "true"))
    env = dds_environ({})  # only the DDS settings, on top of the launch environment
    actions = []
    for name in (["segmentation_node"] if segmentation else []) + ["tracking_node", "mapping_node"]:
        parameters = [params] + ([{"use_segmentation": segmentation}] if name == "tracking_node" else [])
        actions.append(Node(package=PACKAGE, executable=name, name=name, parameters=parameters,
                            additional_env=env, output="screen"))
    bag = cfg.get("bag", "")
    if bag:
        actions.append(ExecuteProcess(
            cmd=[sys.executable, "-m", "nis_slam_ros.bag_cli", "play", bag, "--rate", cfg.get("rate", "1.0"),
                 "--topics", COLOR_TOPIC, DEPTH_TOPIC, CAMERA_INFO_TOPIC, "--wait-for-subscribers", "1",
                 "--wait-timeout", "120", "--delay", "2"],
            additional_env=env, output="screen"))
    return actions


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=_default_params(),
                              description="ROS 2 params file of the three nodes"),
        DeclareLaunchArgument("bag", default_value="", description="rosbag2 folder to play (empty: live camera)"),
        DeclareLaunchArgument("rate", default_value="1.0", description="bag playback speed factor"),
        DeclareLaunchArgument("use_segmentation", default_value="true",
                              description="run the segmentation node and use its semantics"),
        OpaqueFunction(function=_actions),
    ])
