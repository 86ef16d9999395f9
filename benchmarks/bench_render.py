"""Novel-view rendering from a trained map: depth, label and colour quality, time per view.

Generates (or reuses) a project synthetic scene, maps it with the ground-truth poses (no
tracking, ground-truth labels as the 2-D semantics, a CPU-light config), then renders
held-out frames -- frames that were never keyframes, so the map never saw their pixels -- with
``view_render.render_view`` (no depth input) and compares them with the scene's ground truth:
mean absolute depth error (cm, on pixels where both have a surface) and the share of pixels
with a surface that got one, rendered-label pixel accuracy and mIoU (``eval.semantic``; a
pixel without a rendered surface counts as wrong), PSNR of the rendered colour, and seconds
per rendered 640x480 view (colour + depth + labels + confidence; wall and CPU seconds, with the
machine's load average, since a shared machine's wall time says little alone). Last line: one
JSON object. ``--reuse-map`` renders the map of an earlier run instead of mapping again.

With ``--ar-demo FILE.png`` it also writes an AR picture through ``nis-slam ar``: a virtual
object on the floor behind the scene's table, in a held-out real frame, occluded by the
rendered map depth (visible above the table top and between its legs).

    .venv/bin/python benchmarks/bench_render.py                      # 60 frames, 640x480
    .venv/bin/python benchmarks/bench_render.py --ar-demo docs/ar_demo.png
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import trimesh
from tqdm import tqdm

from nis_slam_core.ar import VirtualObject, load_virtual_object, rasterize_object
from nis_slam_core.cli import main as cli_main
from nis_slam_core.config import SlamConfig, apply_overrides, config_from_dict, load_config
from nis_slam_core.datasets import open_sequence
from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory
from nis_slam_core.eval.semantic import ConfusionMatrix
from nis_slam_core.mesh import read_ply
from nis_slam_core.model import load_checkpoint, save_checkpoint
from nis_slam_core.semantics2d import Semantics2D
from nis_slam_core.slam import Slam
from nis_slam_core.synthetic import generate_scene
from nis_slam_core.synthetic.classes import CLASS_IDS
from nis_slam_core.synthetic.generate import depth_image_rgb, label_image_rgb
from nis_slam_core.view_render import IGNORE_LABEL, ViewRenderOptions, render_view
from results_file import record_result, small_image

ROOT = Path(__file__).resolve().parents[1]
LIGHT = {  # CPU-light mapping: fewer iterations and rays than the paper's Replica setting
    "mapping": {"iterations": 30, "first_frame_iterations": 200, "rays": 1024, "rays_per_keyframe": 2048,
                "keyframe_every": 5, "optimize_poses": False},
}


def demo_object() -> trimesh.Trimesh:
    """A coloured toy robot (box body, sphere head, cylinder antenna), 0.9 m tall, z up."""
    body = trimesh.creation.box(extents=(0.32, 0.24, 0.55))
    body.apply_translation((0, 0, 0.275))
    head = trimesh.creation.icosphere(subdivisions=3, radius=0.14)
    head.apply_translation((0, 0, 0.69))
    antenna = trimesh.creation.cylinder(radius=0.015, height=0.12, sections=12)
    antenna.apply_translation((0, 0, 0.87))
    parts = [(body, (40, 110, 230)), (head, (250, 200, 40)), (antenna, (230, 40, 40))]
    for mesh, rgb in parts:
        mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1))
    return trimesh.util.concatenate([m for m, _ in parts])


def ar_placement(seq, frames: list[int], obj: VirtualObject, table_id: int) -> tuple[int, np.ndarray]:
    """(frame, world position of the object's box centre) for the demo: standing on the floor
    near the table, behind it as seen from the frame, free of scene geometry, fully inside the
    image and hidden (by the ground-truth depth) over 30-60 % of its pixels, nearest 45 %.
    Frames are tried in order of how much table they see."""
    gt = read_ply(seq.mesh_path).vertices.astype(np.float64)
    gt = gt[gt[:, 2] > 0.02]  # the floor may touch the object
    half = (obj.vertices.max(0) - obj.vertices.min(0)) / 2
    cam = seq.intrinsics
    best: tuple[float, int, np.ndarray] | None = None
    for i in sorted(frames, key=lambda k: -int((seq[k].labels_gt == table_id).sum()))[:5]:
        f = seq[i]
        mask = (f.labels_gt == table_id).astype(np.uint8)
        n, comp = cv2.connectedComponents(mask)
        if n < 2:
            continue
        biggest = 1 + int(np.argmax(np.bincount(comp.ravel())[1:]))
        v, u = np.nonzero((comp == biggest) & (f.depth > 0))
        d = f.depth[v, u]
        pts = np.stack([(u - cam.cx) / cam.fx * d, (v - cam.cy) / cam.fy * d, d], 1) @ f.pose_gt[:3, :3].T + f.pose_gt[:3, 3]
        centre = (pts.min(0) + pts.max(0)) / 2
        away = centre[:2] - f.pose_gt[:2, 3]
        away /= np.linalg.norm(away)
        side = np.array([-away[1], away[0]])
        for behind in np.arange(0.0, 1.01, 0.1):
            for lateral in (-0.4, -0.2, 0.0, 0.2, 0.4):
                xy = centre[:2] + away * behind + side * lateral
                at = np.array([xy[0], xy[1], half[2]])
                if np.any(np.all(np.abs(gt - at) < half + 0.03, axis=1)):
                    continue  # would intersect the furniture
                r = rasterize_object(obj.placed(at), f.pose_gt, cam)
                m = r.mask
                if m.sum() < 400 or m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
                    continue
                hidden = float(np.mean(f.depth[m] < r.depth[m]))
                if 0.3 <= hidden <= 0.6 and (best is None or abs(hidden - 0.45) < best[0]):
                    best = (abs(hidden - 0.45), i, at)
        if best is not None:
            return best[1], best[2]
    raise RuntimeError("no held-out frame gives a partly hidden, free spot behind a table")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", default="640x480")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--views", type=int, default=4, help="held-out frames rendered")
    p.add_argument("--config", default=str(ROOT / "configs" / "synthetic.yaml"))
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. mapping.iterations=20")
    p.add_argument("--tile", type=int, default=4096)
    p.add_argument("--prepass", type=int, default=4)
    p.add_argument("--work", default=str(ROOT / "out" / "bench_render"))
    p.add_argument("--ar-demo", help="also write an AR picture here (through nis-slam ar)")
    p.add_argument("--reuse-map", action="store_true", help="render the map of an earlier run in --work")
    args = p.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    work = Path(args.work)
    scene_dir = work / f"scene_s{args.seed}_{args.frames}_{width}x{height}"
    if not (scene_dir / "scene.yaml").is_file():
        generate_scene(scene_dir, seed=args.seed, n_frames=args.frames, width=width, height=height)
    seq = open_sequence(scene_dir, kind="synthetic")
    n_classes = len(seq.class_names)

    cfg = config_from_dict(LIGHT, load_config(args.config, SlamConfig()))
    cfg = apply_overrides(cfg, args.set)
    cfg.semantic.n_classes = n_classes
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    out = work / "result"
    out.mkdir(parents=True, exist_ok=True)
    cam = seq.intrinsics
    ckpt = out / "map.npz"
    map_s = None
    if args.reuse_map:
        model, meta = load_checkpoint(ckpt)
        keyframes = set(meta["extra"]["keyframes"])
        cfg = model.cfg
    else:
        room = seq.room_bounds
        slam = Slam(cfg, cam, n_classes, bounds=np.stack([room[0] - 0.5, room[1] + 0.5]), use_gt_poses=True)
        t0 = time.perf_counter()
        for i in tqdm(range(len(seq)), desc="mapping (GT poses)", unit="frame"):
            f = seq[i]
            slam.process(i, f.color, f.depth, Semantics2D.from_labels(f.labels_gt, n_classes), f.pose_gt)
        map_s = round(time.perf_counter() - t0, 1)
        model, keyframes = slam.mapper.model, set(slam.mapper.frame_indices)
        save_checkpoint(ckpt, model, slam.mapper.version,
                        extra={"classes": list(seq.class_names), "keyframes": sorted(keyframes),
                               "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height]})
        write_tum_trajectory(out / "trajectory.txt", Trajectory(seq.timestamps, np.stack(seq.poses_gt)))

    held_out = [i for i in range(len(seq)) if i not in keyframes]
    views = [held_out[int(k)] for k in np.linspace(0, len(held_out) - 1, min(args.views, len(held_out))).round()]
    opts = ViewRenderOptions(tile_pixels=args.tile, prepass=args.prepass)
    cm = ConfusionMatrix(n_classes, IGNORE_LABEL)
    errors, surface_px, hit_px, sq_err, px = [], 0, 0, 0.0, 0
    seconds, cpu_seconds = [], []
    rows = []
    for i in tqdm(views, desc="rendering held-out views", unit="view"):
        f = seq[i]
        t1, c1 = time.perf_counter(), time.process_time()
        view = render_view(model, f.pose_gt, cam, opts)
        seconds.append(time.perf_counter() - t1)
        cpu_seconds.append(time.process_time() - c1)
        gt_surface = f.depth > 0
        both = gt_surface & view.hit
        errors.append(np.abs(view.depth[both] - f.depth[both]))
        hit_px += int(both.sum())
        surface_px += int(gt_surface.sum())
        cm.update(view.labels, f.labels_gt)
        diff = view.color.astype(np.float64) - f.color / 255.0
        sq_err += float((diff ** 2).sum())
        px += diff.size
        top = float(f.depth.max())
        rows.append(np.concatenate([
            np.concatenate([f.color, depth_image_rgb(f.depth, top), label_image_rgb(f.labels_gt)], 1),
            np.concatenate([np.clip(view.color * 255 + 0.5, 0, 255).astype(np.uint8), depth_image_rgb(view.depth, top),
                            label_image_rgb(np.where(view.labels < n_classes, view.labels, IGNORE_LABEL).astype(np.uint8))], 1),
        ], 0))
    sheet = np.concatenate(rows, 0)
    sheet = cv2.resize(sheet, (sheet.shape[1] // 2, sheet.shape[0] // 2), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out / "held_out_views.png"), sheet[..., ::-1])  # rows: GT, rendered
    sem = cm.compute()
    result = {
        "frames": len(seq), "size": f"{width}x{height}", "keyframes": len(keyframes),
        "held_out_views": views,
        "depth_mae_cm": round(100 * float(np.concatenate(errors).mean()), 3),
        "depth_median_cm": round(100 * float(np.median(np.concatenate(errors))), 3),
        "surface_hit_percent": round(100 * hit_px / max(surface_px, 1), 2),
        "label_accuracy_percent": round(100 * sem.total_accuracy, 2),
        "miou_percent": round(100 * sem.miou, 2),
        "color_psnr_db": round(10 * np.log10(px / sq_err), 2) if sq_err > 0 else float("inf"),
        "s_per_view": round(float(np.mean(seconds)), 2),
        "cpu_s_per_view": round(float(np.mean(cpu_seconds)), 2),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "render_size": f"{cam.width}x{cam.height}",
        "tile_pixels": args.tile, "prepass": args.prepass, "confirm": opts.confirm, "threads": cfg.threads,
        "mapping_s": map_s, "mapping_iterations": cfg.mapping.iterations, "rays": cfg.mapping.rays,
        "log2_hashmap_size": cfg.encoding.log2_hashmap_size,
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    if args.ar_demo:
        obj = out / "robot.ply"
        demo_object().export(obj)
        frame, at = ar_placement(seq, held_out, load_virtual_object(obj), CLASS_IDS["table"])
        ar_args = ["ar", str(ckpt), "--frame", str(frame), "--sequence", str(scene_dir), "--object", str(obj),
                   "--at=" + ",".join(f"{x:.3f}" for x in at), "--out", args.ar_demo]
        print("nis-slam " + " ".join(ar_args))
        if cli_main(ar_args) != 0:
            raise SystemExit("nis-slam ar failed")
        result["ar_demo"] = {"frame": frame, "at": [round(float(x), 3) for x in at], "out": args.ar_demo}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    record_result("render", result, p, args, lab=["CPU-light mapping config", *small_image(width, height)])


if __name__ == "__main__":
    main()
