"""``generate_scene``: write a complete synthetic RGB-D sequence with exact ground truth.

See :mod:`nis_slam_core.synthetic` for the folder layout and conventions.
"""

from __future__ import annotations

import importlib.metadata
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from trimesh import remesh

from nis_slam_core.datasets.synthetic import (
    DEPTH_PATTERN,
    LABEL_PATTERN,
    MESH_FILE,
    POSES_FILE,
    RGB_PATTERN,
    SCENE_FILE,
    SCENE_FORMAT,
    SCENE_FORMAT_VERSION,
    VOID_LABEL,
)
from nis_slam_core.geometry import Intrinsics, pose_to_tum, rotation_angle
from nis_slam_core.mesh import SemanticMesh, write_ply
from nis_slam_core.synthetic.classes import CLASSES
from nis_slam_core.synthetic.layout import Scene, build_scene
from nis_slam_core.synthetic.render import Renderer
from nis_slam_core.synthetic.stress import build_stress_scene, stress_trajectory
from nis_slam_core.synthetic.textures import TEXTURE_SIZE
from nis_slam_core.synthetic.trajectory import TrajectoryParams, make_trajectory

DEFAULT_DEPTH_SCALE = 5000.0
"""uint16 depth units per metre: 0.2 mm steps, 13.1 m range (a 7 x 6 x 3 m room's diagonal is
9.7 m)."""


@dataclass
class GeneratedScene:
    """What :func:`generate_scene` wrote: folder, frame count, intrinsics, trajectory
    statistics and the seconds each stage took (``timings``)."""

    path: Path
    n_frames: int
    intrinsics: Intrinsics
    depth_scale: float
    trajectory_length_m: float
    mean_speed: float
    mean_turn_rate_deg: float
    max_turn_rate_deg: float
    mesh_faces: int
    timings: dict[str, float] = field(default_factory=dict)


def kinect_depth_noise(
    depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Kinect-like corruption of exact depth (H, W) metres: axial Gaussian noise with
    sigma(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2 (Nguyen et al. 2012), dropouts where the
    surface is seen at grazing angles (|cos| < 0.1) and 1 % random dropouts. 0 stays 0."""
    z = depth.copy()
    valid = z > 0
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    z[valid] += rng.standard_normal(int(valid.sum())) * sigma[valid]
    drop = (cos_incidence < 0.1) | (rng.random(z.shape) < 0.01)
    z[drop | ~valid | (z <= 0)] = 0.0
    return z


def depth_to_uint16(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres (H, W) -> uint16 raw depth (rounded); out of range or non-positive -> 0."""
    raw = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0) * depth_scale)
    raw[(raw <= 0) | (raw > 65535)] = 0
    return raw.astype(np.uint16)


def _class_palette() -> np.ndarray:
    pal = np.zeros((256, 3), np.uint8)
    for c in CLASSES:
        pal[c.id] = c.color
    return pal


def label_image_rgb(labels: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (H, W, 3) uint8 RGB class colours (void = black)."""
    return _class_palette()[labels]


def depth_image_rgb(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB turbo colour map (invalid = black)."""
    valid = depth > 0
    top = max_depth or (float(depth[valid].max()) if valid.any() else 1.0)
    scaled = np.clip(depth / top * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[..., ::-1]
    rgb[~valid] = 0
    return rgb


def _write_png(path: Path, image: np.ndarray) -> None:
    if image.ndim == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def write_preview(path: Path, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """A picture of (rgb, depth metres, labels) rows side by side, plus a class legend."""
    rows = [
        np.concatenate([rgb, depth_image_rgb(d), label_image_rgb(lab)], axis=1)
        for rgb, d, lab in frames
    ]
    img = np.concatenate(rows, axis=0)
    w = img.shape[1]
    per_row = 6
    cell_w = w // per_row
    legend = np.full((24 * math.ceil(len(CLASSES) / per_row), w, 3), 255, np.uint8)
    for k, c in enumerate(CLASSES):
        x, y = (k % per_row) * cell_w, (k // per_row) * 24
        legend[y + 4 : y + 20, x + 4 : x + 20] = c.color
        cv2.putText(
            legend,
            f"{c.id} {c.name}",
            (x + 26, y + 17),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    _write_png(path, np.concatenate([img, legend], axis=0))


def export_gt_mesh(renderer: Renderer, scene: Scene, path: Path, max_edge: float) -> int:
    """Write the ground-truth mesh (triangles subdivided to edges <= ``max_edge`` m, vertex
    colours from the same textures and shading, vertex class ids) as PLY; returns the face
    count. Vertices are never shared between parts, so each face's class is its vertices'."""
    verts, faces, _ = scene.triangles()
    v2, f2, src = remesh.subdivide_to_size(verts, faces, max_edge, max_iter=16, return_index=True)
    vertex_face = np.empty(len(v2), np.int64)
    vertex_face[f2.ravel()] = np.repeat(src, 3)  # any one original face touching the vertex
    normals = renderer.face_normal[vertex_face]
    colors = renderer.surface_color(v2, vertex_face, normals, np.full(len(v2), max_edge))
    mesh = SemanticMesh(
        v2,
        f2,
        colors=(colors * 255 + 0.5).astype(np.uint8),
        labels=renderer.face_class[vertex_face],
        class_names=tuple(c.name for c in CLASSES),
        class_colors=np.array([c.color for c in CLASSES], np.uint8),
    )
    write_ply(path, mesh)
    return mesh.num_faces


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("numpy", "scipy", "opencv-python-headless", "trimesh", "embreex"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _prepare_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} is not empty (pass overwrite=True to replace a scene)")
        if not (out / SCENE_FILE).is_file():
            raise FileExistsError(f"{out} is not empty and holds no {SCENE_FILE}: not replacing it")
        shutil.rmtree(out)
    for sub in ("rgb", "depth", "labels"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def generate_scene(
    out_dir,
    seed: int = 0,
    n_frames: int = 300,
    width: int = 640,
    height: int = 480,
    room_size: tuple[float, float, float] = (7.0, 6.0, 3.0),
    *,
    fps: float = 30.0,
    focal: float | None = None,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    depth_noise: bool = False,
    mesh_max_edge: float = 0.1,
    texture_size: int = TEXTURE_SIZE,
    trajectory: TrajectoryParams = TrajectoryParams(),
    overwrite: bool = False,
    progress: bool = False,
    stress: str | None = None,
) -> GeneratedScene:
    """Generate a furnished room and render a hand-held RGB-D sequence of it into ``out_dir``.

    Everything is a deterministic function of the arguments (same seed, same bytes, with the
    same library versions). ``focal`` defaults to a Kinect-like 525 px at 640 wide
    (fx = fy, principal point at the image centre). ``depth_noise`` corrupts the written
    depth with :func:`kinect_depth_noise` (off: depth is exact up to 1/depth_scale
    quantisation). ``mesh_max_edge`` (m) sets the GT mesh resolution; ``texture_size`` the
    texture resolution (smaller = faster, for tests). ``stress`` names one of
    :data:`~nis_slam_core.synthetic.stress.STRESS_SCENES` instead of a furnished room (its own
    shell and scripted path; ``room_size`` is then ignored).
    """
    t_start = time.perf_counter()
    if n_frames < 1 or width < 8 or height < 8:
        raise ValueError(
            f"need n_frames >= 1 and an image of at least 8x8, got {n_frames}, {width}x{height}"
        )
    out = Path(out_dir)
    _prepare_dir(out, overwrite)
    timings: dict[str, float] = {}
    layout_ss, traj_ss, noise_ss = np.random.SeedSequence(seed).spawn(3)
    f = 525.0 * width / 640.0 if focal is None else float(focal)
    intr = Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    t0 = time.perf_counter()
    if stress is None:
        scene = build_scene(np.random.default_rng(layout_ss), room_size, texture_size)
    else:
        scene = build_stress_scene(stress, np.random.default_rng(layout_ss), texture_size)
    timings["layout_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if stress is None:
        poses = make_trajectory(np.random.default_rng(traj_ss), scene, n_frames, fps, trajectory)
    else:
        poses = stress_trajectory(stress, np.random.default_rng(traj_ss), n_frames, fps, trajectory)
    timings["trajectory_s"] = time.perf_counter() - t0
    renderer = Renderer(scene, intr)

    noise_rng = np.random.default_rng(noise_ss)
    preview_ids = sorted({0, n_frames // 2})
    preview: list = []
    t0 = time.perf_counter()
    frames = range(n_frames)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"render {out.name}", unit="frame")
    render_s = 0.0
    for i in frames:
        t1 = time.perf_counter()
        view = renderer.render(poses[i])
        render_s += time.perf_counter() - t1
        depth = kinect_depth_noise(view.depth, view.cos, noise_rng) if depth_noise else view.depth
        raw = depth_to_uint16(depth, depth_scale)
        _write_png(out / RGB_PATTERN.format(i), view.color)
        _write_png(out / DEPTH_PATTERN.format(i), raw)
        _write_png(out / LABEL_PATTERN.format(i), view.labels)
        if i in preview_ids:
            preview.append((view.color, raw / depth_scale, view.labels))
    timings["render_s"] = render_s
    timings["frames_s"] = time.perf_counter() - t0

    tum = pose_to_tum(poses)
    stamps = np.arange(n_frames) / fps
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world, OpenCV camera axes, metres)"]
    lines += [f"{t:.9f} " + " ".join(f"{x:.12f}" for x in row) for t, row in zip(stamps, tum)]
    (out / POSES_FILE).write_text("\n".join(lines) + "\n")

    t0 = time.perf_counter()
    n_faces = export_gt_mesh(renderer, scene, out / MESH_FILE, mesh_max_edge)
    timings["mesh_s"] = time.perf_counter() - t0
    write_preview(out / "preview.png", preview)

    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    turns = rotation_angle(np.swapaxes(poses[:-1, :3, :3], 1, 2) @ poses[1:, :3, :3])
    length = float(steps.sum())
    duration = max((n_frames - 1) / fps, 1e-9)
    result = GeneratedScene(
        path=out,
        n_frames=n_frames,
        intrinsics=intr,
        depth_scale=depth_scale,
        trajectory_length_m=length,
        mean_speed=length / duration if n_frames > 1 else 0.0,
        mean_turn_rate_deg=math.degrees(float(turns.sum()) / duration) if n_frames > 1 else 0.0,
        max_turn_rate_deg=math.degrees(float(turns.max()) * fps) if n_frames > 1 else 0.0,
        mesh_faces=n_faces,
        timings=timings,
    )
    _write_meta(out, seed, scene, result, fps, depth_noise, mesh_max_edge, texture_size, trajectory, stress)
    (out / "README.md").write_text(_readme(out.name, result, seed, depth_noise))
    timings["total_s"] = time.perf_counter() - t_start
    return result


def _write_meta(
    out,
    seed,
    scene,
    res: GeneratedScene,
    fps,
    depth_noise,
    mesh_max_edge,
    texture_size,
    trajectory: TrajectoryParams,
    stress: str | None,
) -> None:
    k = res.intrinsics
    meta = {
        "format": SCENE_FORMAT,
        "version": SCENE_FORMAT_VERSION,
        "name": out.name,
        "seed": int(seed),
        "stress": stress,
        "n_frames": res.n_frames,
        "fps": float(fps),
        "camera": {
            "width": k.width,
            "height": k.height,
            "fx": k.fx,
            "fy": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "model": "pinhole, OpenCV axes, no distortion",
        },
        "depth_scale": float(res.depth_scale),
        "depth_noise": bool(depth_noise),
        "void_label": VOID_LABEL,
        "world": "z up, metres, floor at z = 0; poses camera-to-world",
        "room": {"size": [float(x) for x in scene.room_size], "bounds": scene.bounds.tolist()},
        "classes": [{"id": c.id, "name": c.name, "color": list(c.color)} for c in CLASSES],
        "objects": [{"instance": i, "class_id": c, "name": n} for i, c, n in scene.instances],
        "lights": scene.lights.tolist(),
        "files": {
            "rgb": "rgb/%06d.png",
            "depth": "depth/%06d.png",
            "labels": "labels/%06d.png",
            "poses": POSES_FILE,
            "mesh": MESH_FILE,
        },
        "mesh_max_edge": float(mesh_max_edge),
        "texture_size": int(texture_size),
        "trajectory": {
            "length_m": round(res.trajectory_length_m, 4),
            "mean_speed_mps": round(res.mean_speed, 4),
            "mean_turn_rate_dps": round(res.mean_turn_rate_deg, 3),
            "max_turn_rate_dps": round(res.max_turn_rate_deg, 3),
            "speed_range_mps": list(trajectory.speed_range),
            "max_turn_rate_limit_dps": round(math.degrees(trajectory.max_turn_rate), 3),
        },
        "generator": {"module": "nis_slam_core.synthetic", "versions": _versions()},
    }
    (out / SCENE_FILE).write_text(yaml.safe_dump(meta, sort_keys=False))


def _readme(name: str, res: GeneratedScene, seed: int, depth_noise: bool) -> str:
    k = res.intrinsics
    classes = "\n".join(f"| {c.id} | {c.name} | {c.color} |" for c in CLASSES)
    noise = "Kinect-like noise added" if depth_noise else "exact, quantised to 1/depth_scale"
    return f"""# Synthetic RGB-D scene `{name}`

Generated by `nis_slam_core.synthetic.generate_scene(seed={seed}, n_frames={res.n_frames},
width={k.width}, height={k.height})`; every file is a deterministic function of those arguments.

## Files
| path | content |
|---|---|
| `scene.yaml` | format marker, intrinsics, depth scale, fps, room bounds, classes, objects, seed |
| `rgb/%06d.png` | colour, 8-bit RGB, {k.width}x{k.height} |
| `depth/%06d.png` | depth along the optical axis, uint16, {res.depth_scale:g} units per metre, \
0 = invalid ({noise}) |
| `labels/%06d.png` | per-pixel class id, uint8 ({VOID_LABEL} = no surface) |
| `poses.txt` | one line per frame: `timestamp tx ty tz qx qy qz qw`, camera-to-world |
| `mesh_gt.ply` | ground-truth mesh ({res.mesh_faces} faces), binary PLY: vertex `x y z`, \
`red green blue`, `label` (class id); a face's class is its vertices' |
| `preview.png` | frames 0 and {res.n_frames // 2}: RGB, depth, labels |

## Conventions
- World: metres, z up, floor at z = 0, room centred on the origin in x and y.
- Camera: pinhole, OpenCV axes (x right, y down, z forward), no distortion;
  fx = {k.fx:g}, fy = {k.fy:g}, cx = {k.cx:g}, cy = {k.cy:g}; pixel (u, v) integer = pixel centre.
  The 3-D point of pixel (u, v) with depth z is `z * ((u - cx) / fx, (v - cy) / fy, 1)` in the
  camera frame, mapped to the world by the frame's pose.
- Timestamps: frame i at i / fps seconds.
- Colours are view independent (world-fixed textures, Lambertian shading, no shadows or
  specularities), so photometric consistency holds exactly up to 8-bit rounding and texture
  filtering.

## Trajectory
{res.trajectory_length_m:.2f} m over {res.n_frames} frames; mean speed {res.mean_speed:.2f} m/s,
mean turn rate {res.mean_turn_rate_deg:.1f} deg/s (max {res.max_turn_rate_deg:.1f} deg/s).

## Classes
| id | name | colour (RGB) |
|---|---|---|
{classes}

## Reading
`nis_slam_core.datasets.open_sequence(path)` returns a `SyntheticSequence` whose frames carry
`labels_gt`; `nis_slam_core.mesh.read_ply(path / "mesh_gt.ply")` loads the mesh.
"""
