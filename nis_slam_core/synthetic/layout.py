"""Procedural room layout: walls, floor, ceiling and furniture built from boxes and cylinders.

World frame: z up, metres, floor at z = 0, room centred on the origin in x and y
(``bounds = [[-Lx/2, -Ly/2, 0], [Lx/2, Ly/2, Lz]]``). Every object is a set of *parts*; a
part has one semantic class, one material and a rigid *texture frame* (object-to-world) in
whose coordinates its texture is laid, so colours are fixed to the surfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh

from nis_slam_core.synthetic.classes import CLASS_IDS
from nis_slam_core.synthetic.textures import TEXTURE_SIZE, MipTexture, make_texture

EMBED = 1e-3
"""Parts resting on the floor or against a wall sink this far (m) into it, so no coplanar
faces fight and no cracks show."""


@dataclass(frozen=True)
class Material:
    """texture: key of ``Scene.textures``; tint: RGB multiplier; period: metres per texture
    tile; offset: tile-coordinate shift (so parts sharing a texture do not look alike)."""

    texture: str
    tint: tuple[float, float, float]
    period: float
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass
class Part:
    """A piece of one object: world-space triangles (vertices (V, 3), faces (F, 3)), its
    class, object instance id, material and texture frame (4, 4) object-to-world."""

    name: str
    class_id: int
    instance_id: int
    vertices: np.ndarray
    faces: np.ndarray
    frame: np.ndarray
    material: Material


@dataclass
class Scene:
    """A generated room. ``instances``: (instance id, class id, name) per object;
    ``lights``: (L, 3) point-light positions; ``interest_points``: (K, 3) points worth
    looking at."""

    room_size: tuple[float, float, float]
    parts: list[Part]
    textures: dict[str, MipTexture]
    lights: np.ndarray
    instances: list[tuple[int, int, str]]
    interest_points: np.ndarray

    @property
    def bounds(self) -> np.ndarray:
        lx, ly, lz = self.room_size
        return np.array([[-lx / 2, -ly / 2, 0.0], [lx / 2, ly / 2, lz]])

    def triangles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All parts as one mesh: vertices (V, 3) float64, faces (F, 3) int64, and the part
        index of every face (F,). Vertices are not shared between parts."""
        verts, faces, owner, base = [], [], [], 0
        for i, p in enumerate(self.parts):
            verts.append(p.vertices)
            faces.append(p.faces + base)
            owner.append(np.full(len(p.faces), i, np.int64))
            base += len(p.vertices)
        return np.concatenate(verts), np.concatenate(faces).astype(np.int64), np.concatenate(owner)

    def part_aabbs(self) -> np.ndarray:
        """(P, 2, 3) world axis-aligned bounds of every part."""
        return np.stack([np.stack([p.vertices.min(0), p.vertices.max(0)]) for p in self.parts])


# ----------------------------------------------------------------------------- primitives


def _box(center, extents) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=extents)
    return np.asarray(m.vertices) + np.asarray(center, float), np.asarray(m.faces)


def _cylinder(bottom_center, radius, height, top_radius=None, sections=24):
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    v = np.asarray(m.vertices, float).copy()
    if top_radius is not None:
        top = v[:, 2] > 0
        v[top, :2] *= top_radius / radius
    v[:, 2] += height / 2
    return v + np.asarray(bottom_center, float), np.asarray(m.faces)


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame(yaw: float, position) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rz(yaw)
    T[:3, 3] = position
    return T


def _footprint(frame: np.ndarray, half_x: float, half_y: float) -> np.ndarray:
    """World AABB (xmin, ymin, xmax, ymax) of a local rectangle [-hx, hx] x [-hy, hy]."""
    corners = np.array([[sx * half_x, sy * half_y, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    w = corners @ frame[:3, :3].T + frame[:3, 3]
    return np.array([w[:, 0].min(), w[:, 1].min(), w[:, 0].max(), w[:, 1].max()])


def _pale(rng) -> tuple[float, float, float]:
    base = rng.uniform(0.82, 1.0)
    return tuple(float(np.clip(base + rng.uniform(-0.08, 0.08), 0, 1)) for _ in range(3))


def _hue(rng, sat: float, val: float) -> tuple[float, float, float]:
    """An RGB tint of random hue with saturation ``sat`` and value ``val``."""
    h = rng.random() * 6.0
    x = 1 - abs(h % 2 - 1)
    rgb = [(1, x, 0), (x, 1, 0), (0, 1, x), (0, x, 1), (x, 0, 1), (1, 0, x)][int(h) % 6]
    return tuple(float(val * (1 - sat + sat * c)) for c in rgb)


# ----------------------------------------------------------------------------- builder


@dataclass
class _WallSlot:
    wall: int
    s0: float
    s1: float
    z0: float
    z1: float


@dataclass
class _Builder:
    rng: np.random.Generator
    size: tuple[float, float, float]
    texture_size: int
    parts: list[Part] = field(default_factory=list)
    textures: dict[str, MipTexture] = field(default_factory=dict)
    instances: list[tuple[int, int, str]] = field(default_factory=list)
    footprints: list[np.ndarray] = field(default_factory=list)
    wall_slots: list[_WallSlot] = field(default_factory=list)
    interest: list[np.ndarray] = field(default_factory=list)
    surfaces: list[tuple[np.ndarray, float, float, float]] = field(default_factory=list)
    lights: list[np.ndarray] = field(default_factory=list)

    # ---- materials
    def texture(self, kind: str, unique: bool = False) -> str:
        """Name of a texture of ``kind``: shared per kind, or a fresh one if ``unique``."""
        name = kind if not unique else f"{kind}_{sum(k.startswith(kind) for k in self.textures)}"
        if name not in self.textures:
            self.textures[name] = make_texture(kind, self.rng, self.texture_size)
        return name

    def material(self, kind: str, tint, period: float, unique: bool = False) -> Material:
        off = tuple(float(x) for x in self.rng.random(2))
        return Material(self.texture(kind, unique), tuple(float(t) for t in tint), period, off)

    # ---- objects
    def add_object(self, cls: str, name: str, frame: np.ndarray, pieces) -> int:
        """Add an object made of ``pieces`` = [(suffix, (verts_local, faces), material,
        class name or None)]; returns its instance id."""
        inst = len(self.instances)
        self.instances.append((inst, CLASS_IDS[cls], name))
        for suffix, (v, f), mat, part_cls in pieces:
            world = v @ frame[:3, :3].T + frame[:3, 3]
            self.parts.append(
                Part(f"{name}/{suffix}", CLASS_IDS[part_cls or cls], inst, world, f, frame, mat)
            )
        return inst

    # ---- placement
    def wall_frame(self, wall: int, s: float, depth_offset: float, z: float = 0.0) -> np.ndarray:
        """Frame with x along ``wall``, y pointing into the room, origin ``depth_offset`` in
        front of the wall at along-wall coordinate ``s``. Walls: 0 y-min, 1 x-max, 2 y-max,
        3 x-min."""
        lx, ly, _ = self.size
        half_perp = (ly, lx, ly, lx)[wall] / 2
        yaw = wall * math.pi / 2
        return _frame(yaw, _rz(yaw) @ np.array([s, -half_perp + depth_offset, z]))

    def wall_length(self, wall: int) -> float:
        return (self.size[0], self.size[1])[wall % 2]

    def fits(self, fp: np.ndarray, margin: float = 0.05) -> bool:
        lx, ly, _ = self.size
        if fp[0] < -lx / 2 or fp[1] < -ly / 2 or fp[2] > lx / 2 or fp[3] > ly / 2:
            return False
        for o in self.footprints:
            if (
                fp[0] < o[2] + margin
                and o[0] < fp[2] + margin
                and fp[1] < o[3] + margin
                and o[1] < fp[3] + margin
            ):
                return False
        return True

    def wall_free(self, slot: _WallSlot, margin: float = 0.1) -> bool:
        return all(
            not (
                o.wall == slot.wall
                and slot.s0 < o.s1 + margin
                and o.s0 < slot.s1 + margin
                and slot.z0 < o.z1
                and o.z0 < slot.z1
            )
            for o in self.wall_slots
        )

    def place_against_wall(self, width: float, depth: float, height: float, tries: int = 60):
        """A free (frame, wall, s) for a floor object of this size backed against a wall."""
        for _ in range(tries):
            wall = int(self.rng.integers(4))
            half = self.wall_length(wall) / 2 - width / 2 - 0.1
            if half <= 0:
                continue
            s = float(self.rng.uniform(-half, half))
            frame = self.wall_frame(wall, s, depth / 2 - EMBED + 0.01)
            fp = _footprint(frame, width / 2, depth / 2)
            slot = _WallSlot(wall, s - width / 2, s + width / 2, 0.0, height)
            if self.fits(fp) and self.wall_free(slot, 0.05):
                self.footprints.append(fp)
                self.wall_slots.append(slot)
                return frame
        return None

    def place_free(self, half_x: float, half_y: float, yaw_range: float, tries: int = 80):
        lx, ly, _ = self.size
        for _ in range(tries):
            yaw = float(self.rng.uniform(-yaw_range, yaw_range))
            pos = [
                self.rng.uniform(-lx / 2 + 0.5, lx / 2 - 0.5),
                self.rng.uniform(-ly / 2 + 0.5, ly / 2 - 0.5),
                0.0,
            ]
            frame = _frame(yaw, pos)
            fp = _footprint(frame, half_x, half_y)
            if self.fits(fp, 0.3):
                self.footprints.append(fp)
                return frame
        return None

    def add_surface(self, frame: np.ndarray, hx: float, hy: float, z: float) -> None:
        """Register a horizontal top (local rectangle at height z) for small objects."""
        self.surfaces.append((frame, hx, hy, z))
        self.interest.append(frame[:3, 3] + np.array([0.0, 0.0, z]))


# ----------------------------------------------------------------------------- furniture


def _room(b: _Builder) -> None:
    lx, ly, lz = b.size
    x0, x1, y0, y1 = -lx / 2, lx / 2, -ly / 2, ly / 2
    ident = np.eye(4)
    wall_kind = "wallpaper" if b.rng.random() < 0.4 else "plaster"
    quads = {  # CCW seen from inside the room (normals point inwards)
        "floor": [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
        "ceiling": [[x0, y0, lz], [x0, y1, lz], [x1, y1, lz], [x1, y0, lz]],
        "wall_0": [[x0, y0, 0], [x0, y0, lz], [x1, y0, lz], [x1, y0, 0]],
        "wall_1": [[x1, y0, 0], [x1, y0, lz], [x1, y1, lz], [x1, y1, 0]],
        "wall_2": [[x1, y1, 0], [x1, y1, lz], [x0, y1, lz], [x0, y1, 0]],
        "wall_3": [[x0, y1, 0], [x0, y1, lz], [x0, y0, lz], [x0, y0, 0]],
    }
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    floor_mat = (
        b.material("planks", _hue(b.rng, 0.25, 0.9), 1.2)
        if b.rng.random() < 0.6
        else b.material("tiles", _pale(b.rng), 1.5)
    )
    ceil_mat = b.material("plaster", (0.97, 0.97, 0.95), 2.5)
    wall_tint = _pale(b.rng)
    for name, q in quads.items():
        if name == "floor":
            cls, mat = "floor", floor_mat
        elif name == "ceiling":
            cls, mat = "ceiling", ceil_mat
        else:
            cls = "wall"
            tint = tuple(float(np.clip(t + b.rng.uniform(-0.04, 0.04), 0, 1)) for t in wall_tint)
            mat = b.material(wall_kind, tint, 2.0)
        b.add_object(cls, name, ident, [("surface", (np.array(q, float), faces), mat, None)])


def _door(b: _Builder) -> None:
    w, h, t = 0.9, 2.05, 0.04
    for _ in range(30):
        wall = int(b.rng.integers(4))
        half = b.wall_length(wall) / 2 - w / 2 - 0.2
        s = float(b.rng.uniform(-half, half))
        slot = _WallSlot(wall, s - w / 2 - 0.08, s + w / 2 + 0.08, 0.0, b.size[2])
        if b.wall_free(slot):
            break
    else:
        return
    frame = b.wall_frame(wall, s, 0.0)
    wood = b.material("wood", _hue(b.rng, 0.3, 0.85), 1.0)
    metal = b.material("metal", (0.8, 0.8, 0.82), 0.3)
    pieces = [
        ("leaf", _box([0, t / 2 - EMBED, (h - EMBED) / 2], [w, t, h + EMBED]), wood, None),
        (
            "frame_l",
            _box(
                [-w / 2 - 0.04, 0.025 - EMBED, (h + 0.08 - EMBED) / 2],
                [0.08, 0.05, h + 0.08 + EMBED],
            ),
            wood,
            None,
        ),
        (
            "frame_r",
            _box(
                [w / 2 + 0.04, 0.025 - EMBED, (h + 0.08 - EMBED) / 2],
                [0.08, 0.05, h + 0.08 + EMBED],
            ),
            wood,
            None,
        ),
        ("frame_t", _box([0, 0.025 - EMBED, h + 0.04], [w, 0.05, 0.08]), wood, None),
        ("handle", _box([w / 2 - 0.1, t + 0.03, 1.0], [0.12, 0.04, 0.03]), metal, None),
    ]
    b.add_object("door", "door_0", frame, pieces)
    b.wall_slots.append(slot)
    b.footprints.append(_footprint(b.wall_frame(wall, s, 0.5), w / 2 + 0.1, 0.5))  # keep clear
    b.interest.append(frame[:3, 3] + frame[:3, :3] @ np.array([0, 0, 1.2]))


def _sofa(b: _Builder, index: int) -> np.ndarray | None:
    W, D = b.rng.uniform(1.7, 2.3), b.rng.uniform(0.85, 0.95)
    frame = b.place_against_wall(W, D, 0.9)
    if frame is None:
        return None
    fabric = b.material("fabric", _hue(b.rng, 0.55, 0.75), 0.6)
    cushion = b.material("fabric", _hue(b.rng, 0.5, 0.85), 0.6)
    arm, base_h, back_d = 0.18, 0.42, 0.2
    pieces = [
        ("base", _box([0, 0, base_h / 2 - EMBED], [W, D, base_h]), fabric, None),
        ("back", _box([0, -D / 2 + back_d / 2, base_h + 0.22], [W, back_d, 0.44]), fabric, None),
        (
            "arm_l",
            _box([-W / 2 + arm / 2, back_d / 2, base_h + 0.1], [arm, D - back_d, 0.2]),
            fabric,
            None,
        ),
        (
            "arm_r",
            _box([W / 2 - arm / 2, back_d / 2, base_h + 0.1], [arm, D - back_d, 0.2]),
            fabric,
            None,
        ),
    ]
    n_c = 2 if W < 2.0 else 3
    cw = (W - 2 * arm) / n_c
    for k in range(n_c):
        x = -W / 2 + arm + cw * (k + 0.5)
        pieces.append(
            (
                f"cushion_{k}",
                _box([x, back_d / 2 + 0.01, base_h + 0.05], [cw - 0.02, D - back_d - 0.04, 0.1]),
                cushion,
                None,
            )
        )
    b.add_object("sofa", f"sofa_{index}", frame, pieces)
    b.interest.append(frame[:3, 3] + np.array([0, 0, 0.6]))
    return frame


def _table(b: _Builder, frame, W, D, H, index: int, round_top: bool = False) -> None:
    wood = b.material("wood", _hue(b.rng, 0.35, b.rng.uniform(0.6, 0.95)), 1.0)
    legs = b.material("metal", _hue(b.rng, 0.1, 0.5), 0.5) if b.rng.random() < 0.5 else wood
    top_t = 0.04
    if round_top:
        r = min(W, D) / 2
        pieces = [
            ("top", _cylinder([0, 0, H - top_t], r, top_t, sections=48), wood, None),
            ("stem", _cylinder([0, 0, 0.03], 0.05, H - top_t - 0.03), legs, None),
            ("foot", _cylinder([0, 0, -EMBED], 0.25, 0.03 + EMBED), legs, None),
        ]
        hx = hy = r * 0.6
    else:
        pieces = [("top", _box([0, 0, H - top_t / 2], [W, D, top_t]), wood, None)]
        for k, (sx, sy) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
            c = [sx * (W / 2 - 0.06), sy * (D / 2 - 0.06), (H - top_t) / 2 - EMBED / 2]
            pieces.append((f"leg_{k}", _box(c, [0.05, 0.05, H - top_t + EMBED]), legs, None))
        hx, hy = W / 2 - 0.1, D / 2 - 0.1
    b.add_object("table", f"table_{index}", frame, pieces)
    b.add_surface(frame, hx, hy, H)


def _chair(b: _Builder, frame: np.ndarray, index: int, mats) -> None:
    seat_mat, leg_mat = mats
    s, h = 0.44, 0.45
    pieces = [("seat", _box([0, 0, h], [s, s, 0.04]), seat_mat, None)]
    for k, (sx, sy) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
        c = [sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), (h - 0.02) / 2 - EMBED / 2]
        pieces.append((f"leg_{k}", _box(c, [0.035, 0.035, h - 0.02 + EMBED]), leg_mat, None))
    pieces.append(("back", _box([0, -s / 2 + 0.02, h + 0.25], [s, 0.035, 0.46]), seat_mat, None))
    b.add_object("chair", f"chair_{index}", frame, pieces)


def _dining_group(b: _Builder, n_chairs: list[int]) -> None:
    W, D, H = b.rng.uniform(1.1, 1.7), b.rng.uniform(0.75, 0.95), b.rng.uniform(0.72, 0.76)
    round_top = b.rng.random() < 0.25
    if round_top:
        W = D = b.rng.uniform(0.9, 1.2)
    frame = b.place_free(W / 2 + 0.05, D / 2 + 0.4, 0.6)
    if frame is None:
        return
    _table(b, frame, W, D, H, sum(1 for i in b.instances if i[1] == CLASS_IDS["table"]), round_top)
    mats = (
        b.material("wood", _hue(b.rng, 0.3, 0.8), 1.0),
        b.material("metal", (0.35, 0.35, 0.38), 0.5),
    )
    per_side = 2 if W >= 1.3 and not round_top else 1
    for side in (-1, 1):
        for k in range(per_side):
            if b.rng.random() < 0.15:
                continue  # an empty place
            x = 0.0 if per_side == 1 else (k - 0.5) * W / 2
            y = side * (D / 2 + 0.12 + b.rng.uniform(0.0, 0.12))
            yaw = (0.0 if side < 0 else math.pi) + b.rng.uniform(-0.25, 0.25)
            local = _frame(yaw, [x, y, 0.0])
            _chair(b, frame @ local, n_chairs[0], mats)
            n_chairs[0] += 1


def _cabinet(b: _Builder, index: int) -> None:
    shelf = b.rng.random() < 0.5
    W, D = b.rng.uniform(0.6, 1.2), b.rng.uniform(0.35, 0.5)
    H = b.rng.uniform(1.4, 2.0) if shelf else b.rng.uniform(0.7, 1.9)
    frame = b.place_against_wall(W, D, H)
    if frame is None:
        return
    body = (
        b.material("wood", _hue(b.rng, 0.3, b.rng.uniform(0.55, 0.95)), 1.0)
        if b.rng.random() < 0.6
        else b.material("plaster", _hue(b.rng, 0.25, 0.9), 1.0)
    )
    name = f"cabinet_{index}"
    t = 0.02
    if shelf:
        n_sh = int(b.rng.integers(3, 6))
        pieces = [
            ("side_l", _box([-W / 2 + t / 2, 0, H / 2 - EMBED / 2], [t, D, H + EMBED]), body, None),
            ("side_r", _box([W / 2 - t / 2, 0, H / 2 - EMBED / 2], [t, D, H + EMBED]), body, None),
            (
                "back",
                _box([0, -D / 2 + t / 2, H / 2 - EMBED / 2], [W - 2 * t, t, H + EMBED]),
                body,
                None,
            ),
            ("top", _box([0, t / 2, H - t / 2], [W - 2 * t, D - t, t]), body, None),
        ]
        levels = np.linspace(0.0, H - t, n_sh + 1)[:-1]
        books = b.material("books", (1.0, 1.0, 1.0), 0.6, unique=True)
        for k, z in enumerate(levels):
            pieces.append(
                (
                    f"shelf_{k}",
                    _box(
                        [0, t / 2, z + t / 2 - (EMBED if k == 0 else 0)],
                        [W - 2 * t, D - t, t + (EMBED if k == 0 else 0)],
                    ),
                    body,
                    None,
                )
            )
            gap = (levels[1] - levels[0]) if n_sh > 1 else H
            # a row of books on the shelf, with gaps
            x = -W / 2 + t + 0.01
            while x < W / 2 - t - 0.05:
                bw = float(b.rng.uniform(0.02, 0.06))
                if b.rng.random() < 0.8 and x + bw < W / 2 - t:
                    bh = float(b.rng.uniform(0.5, 0.85) * (gap - t))
                    bd = float(b.rng.uniform(0.6, 0.9) * (D - t))
                    pieces.append(
                        (
                            f"book_{k}_{len(pieces)}",
                            _box([x + bw / 2, -D / 2 + t + bd / 2, z + t + bh / 2], [bw, bd, bh]),
                            books,
                            "box",
                        )
                    )
                x += bw + (0.0 if b.rng.random() < 0.85 else float(b.rng.uniform(0.05, 0.2)))
    else:
        metal = b.material("metal", (0.75, 0.75, 0.78), 0.3)
        pieces = [("body", _box([0, 0, H / 2 - EMBED / 2], [W, D, H + EMBED]), body, None)]
        n_doors = 2 if W > 0.8 else 1
        dw = W / n_doors
        for k in range(n_doors):
            x = -W / 2 + dw * (k + 0.5)
            pieces.append(
                (
                    f"door_{k}",
                    _box([x, D / 2 + 0.005, H / 2 + 0.02], [dw - 0.02, 0.012, H - 0.08]),
                    body,
                    None,
                )
            )
            hx = x + (dw / 2 - 0.06) * (1 if k == 0 and n_doors == 2 else -1)
            pieces.append(
                (f"handle_{k}", _box([hx, D / 2 + 0.025, H * 0.6], [0.02, 0.02, 0.15]), metal, None)
            )
    b.add_object("cabinet", name, frame, pieces)
    b.add_surface(frame, W / 2 - 0.08, D / 2 - 0.08, H)
    b.interest.append(frame[:3, 3] + np.array([0, 0, H / 2]))


def _floor_lamp(b: _Builder, index: int) -> None:
    frame = b.place_free(0.25, 0.25, math.pi)
    if frame is None:
        return
    metal = b.material("metal", _hue(b.rng, 0.15, 0.6), 0.4)
    shade = b.material("fabric", _hue(b.rng, 0.25, 0.95), 0.4)
    pole_h = b.rng.uniform(1.2, 1.5)
    pieces = [
        ("base", _cylinder([0, 0, -EMBED], 0.16, 0.03 + EMBED), metal, None),
        ("pole", _cylinder([0, 0, 0.03], 0.012, pole_h, sections=12), metal, None),
        (
            "shade",
            _cylinder([0, 0, 0.03 + pole_h - 0.1], 0.22, 0.3, top_radius=0.14, sections=32),
            shade,
            None,
        ),
    ]
    b.add_object("lamp", f"lamp_{index}", frame, pieces)
    b.interest.append(frame[:3, 3] + np.array([0, 0, pole_h]))


def _ceiling_lamp(b: _Builder, index: int, xy) -> None:
    lz = b.size[2]
    frame = _frame(0.0, [xy[0], xy[1], lz])
    mat = b.material("metal", (0.95, 0.95, 0.9), 0.4)
    pieces = [("disc", _cylinder([0, 0, -0.06], 0.25, 0.06 + EMBED, sections=32), mat, None)]
    b.add_object("lamp", f"lamp_{index}", frame, pieces)
    b.lights.append(np.array([xy[0], xy[1], lz - 0.3]))


def _boxes_on_floor(b: _Builder, count: int, index: list[int]) -> None:
    cardboard = b.material("cardboard", _hue(b.rng, 0.3, 0.85), 0.6)
    for _ in range(count):
        w, d, h = b.rng.uniform(0.25, 0.6, 3)
        frame = (
            b.place_against_wall(w, d, h)
            if b.rng.random() < 0.6
            else b.place_free(w / 2, d / 2, math.pi)
        )
        if frame is None:
            continue
        mat = Material(
            cardboard.texture, _hue(b.rng, 0.3, 0.85), 0.6, tuple(float(x) for x in b.rng.random(2))
        )
        pieces = [("box", _box([0, 0, h / 2 - EMBED / 2], [w, d, h + EMBED]), mat, None)]
        if b.rng.random() < 0.4:  # a smaller box stacked on top
            w2, d2, h2 = (
                w * b.rng.uniform(0.5, 0.9),
                d * b.rng.uniform(0.5, 0.9),
                b.rng.uniform(0.1, 0.3),
            )
            pieces.append(
                ("top_box", _box([0, 0, h + h2 / 2 - EMBED / 2], [w2, d2, h2 + EMBED]), mat, None)
            )
        b.add_object("box", f"box_{index[0]}", frame, pieces)
        b.interest.append(frame[:3, 3] + np.array([0, 0, h]))
        index[0] += 1


def _objects_on_surfaces(b: _Builder, index: list[int]) -> None:
    for frame, hx, hy, z in list(b.surfaces):
        if hx < 0.1 or hy < 0.1:
            continue
        placed: list[np.ndarray] = []
        for _ in range(int(b.rng.integers(1, 4))):
            w, d = b.rng.uniform(0.06, 0.3, 2)
            h = b.rng.uniform(0.04, 0.3)
            for _try in range(15):
                x = b.rng.uniform(-hx + w / 2, hx - w / 2) if hx > w / 2 else 0.0
                y = b.rng.uniform(-hy + d / 2, hy - d / 2) if hy > d / 2 else 0.0
                r = np.array([x - w / 2, y - d / 2, x + w / 2, y + d / 2])
                if all(
                    r[0] > o[2] + 0.03
                    or o[0] > r[2] + 0.03
                    or r[1] > o[3] + 0.03
                    or o[1] > r[3] + 0.03
                    for o in placed
                ):
                    break
            else:
                continue
            placed.append(r)
            local = _frame(b.rng.uniform(-0.4, 0.4), [x, y, z])
            kind = "cardboard" if b.rng.random() < 0.6 else "painting"
            mat = b.material(kind, _hue(b.rng, 0.4, 0.9) if kind == "cardboard" else (1, 1, 1), 0.4)
            if b.rng.random() < 0.3:
                piece = _cylinder([0, 0, -EMBED], min(w, d) / 2, h + EMBED)
            else:
                piece = _box([0, 0, h / 2 - EMBED / 2], [w, d, h + EMBED])
            world = frame @ local
            b.add_object("box", f"box_{index[0]}", world, [("object", piece, mat, None)])
            b.interest.append(world[:3, 3] + np.array([0, 0, h / 2]))
            index[0] += 1


def _pictures(b: _Builder, count: int) -> None:
    n = 0
    for _ in range(count * 10):
        if n == count:
            break
        W, H = b.rng.uniform(0.4, 1.2), b.rng.uniform(0.3, 0.9)
        wall = int(b.rng.integers(4))
        half = b.wall_length(wall) / 2 - W / 2 - 0.2
        if half <= 0:
            continue
        z0 = b.rng.uniform(1.0, min(1.9, b.size[2] - H - 0.2))
        s = float(b.rng.uniform(-half, half))
        slot = _WallSlot(wall, s - W / 2, s + W / 2, z0 - 0.05, z0 + H + 0.05)
        if not b.wall_free(slot):
            continue
        frame = b.wall_frame(wall, s, 0.0, z0)
        canvas = b.material("painting", (1, 1, 1), max(W, H), unique=True)
        wood = b.material("wood", _hue(b.rng, 0.3, b.rng.uniform(0.3, 0.95)), 0.5)
        fw, ft = 0.04, 0.035
        pieces = [
            ("canvas", _box([0, 0.01 - EMBED, H / 2], [W, 0.02, H]), canvas, None),
            ("frame_b", _box([0, ft / 2 - EMBED, -fw / 2], [W + 2 * fw, ft, fw]), wood, None),
            ("frame_t", _box([0, ft / 2 - EMBED, H + fw / 2], [W + 2 * fw, ft, fw]), wood, None),
            ("frame_l", _box([-W / 2 - fw / 2, ft / 2 - EMBED, H / 2], [fw, ft, H]), wood, None),
            ("frame_r", _box([W / 2 + fw / 2, ft / 2 - EMBED, H / 2], [fw, ft, H]), wood, None),
        ]
        b.add_object("picture", f"picture_{n}", frame, pieces)
        b.wall_slots.append(slot)
        b.interest.append(frame[:3, 3] + frame[:3, :3] @ np.array([0, 0, H / 2]))
        n += 1


def build_scene(
    rng: np.random.Generator,
    room_size: tuple[float, float, float] = (7.0, 6.0, 3.0),
    texture_size: int = TEXTURE_SIZE,
) -> Scene:
    """Lay out a furnished room of ``room_size`` (x, y, z) metres from ``rng``."""
    lx, ly, lz = (float(x) for x in room_size)
    if lx < 3.0 or ly < 3.0 or lz < 2.4:
        raise ValueError(f"room_size must be at least 3 x 3 x 2.4 m, got {room_size}")
    b = _Builder(rng, (lx, ly, lz), texture_size)
    _room(b)
    _door(b)
    area = lx * ly
    n_sofa = 1 if area < 30 else 2
    sofa_frames = [f for f in (_sofa(b, i) for i in range(n_sofa)) if f is not None]
    for f in sofa_frames:  # a coffee table in front of each sofa
        W, D, H = b.rng.uniform(0.8, 1.2), b.rng.uniform(0.45, 0.6), b.rng.uniform(0.38, 0.45)
        local = _frame(0.0, [0.0, 0.45 + D / 2 + 0.45, 0.0])
        frame = f @ local
        fp = _footprint(frame, W / 2, D / 2)
        if b.fits(fp, 0.1):
            b.footprints.append(fp)
            _table(b, frame, W, D, H, len([i for i in b.instances if i[1] == CLASS_IDS["table"]]))
    n_chairs = [0]
    for _ in range(1 if area < 30 else 2):
        _dining_group(b, n_chairs)
    for i in range(int(rng.integers(2, 4))):
        _cabinet(b, i)
    for i in range(int(rng.integers(1, 3))):
        _floor_lamp(b, i)
    n_lamps = sum(1 for i in b.instances if i[1] == CLASS_IDS["lamp"])
    lamp_xy = [(-lx / 4, 0.0), (lx / 4, 0.0)] if lx >= ly else [(0.0, -ly / 4), (0.0, ly / 4)]
    for k, xy in enumerate(lamp_xy):
        _ceiling_lamp(b, n_lamps + k, xy)
    box_index = [0]
    _boxes_on_floor(b, int(rng.integers(2, 5)), box_index)
    _objects_on_surfaces(b, box_index)
    _pictures(b, int(rng.integers(3, 6)))
    return Scene(
        room_size=(lx, ly, lz),
        parts=b.parts,
        textures=b.textures,
        lights=np.array(b.lights),
        instances=b.instances,
        interest_points=np.array(b.interest),
    )
