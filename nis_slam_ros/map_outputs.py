"""The mapping node's outputs for planners and point-cloud tools: a 2-D occupancy grid and the
semantic map as a point cloud.

* ``nav_msgs/OccupancyGrid`` on ``topics.occupancy`` (reliable, transient local): the SDF's
  height band ``robot_min_height`` .. ``robot_max_height`` (metres along the map's z axis)
  projected to ``occupancy_resolution`` m cells, unknown (-1) where no keyframe ray went, 0
  free, 100 occupied (:func:`nis_slam_core.occupancy.mapper_occupancy`); at most every
  ``occupancy_period`` s, only while someone subscribes and only when the map changed.
* ``sensor_msgs/PointCloud2`` on ``topics.semantic_cloud`` (reliable, transient local): the
  semantic mesh's vertices with fields ``x y z`` (float32 metres), ``rgb`` (float32 holding
  the packed 0x00RRGGBB, the PCL / RViz convention) and ``label`` (uint32 class id;
  :data:`UNKNOWN_CLOUD_LABEL` for a vertex without a class), on the
  same schedule (``mesh_period``) and conditions as the meshes.

Both are in ``map_frame``. Pure conversions (:func:`occupancy_to_msg`,
:func:`semantic_cloud_to_msg`, :func:`msg_to_semantic_cloud`) and :class:`MapOutputs`, the
timers the mapping node creates in its ``__init__``.
"""

from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion
from nav_msgs.msg import MapMetaData, OccupancyGrid
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from sensor_msgs.msg import PointCloud2, PointField

from nis_slam_core.occupancy import OccupancyGrid2D, OccupancyParams, mapper_occupancy

from . import conversions as cv
from .node_config import MappingNodeConfig, qos_profile

#: PointCloud2 layout of the semantic cloud: (name, offset, datatype); 20 bytes a point.
CLOUD_FIELDS = (("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32),
                ("rgb", 12, PointField.FLOAT32), ("label", 16, PointField.UINT32))
#: ``label`` of a point without a class (the mesh's negative UNKNOWN_LABEL).
UNKNOWN_CLOUD_LABEL = 0xFFFFFFFF
CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "rgb", "label"],
                        "formats": ["<f4", "<f4", "<f4", "<u4", "<u4"], "offsets": [0, 4, 8, 12, 16],
                        "itemsize": 20})


def occupancy_to_msg(grid: OccupancyGrid2D, stamp_ns: int, frame_id: str) -> OccupancyGrid:
    """OccupancyGrid2D -> nav_msgs/OccupancyGrid (row-major from the origin cell, z = 0)."""
    rows, cols = grid.cells.shape
    info = MapMetaData(map_load_time=cv.ns_to_stamp(stamp_ns), resolution=float(grid.resolution), width=cols,
                       height=rows, origin=Pose(position=Point(x=float(grid.origin[0]), y=float(grid.origin[1])),
                                                orientation=Quaternion(w=1.0)))
    msg = OccupancyGrid(header=cv.make_header(stamp_ns, frame_id), info=info)
    msg.data = np.ascontiguousarray(grid.cells, np.int8).reshape(-1).tolist()
    return msg


def msg_to_occupancy(msg: OccupancyGrid) -> OccupancyGrid2D:
    """nav_msgs/OccupancyGrid -> OccupancyGrid2D; ConversionError when the data does not fit
    width x height."""
    rows, cols = msg.info.height, msg.info.width
    data = np.asarray(msg.data, np.int8)
    if data.size != rows * cols:
        raise cv.ConversionError(f"occupancy data has {data.size} cells, width x height is {cols}x{rows}")
    p = msg.info.origin.position
    return OccupancyGrid2D(data.reshape(rows, cols), (p.x, p.y), float(msg.info.resolution))


def semantic_cloud_to_msg(points: np.ndarray, colors: np.ndarray, labels: np.ndarray, stamp_ns: int,
                          frame_id: str) -> PointCloud2:
    """points [N,3] metres, colors [N,3] uint8, labels [N] class ids (negative: unknown) ->
    PointCloud2 (fields of :data:`CLOUD_FIELDS`, little endian, dense)."""
    n = len(points)
    if colors.shape != (n, 3) or labels.shape != (n,):
        raise cv.ConversionError(f"cloud of {n} points needs colors [N,3] and labels [N], got {colors.shape}, "
                                 f"{labels.shape}")
    rec = np.zeros(n, CLOUD_DTYPE)
    rec["x"], rec["y"], rec["z"] = (np.asarray(points, np.float32)[:, i] for i in range(3))
    c = np.asarray(colors, np.uint32)
    rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    labels = np.asarray(labels, np.int64)
    rec["label"] = np.where(labels < 0, UNKNOWN_CLOUD_LABEL, labels).astype(np.uint32)
    msg = PointCloud2(header=cv.make_header(stamp_ns, frame_id), height=1, width=n, is_bigendian=False,
                      point_step=CLOUD_DTYPE.itemsize, row_step=CLOUD_DTYPE.itemsize * n, is_dense=True)
    msg.fields = [PointField(name=name, offset=off, datatype=dt, count=1) for name, off, dt in CLOUD_FIELDS]
    msg.data = rec.tobytes()
    return msg


def msg_to_semantic_cloud(msg: PointCloud2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PointCloud2 of :func:`semantic_cloud_to_msg`'s layout -> (points [N,3] float32,
    colors [N,3] uint8, labels [N] uint32); ConversionError for another layout."""
    layout = tuple((f.name, f.offset, f.datatype) for f in msg.fields)
    if layout != CLOUD_FIELDS or msg.point_step != CLOUD_DTYPE.itemsize or msg.is_bigendian:
        raise cv.ConversionError(f"not a semantic cloud (fields {layout}, point_step {msg.point_step})")
    n = msg.width * msg.height
    data = bytes(msg.data)
    if len(data) != n * CLOUD_DTYPE.itemsize:
        raise cv.ConversionError(f"cloud data has {len(data)} bytes, {n} points need {n * CLOUD_DTYPE.itemsize}")
    rec = np.frombuffer(data, CLOUD_DTYPE)
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    rgb = rec["rgb"]
    colors = np.stack([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255], axis=1).astype(np.uint8)
    return points, colors, rec["label"].copy()


class MapOutputs:
    """Occupancy grid and semantic cloud timers of the mapping node. ``lock`` guards the
    mapper; ``mapper()`` returns the current Mapper (or None); ``mesh()`` the semantic mesh of
    it (lock held), as the node's meshes are made."""

    def __init__(self, node, cfg: MappingNodeConfig, counter, lock, mapper, mesh):
        t = cfg.topics
        self.node, self.cfg, self.counter, self.lock = node, cfg, counter, lock
        self._mapper, self._mesh = mapper, mesh
        self.params = OccupancyParams(resolution=cfg.occupancy_resolution, min_height=cfg.robot_min_height,
                                      max_height=cfg.robot_max_height)
        self.grid_pub = node.create_publisher(OccupancyGrid, t.occupancy.name, qos_profile(t.occupancy))
        self.cloud_pub = node.create_publisher(PointCloud2, t.semantic_cloud.name, qos_profile(t.semantic_cloud))
        self.grid_version = self.cloud_version = -1
        self.info: dict = {}
        node.create_timer(cfg.occupancy_period, self._grid_tick, callback_group=MutuallyExclusiveCallbackGroup())
        node.create_timer(cfg.mesh_period, self._cloud_tick, callback_group=MutuallyExclusiveCallbackGroup())

    def _current(self, last: int):
        m = self._mapper()
        if m is None or m.model is None or m.version == last:
            return None
        return m

    def _grid_tick(self) -> None:
        if self.grid_pub.get_subscription_count() == 0:
            return
        t0 = time.monotonic()
        with self.lock:
            m = self._current(self.grid_version)
            if m is None:
                return
            grid, version = mapper_occupancy(m, self.params), m.version
        self.grid_pub.publish(occupancy_to_msg(grid, self.node.get_clock().now().nanoseconds, self.cfg.map_frame))
        self.grid_version = version
        self.counter.count("occupancy_grids")
        self.info["occupancy"] = {"version": version, **grid.counts(), "seconds": round(time.monotonic() - t0, 3)}

    def _cloud_tick(self) -> None:
        if self.cloud_pub.get_subscription_count() == 0:
            return
        t0 = time.monotonic()
        with self.lock:
            m = self._current(self.cloud_version)
            if m is None:
                return
            mesh, version = self._mesh(), m.version
        n = mesh.num_vertices
        colors = mesh.colors if mesh.colors is not None else np.full((n, 3), 128, np.uint8)
        labels = mesh.labels if mesh.labels is not None else np.zeros(n, np.int64)
        self.cloud_pub.publish(semantic_cloud_to_msg(mesh.vertices, colors, labels,
                                                     self.node.get_clock().now().nanoseconds, self.cfg.map_frame))
        self.cloud_version = version
        self.counter.count("semantic_clouds")
        self.info["semantic_cloud"] = {"version": version, "points": n, "seconds": round(time.monotonic() - t0, 3)}

    def status(self) -> dict:
        return {"map_outputs": dict(self.info)}
