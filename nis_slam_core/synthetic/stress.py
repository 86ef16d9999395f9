"""Scenes where geometry says little: the tracker's stress tests (``generate_scene(stress=...)``).

Each is an empty shell of planes with world-fixed textures and ceiling point lights, and a
scripted hand-held camera path (smooth sway plus the generator's small jitter):

- ``wall``: a 6 x 5 x 3 m room; the camera stands 1.6-2.0 m in front of one wallpapered wall,
  looking at it, and slides along it (up to 0.8 m either way): only that plane is in view (three pose directions free
  for geometry: two slides, the turn about its normal).
- ``wall_floor``: the same room; the camera, pitched down about 35 degrees, sweeps along the
  wall looking at its foot: a wall above a floor (one direction free: along their corner).
- ``corridor``: a 16 x 2 x 2.6 m corridor with open ends (nothing beyond them: no depth), the
  camera walks along its axis looking ahead: walls, floor and ceiling are all parallel to the
  walk (one direction free: the walk itself). Wallpaper walls, tiled floor.
- ``corridor_plain``: the same corridor, lights and path with uniformly coloured surfaces:
  nothing but smooth shading says where along the axis the camera is.
"""

from __future__ import annotations

import math

import numpy as np

from nis_slam_core.geometry import look_at_pose, make_pose, so3_exp
from nis_slam_core.synthetic.layout import Material, Scene, _Builder
from nis_slam_core.synthetic.textures import MipTexture
from nis_slam_core.synthetic.trajectory import TrajectoryParams, _smooth_noise

STRESS_SCENES = ("wall", "wall_floor", "corridor", "corridor_plain")
ROOM = (6.0, 5.0, 3.0)
CORRIDOR = (16.0, 2.0, 2.6)


def _shell(b: _Builder, walls: dict[str, Material], floor: Material, ceiling: Material, ends: bool) -> None:
    """Floor, ceiling and walls (0 y-min, 1 x-max, 2 y-max, 3 x-min; 1 and 3 only with
    ``ends``) of the box b.size, normals pointing in. ``walls`` maps "wall_k" to a material."""
    lx, ly, lz = b.size
    x0, x1, y0, y1 = -lx / 2, lx / 2, -ly / 2, ly / 2
    quads = {
        "floor": [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
        "ceiling": [[x0, y0, lz], [x0, y1, lz], [x1, y1, lz], [x1, y0, lz]],
        "wall_0": [[x0, y0, 0], [x0, y0, lz], [x1, y0, lz], [x1, y0, 0]],
        "wall_1": [[x1, y0, 0], [x1, y0, lz], [x1, y1, lz], [x1, y1, 0]],
        "wall_2": [[x1, y1, 0], [x1, y1, lz], [x0, y1, lz], [x0, y1, 0]],
        "wall_3": [[x0, y1, 0], [x0, y1, lz], [x0, y0, lz], [x0, y0, 0]],
    }
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    for name, q in quads.items():
        if name in ("wall_1", "wall_3") and not ends:
            continue
        cls = name if name in ("floor", "ceiling") else "wall"
        mat = floor if name == "floor" else ceiling if name == "ceiling" else walls[name]
        b.add_object(cls, name, np.eye(4), [("surface", (np.array(q, float), faces), mat, None)])


def build_stress_scene(kind: str, rng: np.random.Generator, texture_size: int) -> Scene:
    """The shell of stress scene ``kind`` (one of :data:`STRESS_SCENES`)."""
    if kind not in STRESS_SCENES:
        raise ValueError(f"unknown stress scene {kind!r}; choose from {STRESS_SCENES}")
    corridor = kind.startswith("corridor")
    b = _Builder(rng, CORRIDOR if corridor else ROOM, texture_size)
    if kind == "corridor_plain":
        b.textures["flat"] = MipTexture.from_image("flat", np.full((texture_size, texture_size, 3), 0.85, np.float32))
        flat = Material("flat", (0.95, 0.93, 0.88), 2.0)
        walls = {f"wall_{i}": flat for i in range(4)}
        floor = ceiling = flat
    else:
        walls = {f"wall_{i}": b.material("wallpaper", (0.95, 0.92, 0.85), 1.5) for i in range(4)}
        floor = b.material("tiles", (0.9, 0.88, 0.85), 1.5) if corridor else b.material("planks", (0.9, 0.8, 0.65), 1.2)
        ceiling = b.material("plaster", (0.97, 0.97, 0.95), 2.5)
    _shell(b, walls, floor, ceiling, ends=not corridor)
    lx, _, lz = b.size
    xs = np.arange(-lx / 2 + 1.5, lx / 2 - 1.0, 3.0) if corridor else np.array([-1.5, 1.5])
    lights = [np.array([x, 0.0, lz - 0.2]) for x in xs]
    return Scene(room_size=b.size, parts=b.parts, textures=b.textures, lights=np.array(lights),
                 instances=b.instances, interest_points=np.zeros((0, 3)))


def stress_trajectory(kind: str, rng: np.random.Generator, n_frames: int, fps: float,
                      params: TrajectoryParams = TrajectoryParams()) -> np.ndarray:
    """Camera-to-world poses (n_frames, 4, 4) (OpenCV axes) of stress scene ``kind``: a smooth
    scripted path with random phases and the hand-held jitter of ``params``."""
    t = np.arange(n_frames) / fps
    sway = _smooth_noise(rng, t, 3, (0.1, 0.4))  # slow, unit-ish
    if kind.startswith("corridor"):
        lx = CORRIDOR[0]
        speed = rng.uniform(0.45, 0.6)
        x = -lx / 2 + 3.0 + speed * t  # the walk, from 3 m inside the first open end
        pos = np.stack([x, 0.15 * sway[:, 0], 1.5 + 0.05 * sway[:, 1]], axis=1)
        yaw = math.radians(6.0) * sway[:, 2]
        look = np.stack([np.cos(yaw), np.sin(yaw), np.full_like(yaw, -0.08)], axis=1)
    else:
        ly = ROOM[1]
        floor = kind == "wall_floor"
        phase = rng.uniform(0, 2 * np.pi)
        x = 0.8 * np.sin(2 * np.pi * t / rng.uniform(7.0, 9.0) + phase)  # slide along the wall, <= 0.72 m/s
        dist = 1.8 + 0.2 * sway[:, 0] if not floor else 2.0 + 0.2 * sway[:, 0]
        pos = np.stack([x, -ly / 2 + dist, (1.2 if floor else 1.5) + 0.05 * sway[:, 1]], axis=1)
        yaw = math.radians(10.0) * sway[:, 2]
        pitch = math.radians(-35.0 if floor else 0.0) + math.radians(3.0) * sway[:, 1]
        look = np.stack([np.sin(yaw) * np.cos(pitch), -np.cos(yaw) * np.cos(pitch), np.sin(pitch)], axis=1)
    pos = pos + params.jitter_pos * _smooth_noise(rng, t, 3)
    poses = look_at_pose(pos, pos + look)
    rot = poses[:, :3, :3] @ so3_exp(params.jitter_rot * _smooth_noise(rng, t, 3, (0.3, 3.0)))
    return make_pose(rot, pos)
