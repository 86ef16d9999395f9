"""The tracking front end: a frame in; a pose, a keyframe decision or a drop reason out.

:class:`TrackingFrontEnd` owns everything on the tracking side of NIS-SLAM that is not the
pose optimisation itself (:class:`~nis_slam_core.tracking.Tracker`): the first frame's pose,
the invalid-depth drop, the keyframe schedule, the trajectory (frames stored relative to
their keyframe, so it follows bundle adjustment), which map versions and refined keyframe
poses apply, the map-wait policy, reset and join. The offline :class:`~nis_slam_core.slam.Slam`
and the ROS tracking node both drive it; the node only converts messages and publishes.

Schedules (``SlamConfig.schedule``):

- "exact": every ``mapping.keyframe_every``-th tracked frame is a keyframe, and a frame
  waits (:meth:`TrackingFrontEnd.waits_for_map`) until a map holding the last keyframe has
  arrived, for at most ``map_wait_timeout`` seconds (mapping node down or stuck).
- "live": tracking never waits. A keyframe is taken by need (:class:`KeyframePolicy`), and
  only while at most ``live.max_pending_keyframes`` sent keyframes are missing from the maps
  received, so keyframes come at the rate mapping absorbs; one wanted meanwhile is deferred
  (:class:`~nis_slam_core.deferred_keyframes.DeferredKeyframes`) and sent when mapping can
  take it and no keyframe is wanted, or when the input ends. Fusion views are taken once a
  map exists (a view before it has no map to fuse into). Before the first map, and when
  the map cannot place a frame, frames are tracked frame to frame
  (:class:`~nis_slam_core.frame_odometry.FrameOdometry`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from .config import SlamConfig
from .deferred_keyframes import DeferredKeyframe, DeferredKeyframes
from .frame_odometry import FrameOdometry
from .geometry import Intrinsics, backproject_pixels, so3_exp, so3_log
from .frames import FrameError, sanitize_depth
from .mesh import visible_mask
from .model import MapSnapshot
from .semantics2d import Semantics2D
from .tracking import Tracker, TrackResult
from .undistortion import Undistorter


class TrackingState(str, Enum):
    """How a frame's pose was found."""

    TRACKING = "tracking"  # against the map
    RELOCALISED = "relocalised"  # against the map, after a search far from the prediction
    ODOMETRY = "odometry"  # frame to frame (no usable map)
    LOST = "lost"  # neither: the prediction, published flagged


class KeyframeDecision(Enum):
    """What the keyframe policy makes of a frame."""

    NONE = "none"
    KEYFRAME = "keyframe"  # map it now
    DEFER = "defer"  # live: wanted, but mapping has not absorbed the last keyframe: keep it for later


class FrameDrop(Exception):
    """A frame that cannot be used: ``reason`` (a counter key) and a message."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass
class TrackedFrame:
    """One processed frame. pose: [4,4] camera-to-world (metres); residual: the tracker's
    (metres; 0 for the first frame); keyframe: it is to be mapped; fusion_view: its
    semantics are wanted for multi-view fusion; information: the map tracker's 6x6 twist
    information (see :class:`~nis_slam_core.tracking.TrackResult`; None when the pose came
    otherwise); degenerate: the map's geometry left some direction unconstrained;
    weak_directions [K,6]: those directions (camera-centred, see
    :class:`~nis_slam_core.degeneracy.Constraint`; empty when none or unknown); backlog: a
    deferred keyframe (an earlier frame) to be mapped now, sent like a keyframe."""

    index: int
    stamp_ns: int
    pose: np.ndarray
    state: TrackingState
    residual: float
    keyframe: bool
    fusion_view: bool
    information: np.ndarray | None = None
    degenerate: bool = False
    weak_directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    backlog: DeferredKeyframe | None = None

    @property
    def tracked(self) -> bool:
        return self.state is not TrackingState.LOST


def motion_power(delta: np.ndarray, k: float) -> np.ndarray:
    """A rigid motion delta [4,4] repeated ``k`` (any real) times: rotation angle x k about the
    same axis, translation x k (first order in the rotation: frame-to-frame motions are small)."""
    out = np.eye(4)
    out[:3, :3] = so3_exp(so3_log(delta[:3, :3]) * k)
    out[:3, 3] = delta[:3, 3] * k
    return out


def rotation_angle(r: np.ndarray) -> float:
    """Angle (radians) of a 3x3 rotation matrix."""
    return float(np.linalg.norm(so3_log(r)))


class KeyframePolicy:
    """Which tracked frame becomes a keyframe.

    "exact": the first frame, then every ``every``-th processed frame once tracked (a refused
    keyframe leaves the count, so the next tracked frame is tried). "live": a tracked frame is
    wanted at least ``min_keyframe_interval`` s after the last keyframe (or deferred one) when
    the camera moved ``keyframe_translation`` m / turned ``keyframe_rotation`` rad since it, or
    ``keyframe_interval`` s passed; it is a keyframe when the mapper can absorb one (``pending``
    below ``max_pending_keyframes``), else deferred. Once the mapper can absorb again, a frame
    after a deferred one is a keyframe at once (the map is wanted where the camera is)."""

    def __init__(self, cfg: SlamConfig):
        self.live = cfg.schedule == "live"
        self.every = cfg.mapping.keyframe_every
        self.lc = cfg.live
        self.since_keyframe = 0
        self.last_pose: np.ndarray | None = None
        self.last_time = -math.inf
        self.deferred_since_keyframe = False

    def decide(self, tracked: bool, first: bool, pose: np.ndarray, now: float, pending: int) -> KeyframeDecision:
        """Count one processed frame (at ``now`` s, pose [4,4]): what it becomes."""
        self.since_keyframe += 1
        none, keyframe = KeyframeDecision.NONE, KeyframeDecision.KEYFRAME
        if first:
            return keyframe if tracked else none
        if not tracked:
            return none
        if not self.live:
            return keyframe if self.since_keyframe >= self.every else none
        lc = self.lc
        absorbs = pending < lc.max_pending_keyframes
        if absorbs and self.deferred_since_keyframe:
            return keyframe
        if now - self.last_time < lc.min_keyframe_interval:
            return none
        rel = np.linalg.inv(self.last_pose) @ pose
        wanted = (np.linalg.norm(rel[:3, 3]) >= lc.keyframe_translation
                  or rotation_angle(rel[:3, :3]) >= lc.keyframe_rotation or now - self.last_time >= lc.keyframe_interval)
        if not wanted:
            return none
        return keyframe if absorbs else KeyframeDecision.DEFER

    def added(self, pose: np.ndarray, now: float, deferred: bool = False) -> None:
        """A keyframe was taken (or, ``deferred``, kept for later) at ``pose`` [4,4], ``now`` s:
        the next one is measured from here."""
        self.since_keyframe = 0
        self.deferred_since_keyframe = deferred
        self.last_pose = np.asarray(pose, np.float64)
        self.last_time = now


class KeyframeTrajectory:
    """Frame poses stored relative to their keyframe, so the trajectory follows the keyframes'
    bundle-adjusted poses. Keyframes are named by a key (their frame index)."""

    def __init__(self):
        self.keyframes: dict[int, np.ndarray] = {}  # key -> [4,4] latest camera-to-world
        self.frames: list[tuple[int, int, np.ndarray]] = []  # (frame index, keyframe key, T_kf^-1 T)

    def set_keyframe(self, key: int, pose: np.ndarray) -> None:
        """Add a keyframe or update its (refined) pose."""
        self.keyframes[int(key)] = np.asarray(pose, np.float64)

    def add(self, index: int, key: int, pose: np.ndarray) -> None:
        """Frame ``index`` at ``pose`` [4,4], attached to keyframe ``key``."""
        self.frames.append((int(index), int(key), np.linalg.inv(self.keyframes[key]) @ pose))

    def pop(self) -> None:
        """Forget the newest frame (its keyframe was refused)."""
        index, key, _ = self.frames.pop()
        if key == index:
            self.keyframes.pop(key, None)

    def __len__(self) -> int:
        return len(self.frames)

    def poses(self) -> tuple[list[int], np.ndarray]:
        """(frame indices, [N,4,4] camera-to-world) with the latest keyframe poses."""
        if not self.frames:
            return [], np.zeros((0, 4, 4))
        return [i for i, _, _ in self.frames], np.stack([self.keyframes[k] @ rel for _, k, rel in self.frames])


class TrackingFrontEnd:
    """Frames in, poses and keyframe decisions out (see the module docstring).

    camera: the (undistorted) pinhole camera of every frame; start_pose: [4,4] of the first
    frame (identity by default); map_wait_timeout: seconds an "exact" frame waits for the map
    of the last keyframe before tracking goes on against the map it has; max_keyframes_ahead:
    keyframes the map tracked against may lack before an "exact" frame waits (-1: no limit);
    join_pose: [4,4] where the first frame starts from when this front end joins a running map
    (restarted mid-run: its predecessor's last pose), instead of the map's newest keyframe."""

    odometry_reference_motion = 0.05  # metres; see _new_odometry_reference
    coverage_columns = 40  # grid columns of the map coverage test (_map_covers)
    coverage_keyframes = 32  # the mapped keyframes nearest the camera that test looks through
    max_velocity_gap = 30.0  # frame gaps beyond this: the velocity prior is not extrapolated

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int, start_pose: np.ndarray | None = None,
                 map_wait_timeout: float = math.inf, max_keyframes_ahead: int = 0,
                 join_pose: np.ndarray | None = None):
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.live = cfg.schedule == "live"
        self.map_wait_timeout = map_wait_timeout
        self.max_keyframes_ahead = max_keyframes_ahead
        self.start_pose = np.eye(4) if start_pose is None else np.asarray(start_pose, np.float64)
        self.join_pose = None if join_pose is None else np.asarray(join_pose, np.float64)
        self.map_floor = -1  # map versions <= this are ignored (after a reset)
        self._new_map()

    def _new_map(self) -> None:
        """Forget the map and the trajectory: the next frame starts a new map at start_pose."""
        cfg = self.cfg
        self.tracker = Tracker(cfg, self.camera, self.n_classes)
        self.tracker.map_version = self.map_floor
        lc = cfg.live
        self.odometry = FrameOdometry(self.camera, lc.odometry_points, lc.odometry_iterations, seed=cfg.seed,
                                      smoothing=lc.odometry_smoothing) if self.live else None
        self.policy = KeyframePolicy(cfg)
        self.path = KeyframeTrajectory()
        self.stamps: dict[int, int] = {}  # frame index -> stamp (ns)
        self.known_keyframes: dict[int, np.ndarray] = {}  # refined poses reported by the mapper
        self.keyframe_poses_version = self.map_floor
        self.unmapped: deque[int] = deque()  # keyframes sent that no applied map holds yet
        self.poses_mapped: tuple[int, set[int]] | None = None  # (map version, the keyframes it holds)
        self.keyframe_sent = False
        self.last_kf: int | None = None
        self._kf_undo: tuple[int | None, bool] = (None, False)  # (last_kf, keyframe_sent) before the newest keyframe
        self.next_index = 0
        self.since_view = 0
        self.map_stalled = False
        self.waiting_since: float | None = None
        self.last_pose: np.ndarray | None = None
        self.map_disagreements = 0  # live frames whose map pose the odometry overruled
        self.last_result: TrackResult | None = None  # the map tracker's, of the newest frame it tracked
        self.map_failed_version: int | None = None  # live: the map version that last failed to place a frame
        self._stamp_prev: int | None = None  # stamp (ns) of the tracker's last pose
        self._gap: int | None = None  # ns between the tracker's last two poses (its velocity's time base)
        self.deferred = DeferredKeyframes(lc.max_deferred_keyframes, lc.keyframe_translation, lc.keyframe_rotation)

    @property
    def deferred_dropped(self) -> int:
        """Deferred keyframes dropped as redundant when more were wanted than are kept."""
        return self.deferred.dropped

    # ------------------------------------------------------------------ the map
    @property
    def have_map(self) -> bool:
        return self.tracker.model is not None

    @property
    def map_version(self) -> int:
        return self.tracker.map_version if self.have_map else -1

    def waits_for_map(self, now: float) -> bool:
        """Whether a frame due now must wait for a newer map: "exact" only, while the map
        lacks the last keyframe (the first map: always; later ones: until
        ``map_wait_timeout`` s passed since the wait began, then tracking goes on until a
        map catches up). ``now``: seconds on any monotonic clock."""
        if self.live or not self.keyframe_sent:
            return False
        if not self.have_map:
            return True
        if self.map_stalled or not 0 <= self.max_keyframes_ahead < len(self.unmapped):
            return False
        if self.waiting_since is None:
            self.waiting_since = now
        if now - self.waiting_since < self.map_wait_timeout:
            return True
        self.map_stalled = True
        return False

    @property
    def behind(self) -> bool:
        """Keyframes were sent that the maps received do not hold yet."""
        return bool(self.unmapped)

    def apply_map(self, snap: MapSnapshot) -> bool:
        """Track against ``snap`` from now on if it is newer than the map held and not from
        before a reset. ValueError for a snapshot that does not fit the configuration."""
        if snap.version <= max(self.tracker.map_version, self.map_floor):
            return False
        n = snap.n_classes
        if n is not None and n != self.tracker.n_classes:  # live frames carry no semantics: the map says
            self.n_classes = self.tracker.n_classes = n
            self.tracker.model = None  # rebuilt with the map's layout
        self.tracker.update_map(snap)
        self.waiting_since = None
        self._confirm_mapped()
        return True

    def apply_keyframe_poses(self, version: int, poses: dict[int, np.ndarray]) -> bool:
        """Bundle-adjusted keyframe poses (frame index -> [4,4]) of map ``version``: they
        re-anchor the trajectory and correct the motion model. Older versions are ignored."""
        if version <= self.keyframe_poses_version:
            return False
        for index, pose in poses.items():
            self.known_keyframes[index] = pose
            if index not in self.path.keyframes:
                continue
            if index == self.last_kf and self.tracker.prev is not None:
                delta = pose @ np.linalg.inv(self.path.keyframes[index])
                self.tracker.correct_last_pose(delta @ self.tracker.prev)
            self.path.set_keyframe(index, pose)
        self.keyframe_poses_version = version
        if poses:
            self.poses_mapped = (version, set(poses))
            self._confirm_mapped()
        return True

    def _confirm_mapped(self) -> None:
        """Drop the keyframes the applied map holds from ``unmapped``, and every one sent
        before them (the mapper maps in the order they were sent, so one it dropped never
        holds tracking up)."""
        if self.poses_mapped is None:
            return
        version, mapped = self.poses_mapped
        if self.tracker.map_version < version:
            return  # the poses of a map that has not been applied yet
        held = [i for i, index in enumerate(self.unmapped) if index in mapped]
        if held:
            for _ in range(held[-1] + 1):
                self.unmapped.popleft()
            self.map_stalled = False

    def reset(self, version: int) -> bool:
        """The mapper dropped its map (versions <= ``version`` are the old one): the next
        frame starts a new map where the camera is now."""
        if version <= self.map_floor:
            return False
        self.map_floor = version
        if self.last_pose is not None:
            self.start_pose = self.last_pose
        self._new_map()
        return True

    # ------------------------------------------------------------------ frames
    def process(self, color: np.ndarray, depth: np.ndarray, stamp_ns: int, now: float,
                semantics: Semantics2D | None = None, gt_pose: np.ndarray | None = None,
                index: int | None = None) -> TrackedFrame:
        """Track one frame: color [H,W,3] uint8, depth [H,W] metres, stamp (ns), ``now``
        (seconds, the keyframe policy's clock), semantics at any resolution (confidence
        guides point sampling), gt_pose [4,4] to take instead of tracking, index (default:
        the next). FrameDrop for a frame that cannot be used."""
        if not self.keyframe_sent and self.have_map and self.known_keyframes:
            self._join()
        if index is None:
            index = self.next_index
        self.next_index = max(self.next_index, index + 1)
        first = not self.keyframe_sent
        conf = None if semantics is None else semantics.confidence
        residual = 0.0
        if first:
            if not np.any(np.nan_to_num(depth) > 0):
                raise FrameDrop("no_valid_depth", f"frame {index} has no valid depth: cannot start a map")
            pose = self.start_pose.copy() if gt_pose is None else np.asarray(gt_pose, np.float64)
            state = TrackingState.TRACKING
            try:
                self.tracker.remember_reference(color, depth, pose)
            except FrameError as exc:
                raise FrameDrop("bad_frame", f"frame {index}: {exc}") from None
            self.tracker.set_pose(pose)
        elif gt_pose is not None:
            pose, state = np.asarray(gt_pose, np.float64), TrackingState.TRACKING
            self.tracker.set_pose(pose)
        else:
            self._scale_velocity(stamp_ns)
            pose, state, residual = self._estimate(color, depth, conf, index)
        result = self.last_result if state in (TrackingState.TRACKING, TrackingState.RELOCALISED) else None
        tracked = state is not TrackingState.LOST
        if tracked:
            if self._stamp_prev is not None and stamp_ns > self._stamp_prev:
                self._gap = stamp_ns - self._stamp_prev
            self._stamp_prev = int(stamp_ns)
        else:
            self._gap = None  # the tracker dropped its velocity
        decision = self.policy.decide(tracked, first, pose, now, len(self.unmapped))
        keyframe = decision is KeyframeDecision.KEYFRAME
        fusion_view = False
        backlog = None
        if decision is KeyframeDecision.DEFER:
            self.deferred.add(DeferredKeyframe(index, int(stamp_ns), color, depth, pose))
            self.policy.added(pose, now, deferred=True)
        elif (decision is KeyframeDecision.NONE and self.deferred
              and len(self.unmapped) < self.cfg.live.max_pending_keyframes):
            backlog = self.deferred.pop_oldest()  # mapping has room and the camera needs none
            self.unmapped.append(backlog.index)
        if keyframe:
            self.path.set_keyframe(index, pose)
            self._kf_undo = (self.last_kf, self.keyframe_sent)
            self.last_kf, self.keyframe_sent = index, True
            self.unmapped.append(index)
            self.policy.added(pose, now)
            self.since_view = 0
        elif tracked and self.cfg.semantic.fusion:
            self.since_view += 1
            fusion_view = (semantics is not None if not self.live
                           else self.have_map and self.since_view % self.cfg.live.fusion_stride == 0)
        self.path.add(index, self.last_kf, pose)
        self.stamps[index] = int(stamp_ns)
        self.last_pose = pose
        if self.odometry is not None and tracked and self._new_odometry_reference(pose):
            self.odometry.set_reference(sanitize_depth(depth, self.cfg.render.far), pose)
        return TrackedFrame(index, int(stamp_ns), pose, state, residual, keyframe, fusion_view,
                            None if result is None else result.information,
                            bool(result is not None and result.degenerate),
                            np.zeros((0, 6)) if result is None else result.weak_directions, backlog)

    def flush_deferred(self) -> list[DeferredKeyframe]:
        """The deferred keyframes, oldest first, now to be mapped (the input ended); forgotten."""
        return self.deferred.take_all()

    def retract_keyframe(self, index: int) -> None:
        """The mapper refused keyframe ``index``, the newest frame: forget that frame, so the
        next tracked frame is tried as a keyframe instead."""
        if self.last_kf != index or not self.path.frames or self.path.frames[-1][0] != index:
            raise ValueError(f"frame {index} is not the newest keyframe")
        self.path.pop()
        self.stamps.pop(index, None)
        self.last_kf, self.keyframe_sent = self._kf_undo
        self.unmapped.pop()
        self.policy.since_keyframe = self.cfg.mapping.keyframe_every

    def _estimate(self, color, depth, conf, index: int) -> tuple[np.ndarray, TrackingState, float]:
        """(pose, state, residual) of a frame after the first: against the map where it can
        place the frame, else frame to frame (no map yet; live: a map version that could not
        place the last frame, or a camera beyond the keyframes the map holds)."""
        if not self.have_map:
            return self._odometry(depth, index)
        if self.live and (self.map_failed_version == self.tracker.map_version
                          or not self._map_covers(self.tracker.initial_guess(), depth)):
            pose, state, residual = self._odometry(depth, index)
            if state is not TrackingState.LOST:
                return pose, state, residual  # else the map may still find it
        return self._track(color, depth, conf, index)

    def _track(self, color, depth, conf, index: int) -> tuple[np.ndarray, TrackingState, float]:
        prediction = self.tracker.initial_guess()
        try:
            res = self.last_result = self.tracker.track(color, depth, conf)
        except FrameError as exc:
            raise FrameDrop("bad_frame", f"frame {index}: {exc}") from None
        if res.valid_pixels < self.tracker.min_valid_pixels:
            raise FrameDrop("no_valid_depth", f"frame {index}: {res.valid_pixels} valid depth pixels")
        if self.odometry is None:
            if res.ok:
                return res.pose, TrackingState.RELOCALISED if res.relocalised else TrackingState.TRACKING, res.residual
            return res.pose, TrackingState.LOST, res.residual
        # live: the map lags the camera and may be young; the frame-to-frame estimate checks it
        # and stands in where the map cannot place the frame or disagrees with it
        d = sanitize_depth(depth, self.cfg.render.far)
        if res.ok and (self.cfg.live.map_check <= 0 or self.odometry.consistent(d, res.pose)):
            return res.pose, TrackingState.RELOCALISED if res.relocalised else TrackingState.TRACKING, res.residual
        odo = self.odometry.align(d, prediction)
        if res.ok and not (odo.ok and self._disagree(res.pose, odo.pose)):
            return res.pose, TrackingState.RELOCALISED if res.relocalised else TrackingState.TRACKING, res.residual
        self.map_failed_version = self.tracker.map_version
        if odo.ok:
            self.map_disagreements += int(res.ok)
            if res.ok:  # the tracker took its own pose: replace it, keeping the velocity
                self.tracker.correct_last_pose(odo.pose)
            else:
                self.tracker.set_pose(odo.pose)
            return odo.pose, TrackingState.ODOMETRY, odo.residual
        return res.pose, TrackingState.LOST, res.residual

    def _disagree(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether two poses [4,4] differ by more than ``live.map_check`` metres (or that many
        x 1/2 radians); 0 = never."""
        limit = self.cfg.live.map_check
        if limit <= 0:
            return False
        rel = np.linalg.inv(a) @ b
        return bool(np.linalg.norm(rel[:3, 3]) > limit or rotation_angle(rel[:3, :3]) > 0.5 * limit)

    def _map_covers(self, pose: np.ndarray, depth: np.ndarray) -> bool:
        """Whether the map has seen what a camera at ``pose`` [4,4] sees: at least
        ``live.map_coverage`` of the frame's depth [H,W] points on a grid ``coverage_columns``
        across lie in the view of one of the ``coverage_keyframes`` keyframes the map holds
        nearest the camera (:func:`~nis_slam_core.mesh.visible_mask`). A map tracks a
        frame that reaches beyond it by the points it has learned and whatever its SDF says
        elsewhere, and slides; the frame-to-frame odometry has no such blind part."""
        need = self.cfg.live.map_coverage
        if need <= 0:
            return True
        r = self.cfg.render
        step = max(1, self.camera.width // self.coverage_columns)
        d = sanitize_depth(depth[step // 2::step, step // 2::step], r.far)
        vv, uu = np.nonzero(d > 0)
        pts = backproject_pixels(self.camera, uu * step + step // 2, vv * step + step // 2, d[vv, uu])
        mapped = np.array([p for k, p in self.known_keyframes.items() if k not in self.unmapped]).reshape(-1, 4, 4)
        if not len(pts) or not len(mapped):
            return False
        # a long run's map: the nearest keyframes only, so the test's cost stays bounded
        mapped = mapped[np.argsort(np.linalg.norm(mapped[:, :3, 3] - pose[:3, 3], axis=1))[:self.coverage_keyframes]]
        seen = visible_mask(pts @ pose[:3, :3].T + pose[:3, 3], mapped, self.camera, min_depth=r.near,
                            max_depth=r.far)
        return float(seen.mean()) >= need

    def _scale_velocity(self, stamp_ns: int) -> None:
        """Scale the tracker's constant-velocity prior to the time since the last tracked frame
        (frames skipped, dropped or thinned in between make the camera move several frames'
        worth): its velocity is per frame gap of the last tracked pair."""
        t = self.tracker
        if t.prev is None or t.prev2 is None or self._gap is None or self._stamp_prev is None:
            return
        k = (stamp_ns - self._stamp_prev) / self._gap
        if 0.0 < k <= self.max_velocity_gap and abs(k - 1.0) > 0.05:
            delta = t.prev @ np.linalg.inv(t.prev2)  # world-frame motion over the last gap
            t.prev2 = np.linalg.inv(motion_power(delta, k)) @ t.prev
            self._gap = stamp_ns - self._stamp_prev

    def _new_odometry_reference(self, pose: np.ndarray) -> bool:
        """Whether a tracked frame at ``pose`` replaces the odometry's reference frame: once the
        camera moved ``odometry_reference_motion`` (metres, or that many radians x 1/2 of
        rotation) from it. Aligning to a reference kept over several frames drifts less than
        chaining every frame to the one before."""
        ref = self.odometry.reference
        if ref is None:
            return True
        rel = np.linalg.inv(ref.pose) @ pose
        step = self.odometry_reference_motion
        return bool(np.linalg.norm(rel[:3, 3]) >= step or rotation_angle(rel[:3, :3]) >= 0.5 * step)

    def _odometry(self, depth: np.ndarray, index: int) -> tuple[np.ndarray, TrackingState, float]:
        if self.odometry is None:
            raise RuntimeError("tracking needs a map: apply_map() first")
        d = sanitize_depth(depth, self.cfg.render.far)
        if int((d > 0).sum()) < self.tracker.min_valid_pixels:
            raise FrameDrop("no_valid_depth", f"frame {index}: fewer than {self.tracker.min_valid_pixels} valid depth "
                            "pixels")
        res = self.odometry.align(d, self.tracker.initial_guess())
        if res.ok:
            self.tracker.set_pose(res.pose)
            return res.pose, TrackingState.ODOMETRY, res.residual
        return res.pose, TrackingState.LOST, res.residual

    def _join(self) -> None:
        """Attach to the mapper's newest keyframe (this front end restarted mid-run); the
        first frame is tracked from ``join_pose`` (used once) or else from that keyframe."""
        last = max(self.known_keyframes)
        pose = self.known_keyframes[last]
        self.tracker.set_pose(pose if self.join_pose is None else self.join_pose)
        self.join_pose = None
        self.path.set_keyframe(last, pose)
        self.policy.added(pose, -math.inf)
        self.last_kf = last
        self.keyframe_sent = True
        self.next_index = max(self.next_index, last + 2)

    def trajectory(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        """(frame indices, stamps [N] ns, [N,4,4] camera-to-world) with the latest refined
        keyframe poses."""
        ids, poses = self.path.poses()
        return ids, np.array([self.stamps[i] for i in ids], np.int64), poses


def warm_up_tracking(cfg: SlamConfig) -> None:
    """Run a throwaway front end over three frames of a synthetic textured wall (640x480,
    undistorted first). The first front end, undistortion and odometry steps of a process cost
    tens of milliseconds of one-time set-up (lazy imports, first allocations); a live run
    would otherwise pay them on its first camera frames while the camera goes on."""
    camera = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, distortion=(0.05, -0.05, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (camera.height, camera.width, 3), dtype=np.uint8)
    v = np.arange(camera.height, dtype=np.float32)[:, None]
    depth = np.broadcast_to(1.5 + 0.001 * v, (camera.height, camera.width)).astype(np.float32)
    color, depth = Undistorter(camera)(color, depth)
    front = TrackingFrontEnd(cfg, camera.undistorted(), 0)
    for i in range(3):
        front.process(color, depth, i, 0.0)
