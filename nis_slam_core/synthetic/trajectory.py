"""Smooth handheld-like camera trajectories inside a synthetic room.

Positions follow a cubic spline through random waypoints in the free space (away from walls
and tall furniture, 1.1-1.7 m high); the camera looks at a second spline through points of
interest (furniture tops, pictures, the door): the viewing direction is a spline through the
directions towards them, so views stay on content. Time along the path
is set so that the speed follows a slowly varying target in ``speed_range`` (m/s) and the
turn rate stays near ``max_turn_rate`` (rad/s); small smooth jitter (a few mm, a few tenths of
a degree, 0.5-4 Hz) makes it look hand-held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from nis_slam_core.geometry import look_at_pose, make_pose, rotation_angle, so3_exp
from nis_slam_core.synthetic.layout import Scene

CLEARANCE = 0.45
"""Minimum distance (m) from the camera centre to any object part or wall."""


@dataclass(frozen=True)
class TrajectoryParams:
    """speed_range: m/s; max_turn_rate: rad/s; height_range: camera height (m);
    jitter_pos: position jitter amplitude (m); jitter_rot: rotation jitter amplitude (rad)."""

    speed_range: tuple[float, float] = (0.35, 0.65)
    max_turn_rate: float = math.radians(35.0)
    height_range: tuple[float, float] = (1.1, 1.7)
    jitter_pos: float = 0.002
    jitter_rot: float = math.radians(0.25)


def clearance(points: np.ndarray, scene: Scene, aabbs: np.ndarray | None = None) -> np.ndarray:
    """Distance (M,) from ``points`` (M, 3) to the nearest part bounding box, floor,
    ceiling or wall."""
    if aabbs is None:
        aabbs = scene.part_aabbs()
    # the room shell parts span the whole room: measure them as planes instead
    lo, hi = scene.bounds
    shell = np.all(np.isclose(aabbs[:, 0], lo) | np.isclose(aabbs[:, 1], hi), axis=1) & np.any(
        np.isclose(aabbs[:, 1] - aabbs[:, 0], 0.0), axis=1
    )
    boxes = aabbs[~shell]
    d_room = np.min(np.concatenate([points - lo, hi - points], axis=1), axis=1)
    out = d_room
    for start in range(0, len(points), 2048):
        p = points[start : start + 2048, None, :]
        gap = np.maximum(np.maximum(boxes[None, :, 0] - p, p - boxes[None, :, 1]), 0.0)
        d = np.sqrt((gap * gap).sum(-1)).min(axis=1)
        out[start : start + 2048] = np.minimum(out[start : start + 2048], d)
    return out


def _smooth_noise(
    rng: np.random.Generator, t: np.ndarray, dims: int, freqs=(0.5, 4.0)
) -> np.ndarray:
    """Sum of sinusoids with random frequencies/phases, (len(t), dims), unit-ish amplitude."""
    out = np.zeros((len(t), dims))
    for _ in range(4):
        f = rng.uniform(*freqs, dims)
        ph = rng.uniform(0, 2 * np.pi, dims)
        out += np.sin(2 * np.pi * f * t[:, None] + ph) / 2.0
    return out


def _waypoints(rng, scene: Scene, params: TrajectoryParams, count: int, aabbs) -> np.ndarray:
    lo, hi = scene.bounds
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < count:
        tries += 1
        if tries > 20000:
            raise RuntimeError("could not find free space for the camera path in this room")
        if pts and rng.random() < 0.9:
            step = rng.uniform(0.8, 2.0)
            ang = rng.uniform(0, 2 * np.pi)
            p = pts[-1] + np.array([step * np.cos(ang), step * np.sin(ang), 0.0])
            p[2] = rng.uniform(*params.height_range)
        else:
            p = np.array(
                [
                    rng.uniform(lo[0], hi[0]),
                    rng.uniform(lo[1], hi[1]),
                    rng.uniform(*params.height_range),
                ]
            )
        if clearance(p[None], scene, aabbs)[0] < CLEARANCE + 0.15:
            continue
        if pts:  # the straight segment must be free as well
            seg = pts[-1] + np.linspace(0, 1, 12)[:, None] * (p - pts[-1])
            if clearance(seg, scene, aabbs).min() < CLEARANCE + 0.05:
                continue
        pts.append(p)
    return np.array(pts)


def _view_directions(rng, scene: Scene, waypoints: np.ndarray) -> np.ndarray:
    """A unit viewing direction per waypoint, towards a point of interest 1.2-4.5 m away,
    pitched at most ~50 degrees (preferably down) and turned at most ~100 degrees from the
    previous one."""
    poi = scene.interest_points
    out: list[np.ndarray] = []
    for w in waypoints:
        v = poi - w
        d = np.linalg.norm(v, axis=1)
        u = v / d[:, None]
        ok = (d > 1.2) & (d < 4.5) & (np.abs(u[:, 2]) < 0.75)
        if out:
            ok &= u @ out[-1] > math.cos(math.radians(100))
        if (ok & (u[:, 2] < -0.1)).any():  # prefer looking down at things, as people do
            ok &= u[:, 2] < -0.1
        if ok.any():
            cand = u[ok]
            out.append(cand[rng.integers(len(cand))])
        else:  # nothing suitable: keep looking roughly the same way, levelled
            prev = out[-1] if out else np.array([1.0, 0.0, 0.0])
            flat = np.array([prev[0], prev[1], 0.3 * prev[2]])
            out.append(flat / np.linalg.norm(flat))
    return np.array(out)


def _fit_free_spline(scene: Scene, wp: np.ndarray, tg: np.ndarray, aabbs, max_fixes: int = 30):
    """Natural cubic splines (chord-length knots) through waypoints ``wp`` and viewing
    directions ``tg``.
    Where the position spline overshoots into an obstacle, the midpoint of that (free)
    straight segment is added as a waypoint, pulling the curve back. Returns (arc samples,
    positions, position spline, target spline) or None."""
    for _ in range(max_fixes):
        knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
        pos_spline = CubicSpline(knots, wp, bc_type="natural")
        s = np.linspace(0.0, knots[-1], max(200, int(knots[-1] * 100)))
        pos = pos_spline(s)
        bad = clearance(pos, scene, aabbs) < CLEARANCE
        if not bad.any():
            return s, pos, pos_spline, CubicSpline(knots, tg, bc_type="natural")
        seg = min(int(np.searchsorted(knots, s[np.argmax(bad)])) - 1, len(wp) - 2)
        seg = max(seg, 0)
        wp = np.insert(wp, seg + 1, (wp[seg] + wp[seg + 1]) / 2, axis=0)
        tg = np.insert(tg, seg + 1, (tg[seg] + tg[seg + 1]) / 2, axis=0)
    return None


def make_trajectory(
    rng: np.random.Generator,
    scene: Scene,
    n_frames: int,
    fps: float = 30.0,
    params: TrajectoryParams = TrajectoryParams(),
) -> np.ndarray:
    """Camera-to-world poses (n_frames, 4, 4) at ``fps`` (OpenCV camera axes)."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    aabbs = scene.part_aabbs()
    duration = (n_frames - 1) / fps
    count = max(4, int(math.ceil(duration * np.mean(params.speed_range) / 1.0)) + 3)
    for _attempt in range(40):
        wp = _waypoints(rng, scene, params, count, aabbs)
        tg = _view_directions(rng, scene, wp)
        fitted = _fit_free_spline(scene, wp, tg, aabbs)
        if fitted is None:
            continue
        s, pos, pos_spline, tgt_spline = fitted
        look = tgt_spline(s)
        look /= np.linalg.norm(look, axis=1, keepdims=True)
        if np.any(np.abs(look[:, 2]) > 0.9):
            continue  # too close to vertical for a stable up vector
        poses = look_at_pose(pos, pos + look)
        # slowness (s per unit arc): the slower of the speed and turn-rate limits, smoothed
        ds = np.diff(s)
        dl = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        dth = rotation_angle(np.swapaxes(poses[:-1, :3, :3], 1, 2) @ poses[1:, :3, :3])
        phase = rng.uniform(0, 2 * np.pi)
        wave = 0.5 + 0.5 * np.sin(2 * np.pi * s[:-1] / rng.uniform(3.0, 6.0) + phase)
        speed = params.speed_range[0] + (params.speed_range[1] - params.speed_range[0]) * wave
        slowness = np.maximum(dl / speed, dth / params.max_turn_rate) / ds
        width = max(1.0, 0.3 / ds.mean())  # smooth over ~0.3 m of path, keeping the peaks
        slowness = maximum_filter1d(slowness, size=int(4 * width) + 1, mode="nearest")
        slowness = gaussian_filter1d(slowness, sigma=width, mode="nearest")
        t_of_s = np.concatenate([[0.0], np.cumsum(slowness * ds)])
        if t_of_s[-1] < duration:
            count = int(count * 1.5) + 1  # path too short for the frames: more waypoints
            continue
        break
    else:
        raise RuntimeError("could not plan a collision-free camera path in this room")
    t_frames = np.arange(n_frames) / fps
    s_frames = np.interp(t_frames, t_of_s, s)
    pos = pos_spline(s_frames)
    look = tgt_spline(s_frames)
    # hand-held jitter: smooth small wobble of position and orientation
    pos = pos + params.jitter_pos * _smooth_noise(rng, t_frames, 3)
    poses = look_at_pose(pos, pos + look)
    rot_jitter = params.jitter_rot * _smooth_noise(rng, t_frames, 3, (0.3, 3.0))
    R = poses[:, :3, :3] @ so3_exp(rot_jitter)
    return make_pose(R, pos)
