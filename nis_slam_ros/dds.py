"""DDS middleware settings shared by every NIS-SLAM process.

Every node and test runs rclpy on ``rmw_fastrtps_cpp`` with the Fast DDS profile shipped in
``nis_slam_ros/config/fastdds_profile.xml`` (64 MiB shared-memory segment plus loopback UDP:
Fast DDS defaults drop 8 MB map updates and throttle 640x480 images). Fast DDS reads the
profile when the process creates its first participant, so apply these settings before
``rclpy.init()`` -- or pass :func:`dds_environ` as the environment of a child process.

This module does not import rclpy.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

#: The Fast DDS XML profile shipped with the package (package data).
PROFILE_PATH = Path(__file__).resolve().parent / "config" / "fastdds_profile.xml"

#: The ROS middleware the profile is written for.
RMW_IMPLEMENTATION = "rmw_fastrtps_cpp"

#: Largest ROS_DOMAIN_ID whose Fast DDS ports (7400 + 250 * id + ...) still fit in 16 bits.
MAX_DOMAIN_ID = 232

_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def profile_path() -> Path:
    """Path of the shipped Fast DDS profile; raises FileNotFoundError if it is missing."""
    if not PROFILE_PATH.is_file():
        raise FileNotFoundError(f"Fast DDS profile not found: {PROFILE_PATH}")
    return PROFILE_PATH


def dds_environ(
    base: Mapping[str, str] | None = None,
    domain_id: int | None = None,
    profile: Path | str | None = None,
) -> dict[str, str]:
    """A copy of ``base`` (default ``os.environ``) with the DDS settings of this project.

    Sets ``RMW_IMPLEMENTATION=rmw_fastrtps_cpp`` and both Fast DDS profile variables to
    ``profile`` (default: the shipped profile), keeps a ``ROS_AUTOMATIC_DISCOVERY_RANGE``
    already present and defaults it to ``LOCALHOST`` (the profile's UDP is loopback-only),
    and sets ``ROS_DOMAIN_ID`` when ``domain_id`` is given (0..232).
    """
    env = dict(os.environ if base is None else base)
    path = PROFILE_PATH if profile is None else Path(profile).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"Fast DDS profile not found: {path}")
    for name in _PROFILE_VARIABLES:
        env[name] = str(path)
    env["RMW_IMPLEMENTATION"] = RMW_IMPLEMENTATION
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(_checked_domain_id(domain_id))
    return env


def apply_dds_environment(domain_id: int | None = None, profile: Path | str | None = None) -> None:
    """Put the settings of :func:`dds_environ` into this process's ``os.environ``.

    Raises RuntimeError when rclpy is already initialised in this process: Fast DDS has then
    already read its profile and the new settings would silently not apply.
    """
    rclpy = sys.modules.get("rclpy")
    if rclpy is not None and rclpy.ok():
        raise RuntimeError("apply_dds_environment() must run before rclpy.init()")
    os.environ.update(dds_environ(os.environ, domain_id=domain_id, profile=profile))


def _checked_domain_id(domain_id: int) -> int:
    if isinstance(domain_id, bool) or not isinstance(domain_id, int):
        raise TypeError(f"ROS domain id must be an int, got {type(domain_id).__name__}")
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS domain id must be in 0..{MAX_DOMAIN_ID}, got {domain_id}")
    return domain_id
