"""nis-slam-ros: NIS-SLAM (neural implicit semantic RGB-D SLAM) as a ROS 2 node system.

Installs two Python packages: ``nis_slam_core`` (no ROS) and ``nis_slam_ros`` (rclpy nodes).
Works with pip (``pip install -e .``) and, as an ament_python package, with colcon.
"""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "nis_slam_ros"
HERE = Path(__file__).parent

setup(
    name=PACKAGE,
    version="0.1.0",
    description="NIS-SLAM: neural implicit semantic RGB-D SLAM as ROS 2 nodes",
    long_description=(HERE / "README.md").read_text() if (HERE / "README.md").exists() else "",
    long_description_content_type="text/markdown",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["nis_slam_core", "nis_slam_core.*", "nis_slam_ros", "nis_slam_ros.*"]),
    package_data={
        "nis_slam_core": ["encoding/csrc/*.cpp", "encoding/csrc/*.h", "encoding/*.so", "segmentation/*.yaml"],
        "nis_slam_ros": ["config/*.xml", "config/*.yaml"],
    },
    data_files=[
        # ament index marker + manifest, so colcon / ros2 tools see the package.
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/launch", ["launch_scripts/nis_slam.launch.py", "launch_scripts/params.yaml",
                                          "launch_scripts/demo_params.yaml"]),
    ],
    entry_points={
        "console_scripts": [
            "nis-slam = nis_slam_core.cli:main",
            "nis-slam-bag = nis_slam_ros.bag_cli:main",
            "nis-slam-launch = nis_slam_ros.launch:main",
            "nis-slam-view = nis_slam_ros.viewer:main",
            "segmentation_node = nis_slam_ros.segmentation_node:main",
            "tracking_node = nis_slam_ros.tracking_node:main",
            "mapping_node = nis_slam_ros.mapping_node:main",
        ],
    },
)
