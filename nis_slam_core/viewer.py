"""Live web viewer of a SLAM run: camera images, trajectory, (semantic) mesh and status in a
browser, with the Rerun SDK (``rerun-sdk`` from PyPI, whose web viewer is served from the
wheel itself: no network, no desktop app). ROS-free: the offline run (``nis-slam run
--viewer``) and the node system's viewer (``nis-slam-view``, nis_slam_ros/viewer.py) both
log through :class:`LiveViewer`.

Entities (map frame, z up as REP 103 when the run's initial pose makes it so):
``world/camera`` (pose) with ``world/camera/image`` (pinhole + colour image),
``world/trajectory`` (line strip, metres), ``world/mesh`` (vertex colours: semantic
palette or RGB), ``status`` (text). Timeline ``frame`` (frame index).

The viewer page is ``url`` (``http://127.0.0.1:<web_port>/?url=<grpc>``); the gRPC server
keeps at most ``memory_limit`` of the log for late viewers (oldest dropped first).
"""

from __future__ import annotations

import json
from urllib.parse import quote

import numpy as np

from .geometry import Intrinsics


class LiveViewer:
    """One recording served to the web viewer; every method is cheap enough to call per frame
    (images are logged at most every ``image_every`` frames). The 3-D view starts looking at
    ``look_at`` [3] (metres) from ``extent`` m away, above it (z up)."""

    def __init__(self, web_port: int = 9090, grpc_port: int = 9876, memory_limit: str = "512MiB",
                 image_every: int = 1, application: str = "nis_slam", look_at=(0.0, 0.0, 0.0), extent: float = 4.0):
        import rerun as rr

        self.rr = rr
        self.image_every = max(1, image_every)
        import rerun.blueprint as rrb

        self.rec = rr.RecordingStream(application)
        layout = rrb.Blueprint(
            rrb.Horizontal(rrb.Spatial3DView(origin="world", name="map", eye_controls=rrb.EyeControls3D(
                               position=np.asarray(look_at, float) + extent * np.array([0.0, -0.9, 1.1]),
                               look_target=look_at, eye_up=(0.0, 0.0, 1.0))),
                           rrb.Vertical(rrb.Spatial2DView(origin="world/camera/image", name="camera"),
                                        rrb.TextDocumentView(origin="status", name="status")),
                           column_shares=[3, 1]),
            rrb.TimePanel(play_state="following"), collapse_panels=True)
        self.grpc_url = rr.serve_grpc(grpc_port=grpc_port, recording=self.rec, server_memory_limit=memory_limit,
                                      default_blueprint=layout)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.grpc_url)
        self.url = f"http://127.0.0.1:{web_port}/?url={quote(self.grpc_url, safe='')}"
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.positions: list[np.ndarray] = []

    def _time(self, index: int) -> None:
        self.rr.set_time("frame", sequence=int(index), recording=self.rec)

    def frame(self, index: int, pose: np.ndarray, camera: Intrinsics | None = None,
              color: np.ndarray | None = None) -> None:
        """One tracked frame: camera-to-world pose [4,4] (metres, OpenCV axes), optional
        pinhole and colour [H,W,3] uint8; extends the trajectory."""
        rr = self.rr
        self._time(index)
        pose = np.asarray(pose, np.float64)
        self.rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self.positions.append(pose[:3, 3].copy())
        self.rec.log("world/trajectory", rr.LineStrips3D([np.stack(self.positions)], colors=[(255, 140, 0)],
                                                         radii=rr.Radius.ui_points(2.5)))
        if index % self.image_every:
            return
        if camera is not None:
            self.rec.log("world/camera/image", rr.Pinhole(focal_length=[camera.fx, camera.fy],
                                                          principal_point=[camera.cx, camera.cy],
                                                          width=camera.width, height=camera.height,
                                                          camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
        if color is not None:
            self.rec.log("world/camera/image", rr.Image(np.ascontiguousarray(color)))

    def trajectory(self, index: int, positions: np.ndarray) -> None:
        """Replace the trajectory by positions [N,3] metres (e.g. after bundle adjustment)."""
        self._time(index)
        self.positions = [p for p in np.asarray(positions, np.float64).reshape(-1, 3)]
        if self.positions:
            self.rec.log("world/trajectory", self.rr.LineStrips3D([np.stack(self.positions)], colors=[(255, 140, 0)],
                                                                  radii=self.rr.Radius.ui_points(2.5)))

    def mesh(self, index: int, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> None:
        """The map's mesh: vertices [V,3] metres, faces [F,3], per-vertex colours [V,3] uint8."""
        self._time(index)
        self.rec.log("world/mesh", self.rr.Mesh3D(vertex_positions=np.asarray(vertices, np.float32),
                                                   triangle_indices=np.asarray(faces, np.uint32),
                                                   vertex_colors=None if colors is None else np.asarray(colors)))

    def status(self, index: int, fields: dict) -> None:
        """A status JSON object as a text document."""
        self._time(index)
        self.rec.log("status", self.rr.TextDocument(json.dumps(fields, indent=1, sort_keys=True, default=str)))

    def close(self) -> None:
        self.rec.flush()


class RunViewer:
    """What ``nis-slam run --viewer`` shows of an offline run: every frame's camera, image
    and the trajectory; every ``mesh_every`` keyframes and at the end the semantic
    mesh (class colours) and the run's counts."""

    def __init__(self, viewer: LiveViewer, camera: Intrinsics, mesh_every: int = 5):
        self.viewer, self.camera, self.mesh_every = viewer, camera, max(1, mesh_every)
        self.keyframes = 0
        self.frames = 0

    def frame(self, frame, result, slam) -> None:
        """After ``slam.process`` of a dataset frame (``result`` its FrameResult or None)."""
        if result is None:
            return
        self.frames += 1
        self.viewer.frame(result.index, result.pose, self.camera, frame.color)
        if result.keyframe:
            self.keyframes += 1
            if self.keyframes % self.mesh_every == 0:
                self.show_mesh(result.index, slam.mesh())
            self.viewer.status(result.index, {"frames": self.frames, "keyframes": self.keyframes,
                                              "lost": slam.lost, "dropped": slam.dropped,
                                              "map_version": slam.mapper.version})

    def show_mesh(self, index: int, mesh) -> None:
        from .mesh import semantic_colored

        if not mesh.is_empty:
            coloured = semantic_colored(mesh)
            self.viewer.mesh(index, coloured.vertices, coloured.faces, coloured.colors)

    def finish(self, slam, mesh, index: int) -> None:
        """The refined trajectory and the final mesh."""
        _, poses = slam.trajectory()
        self.viewer.trajectory(index, poses[:, :3, 3])
        self.show_mesh(index, mesh)
        self.viewer.status(index, {"frames": self.frames, "keyframes": self.keyframes, "lost": slam.lost,
                                   "dropped": slam.dropped, "map_version": slam.mapper.version, "finished": True})
        self.viewer.close()
