"""Typed settings of the three nodes and how ROS parameters / params files map onto them.

Every node reads two typed configs from its ROS parameters:

* its node settings, one of :class:`SegmentationNodeConfig`, :class:`TrackingNodeConfig`,
  :class:`MappingNodeConfig` (common fields in :class:`NodeCommon`), as flat dotted parameter
  names: ``threads``, ``topics.color.name``, ``frame_queue_size`` ...;
* the core :class:`~nis_slam_core.config.SlamConfig` under the ``slam.`` prefix:
  ``slam.tracking.iterations``, ``slam.encoding.log2_hashmap_size`` ... over an optional core
  YAML file named by ``config_file`` (e.g. ``configs/tum.yaml``) over the paper defaults.

A standard ROS 2 params file sets them (``--ros-args --params-file FILE``; nested mappings
are flattened to dotted names by rcl, ``/**`` applies to every node)::

    /**:
      ros__parameters:
        threads: 1
        slam: {tracking: {iterations: 20}, encoding: {log2_hashmap_size: 12}}
    tracking_node:
      ros__parameters:
        frame_queue_size: 60

Unknown ``slam.*`` keys and wrongly typed values are :class:`ConfigError` (the node exits);
unknown other keys are reported by :func:`unknown_keys`. This module imports no ROS package:
:func:`declare_node_config` takes the node and imports nothing itself.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from nis_slam_core.config import ConfigError, SlamConfig, config_from_dict, load_config
from nis_slam_core.config import _apply as apply_mapping

#: Prefix of the core config's parameters.
SLAM_PREFIX = "slam"

#: Parameters every rclpy node has; never reported as unknown.
ROS_BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})

#: Where the project's shipped segmentation model and its label map live in a source checkout.
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "nis_segmenter.onnx"
DEFAULT_LABEL_MAP = DEFAULT_MODEL.with_name(DEFAULT_MODEL.stem + ".labels.yaml")


@dataclass
class TopicConfig:
    """One topic: name and QoS (history keep-last ``depth``)."""

    name: str
    reliability: Literal["reliable", "best_effort"] = "reliable"
    durability: Literal["volatile", "transient_local"] = "volatile"
    depth: int = 10


def _topic(name: str, reliability: str = "reliable", durability: str = "volatile", depth: int = 10):
    return field(default_factory=lambda: TopicConfig(name, reliability, durability, depth))


@dataclass
class Topics:
    """Every topic of the node system. Camera inputs default to RealSense names and
    best-effort QoS (matches reliable and best-effort drivers alike)."""

    color: TopicConfig = _topic("/camera/color/image_raw", "best_effort", depth=5)
    depth: TopicConfig = _topic("/camera/depth/image_raw", "best_effort", depth=5)
    camera_info: TopicConfig = _topic("/camera/color/camera_info", "best_effort", depth=5)
    segmentation: TopicConfig = _topic("/nis_slam/segmentation", depth=30)
    pose: TopicConfig = _topic("/nis_slam/pose", depth=100)
    path: TopicConfig = _topic("/nis_slam/path", durability="transient_local", depth=1)
    # Transient local: a (re)started mapping node still gets the latest keyframes.
    keyframe: TopicConfig = _topic("/nis_slam/keyframe", durability="transient_local", depth=20)
    map_update: TopicConfig = _topic("/nis_slam/map_update", durability="transient_local", depth=1)
    keyframe_poses: TopicConfig = _topic("/nis_slam/keyframe_poses", durability="transient_local", depth=1)
    semantic_mesh: TopicConfig = _topic("/nis_slam/semantic_mesh", durability="transient_local", depth=1)
    semantic_mesh_marker: TopicConfig = _topic("/nis_slam/semantic_mesh_marker", durability="transient_local",
                                               depth=1)
    status: TopicConfig = _topic("/nis_slam/status", depth=10)  # std_msgs/String JSON of every node
    # What a ROS 2 robot stack consumes: TF as tf2 expects it (static transforms
    # reliable + transient local, depth 1), odometry, the planner's 2-D map (latched), the
    # semantic map as a cloud (latched) and /diagnostics.
    tf: TopicConfig = _topic("/tf", depth=100)
    tf_static: TopicConfig = _topic("/tf_static", durability="transient_local", depth=1)
    odometry: TopicConfig = _topic("/nis_slam/odometry", depth=100)
    occupancy: TopicConfig = _topic("/nis_slam/occupancy", durability="transient_local", depth=1)
    semantic_cloud: TopicConfig = _topic("/nis_slam/semantic_cloud", durability="transient_local", depth=1)
    diagnostics: TopicConfig = _topic("/diagnostics", depth=10)


@dataclass
class Services:
    """Service names (mapping node: save_map, load_map, reset, checkpoint, render_view;
    tracking node: save_trajectory; every node: ``<status topic>/<node name>`` is its status)."""

    # nis_slam_msgs/SaveMap: map.npz, mapper_state.npz, mesh.ply, semantic_mesh.ply, keyframes.txt
    save_map: str = "/nis_slam/save_map"
    load_map: str = "/nis_slam/load_map"  # nis_slam_msgs/LoadMap: go on from a folder save_map wrote
    save_trajectory: str = "/nis_slam/save_trajectory"  # nis_slam_msgs/SaveMap: trajectory.txt (TUM)
    reset: str = "/nis_slam/reset"  # nis_slam_msgs/Reset
    checkpoint: str = "/nis_slam/checkpoint"  # std_srvs/Trigger: write a checkpoint now
    render_view: str = "/nis_slam/render_view"  # nis_slam_msgs/RenderView: colour, depth, labels of any camera


@dataclass
class NodeCommon:
    """Settings every node has."""

    threads: int = 0  # torch (and onnxruntime) threads; 0 = slam.threads
    # CPU priority: how much to raise this node's nice value (0..19); background nodes set it
    # so tracking gets the CPU first when the cores are short
    nice: int = 0
    status_period: float = 1.0  # seconds between status messages
    log_period: float = 10.0  # seconds between progress log lines
    config_file: str = ""  # core SlamConfig YAML applied under the slam.* parameters
    map_frame: str = "map"  # TF frame of the map (REP 105) in TF, odometry, occupancy and clouds
    input_timeout: float = 5.0  # seconds without input before the node warns which topics (QoS) it waits for
    topics: Topics = field(default_factory=Topics)
    services: Services = field(default_factory=Services)


@dataclass
class SegmentationNodeConfig(NodeCommon):
    """segmentation_node: colour image -> ONNX model -> /nis_slam/segmentation."""

    model: str = ""  # .onnx path; "" = models/nis_segmenter.onnx of the source checkout
    label_map: str = ""  # label map YAML; "" = <model stem>.labels.yaml if present, else the model's metadata
    # images waiting for inference; overflow drops the oldest fusion view first (counted);
    # keyframes alone may fill queue_size + slam.live.max_deferred_keyframes
    queue_size: int = 2
    input_height: int = 0  # network input size; 0 = the model's own / its metadata
    input_width: int = 0


@dataclass
class TrackingNodeConfig(NodeCommon):
    """tracking_node: synchronised RGB-D (+ segmentation) -> pose, path, keyframes."""

    use_segmentation: bool = True  # wait for /nis_slam/segmentation of every frame
    initial_pose: str = ""  # first frame's camera-to-world pose "tx ty tz qx qy qz qw" (m); "" = identity
    # A node that joins a running map (restarted, or the mapping node loaded one): the pose
    # its first frame is tracked from, "tx ty tz qx qy qz qw" (m; nis-slam-launch sets the
    # last pose published before on a restart); "" = the map's newest keyframe.
    join_pose: str = ""
    sync_slop: float = 0.02  # seconds: largest stamp difference within one frame set
    sync_queue_size: int = 10  # messages per input topic waiting for their partners
    frame_queue_size: int = 30  # synchronised frames waiting for tracking (or for the map)
    # A full frame queue drops every other frame ("thin": what is tracked stays evenly spaced,
    # never a long run of missing frames) or the oldest one ("oldest").
    queue_overflow: Literal["thin", "oldest"] = "thin"
    # Keyframes this node sent that the map it tracks against may still lack. 0 = like the
    # offline Slam (and NICE-SLAM's strict sync): the frame after a keyframe waits for the map
    # that contains it, so tracking never runs ahead into space the map has not seen; -1 = no limit.
    max_keyframes_ahead: int = 0
    map_wait_timeout: float = 10.0  # seconds a frame waits for that map before tracking goes on without it
    path_period: float = 1.0  # seconds between /nis_slam/path messages
    path_max_length: int = 10000  # poses in /nis_slam/path (the newest)
    output_root: str = ""  # save_trajectory writes only inside this folder; "" = $ROS_HOME/nis_slam (~/.ros/nis_slam)
    # TF (REP 105), see nis_slam_ros/tf_publisher.py. "base": map -> odom -> base_frame on
    # /tf (map -> odom identity) and base_frame -> camera on /tf_static; "map_odom": only
    # map -> odom, from an external odometry's odom -> base_frame read from /tf; "camera":
    # map -> camera frame; "off": no TF.
    tf_mode: Literal["base", "map_odom", "camera", "off"] = "base"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    camera_frame: str = ""  # "" = the colour images' header.frame_id
    base_to_camera: str = ""  # static camera pose in base_frame "tx ty tz qx qy qz qw" (m); "" = identity
    odom_tf_tolerance: float = 0.2  # seconds: largest gap of the external odom -> base TF around a frame's stamp
    # variance (m^2, rad^2) of directions the depth does not constrain, and of all when the
    # tracker reports no information matrix
    odometry_max_variance: float = 1.0


@dataclass
class MappingNodeConfig(NodeCommon):
    """mapping_node: keyframes -> fusion -> bundle adjustment -> map updates, meshes."""

    # messages waiting for mapping; overflow drops the oldest fusion view first (counted);
    # keyframes alone may fill keyframe_queue_size + slam.live.max_deferred_keyframes
    keyframe_queue_size: int = 16
    # map box "xmin ymin zmin xmax ymax zmax" (m); "" = first keyframe +- slam.mapping.map_half_extent
    map_bounds: str = ""
    checkpoint_dir: str = ""  # "" = no checkpoints (and no resume)
    checkpoint_every: int = 5  # keyframes between checkpoints
    resume: bool = True  # start from checkpoint_dir's checkpoint when there is one
    # a folder save_map wrote: start from its map (localisation in a known map, mapping goes
    # on); a checkpoint to resume from comes first; "" = a new map
    load_map: str = ""
    mesh_period: float = 5.0  # seconds between semantic meshes (only while someone subscribes)
    mesh_voxel_size: float = 0.0  # metres; 0 = slam.mapping.mesh_voxel_size
    mesh_max_faces: int = 300_000  # published meshes: more faces -> extracted again on a coarser grid (RViz budget)
    marker_color_by: Literal["semantic", "rgb"] = "semantic"
    label_map: str = ""  # label map YAML for meshes' class names/colours; "" = the default model's, if present
    render_max_pixels: int = 1920 * 1080  # largest width x height a render_view request may ask for
    output_root: str = ""  # save_map writes only inside this folder; "" = $ROS_HOME/nis_slam (~/.ros/nis_slam)
    # /nis_slam/occupancy (nis_slam_core/occupancy.py): the SDF between the robot's heights
    # (metres along the map's z axis, REP 103: z up) projected to a 2-D grid
    occupancy_period: float = 5.0  # seconds between grids (only while subscribed and the map changed)
    occupancy_resolution: float = 0.05  # metres per cell
    robot_min_height: float = 0.1  # metres: obstacles below this are ignored (floor, cables)
    robot_max_height: float = 1.0  # metres: the robot's height; above it is no obstacle


NODE_CONFIGS: dict[str, type[NodeCommon]] = {
    "segmentation_node": SegmentationNodeConfig,
    "tracking_node": TrackingNodeConfig,
    "mapping_node": MappingNodeConfig,
}


# --------------------------------------------------------------------------- flat <-> nested


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """A dataclass instance (or nested mapping) -> {dotted name: scalar value}."""
    items = dataclasses.asdict(obj).items() if dataclasses.is_dataclass(obj) else obj.items()
    out: dict[str, Any] = {}
    for key, value in items:
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            out.update(flatten(value, name))
        else:
            out[name] = value
    return out


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """{dotted name: value} -> nested mapping; a name that is both a value and a section is
    a ConfigError."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        parts = name.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"parameter {name!r}: {part!r} is a value, not a section")
        if isinstance(node.get(parts[-1]), dict):
            raise ConfigError(f"parameter {name!r} is a section, not a value")
        node[parts[-1]] = value
    return out


def _field_names(cls: type[NodeCommon]) -> set[str]:
    return set(flatten(cls()))


def node_config_from_dict(cls: type[NodeCommon], data: Mapping[str, Any]) -> NodeCommon:
    """Build a node config from nested plain data over its defaults (unknown keys and wrong
    types are ConfigError)."""
    cfg = cls()
    apply_mapping(cfg, dict(data), "")
    _validate(cfg)
    return cfg


def _validate(cfg: NodeCommon) -> None:
    if cfg.threads < 0:
        raise ConfigError(f"threads must be >= 0, got {cfg.threads}")
    if not 0 <= cfg.nice <= 19:
        raise ConfigError(f"nice must be in 0..19, got {cfg.nice}")
    for name in ("status_period", "log_period"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name} must be > 0 s, got {getattr(cfg, name)}")
    for name, topic in flatten_topics(cfg.topics).items():
        if not topic.name or topic.depth < 1:
            raise ConfigError(f"topics.{name}: needs a name and depth >= 1, got {topic}")
    checks = {
        "queue_size": 1, "sync_queue_size": 1, "frame_queue_size": 1, "path_max_length": 1, "max_keyframes_ahead": -1,
        "keyframe_queue_size": 1, "checkpoint_every": 1, "render_max_pixels": 1, "input_height": 0, "input_width": 0,
    }
    for name, least in checks.items():
        if hasattr(cfg, name) and getattr(cfg, name) < least:
            raise ConfigError(f"{name} must be >= {least}, got {getattr(cfg, name)}")
    for name in ("sync_slop", "mesh_voxel_size"):
        if hasattr(cfg, name) and getattr(cfg, name) < 0:
            raise ConfigError(f"{name} must be >= 0, got {getattr(cfg, name)}")
    for name in ("path_period", "mesh_period", "map_wait_timeout", "input_timeout", "occupancy_period",
                 "occupancy_resolution", "odom_tf_tolerance", "odometry_max_variance"):
        if hasattr(cfg, name) and not getattr(cfg, name) > 0:
            raise ConfigError(f"{name} must be > 0 s, got {getattr(cfg, name)}")
    if isinstance(cfg, TrackingNodeConfig):
        initial_pose(cfg)
        join_pose(cfg)
        base_to_camera(cfg)
    if isinstance(cfg, MappingNodeConfig) and not cfg.robot_max_height > cfg.robot_min_height:
        raise ConfigError(f"robot_max_height ({cfg.robot_max_height}) must exceed robot_min_height "
                          f"({cfg.robot_min_height})")
    if isinstance(cfg, MappingNodeConfig):
        map_bounds(cfg)


class OutputRefused(ValueError):
    """A save request that is not allowed: outside the output root, or over existing files."""


def output_root(cfg: NodeCommon) -> Path:
    """The folder a node's save services write into (``output_root``, absolute; "" =
    ``$ROS_HOME/nis_slam``, else ``~/.ros/nis_slam``): never the node's working directory."""
    text = getattr(cfg, "output_root", "")
    if text:
        return Path(text).expanduser().resolve()
    ros_home = os.environ.get("ROS_HOME")
    return (Path(ros_home).expanduser() if ros_home else Path.home() / ".ros").resolve() / "nis_slam"


def resolve_output_dir(root: Path, requested: str, create: bool = True) -> Path:
    """The folder a save (or load) request names, inside ``root``: a relative ``requested``
    is taken from ``root`` ("" = ``root`` itself), an absolute one must lie inside it;
    symbolic links are resolved first, so neither ``..`` nor a link leads out. The root is
    created if missing, the requested folder too (``create``) but only where its parent
    exists (no chains of new folders from a typo). Raises :class:`OutputRefused` with the
    reason."""
    root.mkdir(parents=True, exist_ok=True)
    root = root.resolve()
    if "\0" in requested:
        raise OutputRefused("the path contains a NUL character")
    target = Path(requested).expanduser()
    target = (target if target.is_absolute() else root / target).resolve()
    if target != root and root not in target.parents:
        raise OutputRefused(f"{requested!r} is outside the output root {root} (parameter output_root)")
    if target.exists() and not target.is_dir():
        raise OutputRefused(f"{target} is a file, not a folder")
    if not target.exists():
        if not create:
            raise OutputRefused(f"{target} does not exist")
        if not target.parent.is_dir():
            raise OutputRefused(f"{target.parent} does not exist (only the last folder of a path is created)")
        target.mkdir()
    return target


def refuse_overwrite(folder: Path, names: tuple[str, ...], overwrite: bool) -> None:
    """Raise :class:`OutputRefused` if any of ``names`` exists in ``folder`` and not ``overwrite``."""
    present = [n for n in names if (folder / n).exists()]
    if present and not overwrite:
        raise OutputRefused(f"{', '.join(present)} exist(s) in {folder}; not overwriting (set overwrite: true)")


def parse_floats(text: str, n: int, name: str) -> tuple[float, ...] | None:
    """``n`` finite numbers separated by spaces or commas, or None for an empty string."""
    if not text.strip():
        return None
    try:
        values = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        raise ConfigError(f"{name}: expected {n} numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{name}: expected {n} finite numbers, got {text!r}")
    return values


def _pose_parameter(text: str, name: str) -> np.ndarray | None:
    """[4,4] camera-to-world pose of a "tx ty tz qx qy qz qw" parameter (m); None when empty."""
    from nis_slam_core.geometry import tum_to_pose

    values = parse_floats(text, 7, name)
    if values is None:
        return None
    if np.linalg.norm(values[3:]) < 1e-9:
        raise ConfigError(f"{name}: the quaternion (qx qy qz qw) is zero: {text!r}")
    return tum_to_pose(np.array(values))


def initial_pose(cfg: TrackingNodeConfig) -> np.ndarray:
    """[4,4] camera-to-world start pose of ``cfg.initial_pose`` (identity when empty)."""
    pose = _pose_parameter(cfg.initial_pose, "initial_pose")
    return np.eye(4) if pose is None else pose


def join_pose(cfg: TrackingNodeConfig) -> np.ndarray | None:
    """[4,4] camera-to-world pose of ``cfg.join_pose`` (None when empty: join at the map's
    newest keyframe)."""
    return _pose_parameter(cfg.join_pose, "join_pose")


def base_to_camera(cfg: TrackingNodeConfig) -> np.ndarray:
    """[4,4] pose of the camera in ``cfg.base_frame`` of ``cfg.base_to_camera`` (identity
    when empty)."""
    pose = _pose_parameter(cfg.base_to_camera, "base_to_camera")
    return np.eye(4) if pose is None else pose


def map_bounds(cfg: MappingNodeConfig) -> np.ndarray | None:
    """[2,3] map box of ``cfg.map_bounds`` (None when empty)."""
    values = parse_floats(cfg.map_bounds, 6, "map_bounds")
    if values is None:
        return None
    box = np.array(values).reshape(2, 3)
    if not np.all(box[1] > box[0]):
        raise ConfigError(f"map_bounds: max must exceed min on every axis, got {cfg.map_bounds!r}")
    return box


def flatten_topics(topics: Topics) -> dict[str, TopicConfig]:
    return {f.name: getattr(topics, f.name) for f in dataclasses.fields(topics)}


def load_node_config(cls: type[NodeCommon], values: Mapping[str, Any],
                     base_dir: Path | None = None) -> tuple[NodeCommon, SlamConfig]:
    """(node settings, SlamConfig) from flat parameter values (ROS parameters as a node sees
    them). Keys that are neither this node's fields nor ``slam.*`` are ignored here (see
    :func:`unknown_keys`). ``config_file`` is resolved against ``base_dir`` when relative."""
    own = _field_names(cls)
    node_values = {k: v for k, v in values.items() if k in own}
    cfg = node_config_from_dict(cls, unflatten(node_values))
    base = SlamConfig()
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        base = load_config(path, base)
    slam_values = {k[len(SLAM_PREFIX) + 1:]: v for k, v in values.items() if k.startswith(SLAM_PREFIX + ".")}
    try:
        slam = config_from_dict(unflatten(slam_values), base)
    except ConfigError as exc:
        raise ConfigError(f"{SLAM_PREFIX} parameters: {exc}") from None
    if cfg.threads == 0:
        cfg.threads = slam.threads
    return cfg, slam


def unknown_keys(values: Mapping[str, Any]) -> list[str]:
    """Parameter names no node knows (typos), ``slam.*`` excluded (validated strictly)."""
    known = set(ROS_BUILTIN_PARAMETERS)
    for cls in NODE_CONFIGS.values():
        known |= _field_names(cls)
    return sorted(k for k in values if k not in known and not k.startswith(SLAM_PREFIX + "."))


# --------------------------------------------------------------------------- params files


def read_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """The flat parameters a params file gives node ``node_name``: its ``/**`` section, then
    its own section (``node_name`` or ``/node_name``) on top, as rcl merges them."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"params file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of node names to ros__parameters")
    out: dict[str, Any] = {}
    for key in ("/**", node_name, "/" + node_name):
        section = data.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters", {}), dict):
            raise ConfigError(f"{path}: section {key!r} must hold a 'ros__parameters' mapping")
        out.update(flatten(section.get("ros__parameters") or {}))
    return out


def config_from_params_file(path: str | Path, node_name: str) -> tuple[NodeCommon, SlamConfig]:
    """What node ``node_name`` would run with, given only this params file."""
    values = read_params_file(path, node_name)
    return load_node_config(NODE_CONFIGS[node_name], values)


def write_params_file(path: str | Path, sections: Mapping[str, Mapping[str, Any]]) -> None:
    """Write {node name or "/**": {flat or nested parameters}} as a ROS 2 params file."""
    data = {name: {"ros__parameters": unflatten(flatten(dict(values)))} for name, values in sections.items()}
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False))


# --------------------------------------------------------------------------- rclpy side


def declare_node_config(node, cls: type[NodeCommon]) -> tuple[NodeCommon, SlamConfig]:
    """Read this node's settings and SlamConfig from its parameters, then declare every
    field with its effective value (so ``ros2 param list/get`` shows the running config).

    The node must be created with ``automatically_declare_parameters_from_overrides=True``
    (see :func:`node_options`). Raises ConfigError for invalid values; logs unknown keys."""
    given = {name: p.value for name, p in node.get_parameters_by_prefix("").items()}
    cfg, slam = load_node_config(cls, given)
    unknown = unknown_keys(given)
    if unknown:
        node.get_logger().warning(f"unknown parameters ignored: {unknown}")
    effective = flatten(cfg) | flatten(slam, SLAM_PREFIX)
    for name, value in effective.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, value)
    return cfg, slam


def node_options() -> dict[str, Any]:
    """Keyword arguments for ``rclpy.node.Node`` that :func:`declare_node_config` needs."""
    return {"automatically_declare_parameters_from_overrides": True}


def qos_profile(topic: TopicConfig):
    """rclpy QoSProfile of a topic config."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=topic.depth,
        reliability=(ReliabilityPolicy.RELIABLE if topic.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if topic.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE))
