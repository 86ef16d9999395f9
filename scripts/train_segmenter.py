#!/usr/bin/env python3
"""Train the project's TinyMask2Former on generated synthetic scenes and ship it as ONNX.

    .venv/bin/python scripts/train_segmenter.py --out models/nis_segmenter.onnx

Generates (or reuses) the training scenes (160 rooms, 12 far-apart frames each) and the
held-out scenes (other seeds, never trained on: 1000-1003, and 2000-2001 as
benchmarks/bench_segmentation.py renders them), trains for a fixed number of --steps with one
seed (so a rerun gives the same model; --cpu-budget / --wall-budget stop earlier where set),
exports ONNX (dynamic H/W; default input --height x --width), writes the label map and
evaluates the exported file with onnxruntime on the held-out frames. Outputs, next to --out:
<stem>.labels.yaml and <stem>.scores.json. The defaults are what made the shipped model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from nis_slam_core.segmentation import LabelMap, OnnxSegmenter, SegmenterConfig, save_label_map
from nis_slam_core.segmentation.frames import evaluate, load_scene_frames
from nis_slam_core.segmentation.model import TinyMask2Former, TinyMask2FormerConfig
from nis_slam_core.segmentation.training import TrainConfig, export_tiny_mask2former, train

log = logging.getLogger(__name__)


def seed_list(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7]."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def scene_dir(root: Path, seed: int, a: argparse.Namespace, n_frames: int, fps: float) -> Path:
    return root / f"seed{seed:04d}_{a.width}x{a.height}_f{n_frames}_fps{fps:g}"


def is_current(d: Path) -> bool:
    """Whether the scene in ``d`` was generated with today's trajectory defaults (scenes made
    before a generator change are regenerated rather than silently reused)."""
    import yaml

    from nis_slam_core.synthetic.trajectory import TrajectoryParams

    if not (d / "scene.yaml").is_file():
        return False
    traj = (yaml.safe_load((d / "scene.yaml").read_text()) or {}).get("trajectory", {})
    want = TrajectoryParams()
    return (
        list(traj.get("speed_range_mps", [])) == list(want.speed_range)
        and traj.get("max_turn_rate_limit_dps") == round(math.degrees(want.max_turn_rate), 3)
    )


def ensure_scenes(root: Path, seeds: list[int], a: argparse.Namespace, n_frames: int, fps: float) -> list[Path]:
    """Generate the scenes not yet on disk, or made by an older generator (deterministic per seed)."""
    from nis_slam_core.synthetic.generate import generate_scene

    dirs = []
    for seed in seeds:
        d = scene_dir(root, seed, a, n_frames, fps)
        if not is_current(d):
            t = time.perf_counter()
            generate_scene(d, seed=seed, n_frames=n_frames, width=a.width, height=a.height, fps=fps, overwrite=True)
            log.info("generated %s in %.1fs", d.name, time.perf_counter() - t)
        dirs.append(d)
    return dirs


def class_table(held: dict) -> str:
    rows = [f"  {n:8s} IoU {c['iou']:.3f}  chance {c['chance_iou']:.4f}  ({c['iou'] / max(c['chance_iou'], 1e-9):.0f}x)"
            for n, c in held["per_class"].items()]
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="models/nis_segmenter.onnx")
    p.add_argument("--scenes-dir", default="out/segmenter_scenes", help="where generated scenes are kept")
    p.add_argument("--train-seeds", default="0-159")
    p.add_argument("--eval-seeds", default="1000-1003", help="held-out scenes (must not overlap --train-seeds)")
    p.add_argument("--bench-seeds", default="2000-2001",
                   help="benchmarks/bench_segmentation.py's held-out scenes, scored too ('' = skip)")
    p.add_argument("--frames", type=int, default=12, help="frames rendered per training scene")
    p.add_argument("--fps", type=float, default=1.0, help="training scenes: low fps = far-apart frames")
    p.add_argument("--eval-frames", type=int, default=20, help="frames rendered per held-out scene")
    p.add_argument("--eval-fps", type=float, default=4.0, help="held-out scenes (as benchmarks/bench_segmentation.py)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--steps", type=int, default=TrainConfig.steps, help="optimiser steps (the schedule's length)")
    p.add_argument("--cpu-budget", type=float, default=TrainConfig.cpu_budget_s,
                   help="stop early after this many training CPU seconds (all threads); makes the run machine-dependent")
    p.add_argument("--wall-budget", type=float, default=TrainConfig.wall_budget_s,
                   help="stop early after this many wall seconds; makes the run machine-dependent")
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--class-balance", type=float, default=TrainConfig.class_balance,
                   help="class loss weights (median frequency / frequency) ** this")
    p.add_argument("--rare-sampling", type=float, default=TrainConfig.rare_sampling,
                   help="share of frames drawn in proportion to how rare their classes are")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s")
    for name in ("__main__", "nis_slam_core.segmentation.training"):
        logging.getLogger(name).setLevel(logging.INFO)
    torch.set_num_threads(a.threads)
    train_seeds, eval_seeds = seed_list(a.train_seeds), seed_list(a.eval_seeds)
    bench_seeds = seed_list(a.bench_seeds) if a.bench_seeds else []
    if set(train_seeds) & set(eval_seeds + bench_seeds):
        p.error(f"held-out seeds overlap the training seeds: {sorted(set(train_seeds) & set(eval_seeds + bench_seeds))}")

    root = Path(a.scenes_dir)
    t0 = time.perf_counter()
    train_dirs = ensure_scenes(root, train_seeds, a, a.frames, a.fps)
    eval_dirs = ensure_scenes(root, eval_seeds, a, a.eval_frames, a.eval_fps)
    bench_dirs = ensure_scenes(root, bench_seeds, a, a.eval_frames, a.eval_fps)
    gen_s = time.perf_counter() - t0
    size = (a.height, a.width)
    data = load_scene_frames(train_dirs, size=size)
    held_out = load_scene_frames(eval_dirs, size=size)
    if held_out.class_names != data.class_names:
        raise SystemExit("held-out scenes have other classes than the training scenes")
    log.info("%d training frames, %d held-out frames, classes %s", len(data.images), len(held_out.images), data.class_names)

    torch.manual_seed(a.seed)
    model_cfg = TinyMask2FormerConfig(n_classes=len(data.class_names))
    model = TinyMask2Former(model_cfg)
    train_cfg = TrainConfig(
        steps=a.steps, cpu_budget_s=a.cpu_budget, wall_budget_s=a.wall_budget, batch_size=a.batch_size, lr=a.lr,
        seed=a.seed, class_balance=a.class_balance, rare_sampling=a.rare_sampling,
    )
    result = train(model, data.images, data.labels, train_cfg)

    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    export_tiny_mask2former(model, out, data.class_names, size)
    from nis_slam_core.datasets import SyntheticSequence

    colors = SyntheticSequence(train_dirs[0]).class_colors
    labels_path = out.with_suffix(".labels.yaml")
    save_label_map(LabelMap(data.class_names, colors), labels_path)

    seg = OnnxSegmenter(out, config=SegmenterConfig(num_threads=a.threads, return_probabilities=False))
    held = evaluate(seg, held_out)
    bench = evaluate(seg, load_scene_frames(bench_dirs, size=size)) if bench_dirs else None
    every = max(1, len(data.images) // 40)
    train_subset = dataclasses.replace(data, images=data.images[::every], labels=data.labels[::every])
    seen = evaluate(seg, train_subset)
    report = {
        "model": out.name,
        "size_bytes": out.stat().st_size,
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "classes": list(data.class_names),
        "input_size_hw": list(size),
        "held_out": {"seeds": eval_seeds, **held},
        **({"held_out_benchmark_scenes": {"seeds": bench_seeds, **bench}} if bench else {}),
        "training_frames_subset": {k: seen[k] for k in ("pixel_accuracy", "mean_class_accuracy", "miou", "frames")},
        "data": {
            "train_seeds": train_seeds, "train_frames": int(len(data.images)), "frames_per_scene": a.frames,
            "fps": a.fps, "eval_frames_per_scene": a.eval_frames, "eval_fps": a.eval_fps,
            "generation_s": round(gen_s, 1),
        },
        "training": {
            "seconds": round(result.seconds, 1), "cpu_seconds": round(result.cpu_seconds, 1), "steps": result.steps,
            "threads": a.threads, "history_step_s_loss": result.history,
            "config": dataclasses.asdict(train_cfg), "model_config": dataclasses.asdict(model_cfg),
        },
        "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__, "python": platform.python_version()},
    }
    scores_path = out.with_suffix(".scores.json")
    scores_path.write_text(json.dumps(report, indent=1) + "\n")
    print(f"held-out seeds {a.eval_seeds}: mIoU {held['miou']:.3f}, pixel accuracy {held['pixel_accuracy']:.3f}")
    print(class_table(held))
    if bench:
        print(f"benchmark seeds {a.bench_seeds}: mIoU {bench['miou']:.3f}, pixel accuracy {bench['pixel_accuracy']:.3f}")
        print(class_table(bench))
    print(json.dumps({"onnx": str(out), "held_out_miou": held["miou"], "held_out_pixel_accuracy": held["pixel_accuracy"],
                      **({"benchmark_scenes_miou": bench["miou"]} if bench else {}),
                      "train_s": round(result.seconds, 1), "steps": result.steps, "size_bytes": report["size_bytes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
