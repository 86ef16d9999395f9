#!/usr/bin/env python3
"""Train the project's TinyMask2Former on generated synthetic scenes and ship it as ONNX.

    .venv/bin/python scripts/train_segmenter.py --out models/nis_segmenter.onnx

Generates (or reuses) the training scenes and the held-out scenes (other seeds, never trained
on), trains for at most --time-budget seconds, exports ONNX (dynamic H/W; default input
--height x --width), writes the label map and evaluates the exported file with onnxruntime
on the held-out frames. Outputs, next to --out: <stem>.labels.yaml and <stem>.scores.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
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


def scene_dir(root: Path, seed: int, a: argparse.Namespace, n_frames: int) -> Path:
    return root / f"seed{seed:04d}_{a.width}x{a.height}_f{n_frames}_fps{a.fps:g}"


def ensure_scenes(root: Path, seeds: list[int], a: argparse.Namespace, n_frames: int) -> list[Path]:
    """Generate the scenes not yet on disk (deterministic per seed)."""
    from nis_slam_core.synthetic.generate import generate_scene

    dirs = []
    for seed in seeds:
        d = scene_dir(root, seed, a, n_frames)
        if not (d / "scene.yaml").is_file():
            t = time.perf_counter()
            generate_scene(d, seed=seed, n_frames=n_frames, width=a.width, height=a.height, fps=a.fps, overwrite=True)
            log.info("generated %s in %.1fs", d.name, time.perf_counter() - t)
        dirs.append(d)
    return dirs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="models/nis_segmenter.onnx")
    p.add_argument("--scenes-dir", default="out/segmenter_scenes", help="where generated scenes are kept")
    p.add_argument("--train-seeds", default="0-47")
    p.add_argument("--eval-seeds", default="1000-1003", help="held-out scenes (must not overlap --train-seeds)")
    p.add_argument("--frames", type=int, default=30, help="frames rendered per training scene")
    p.add_argument("--eval-frames", type=int, default=20, help="frames rendered per held-out scene")
    p.add_argument("--fps", type=float, default=4.0, help="low fps = far-apart frames")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--cpu-budget", type=float, default=840.0, help="training CPU seconds (all threads) at most")
    p.add_argument("--wall-budget", type=float, default=2400.0, help="training wall seconds at most")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s")
    for name in ("__main__", "nis_slam_core.segmentation.training"):
        logging.getLogger(name).setLevel(logging.INFO)
    torch.set_num_threads(a.threads)
    train_seeds, eval_seeds = seed_list(a.train_seeds), seed_list(a.eval_seeds)
    if set(train_seeds) & set(eval_seeds):
        p.error(f"held-out seeds overlap the training seeds: {sorted(set(train_seeds) & set(eval_seeds))}")

    root = Path(a.scenes_dir)
    t0 = time.perf_counter()
    train_dirs = ensure_scenes(root, train_seeds, a, a.frames)
    eval_dirs = ensure_scenes(root, eval_seeds, a, a.eval_frames)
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
        steps=a.steps, cpu_budget_s=a.cpu_budget, wall_budget_s=a.wall_budget, batch_size=a.batch_size, lr=a.lr, seed=a.seed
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
        "training_frames_subset": {k: seen[k] for k in ("pixel_accuracy", "mean_class_accuracy", "miou", "frames")},
        "data": {
            "train_seeds": train_seeds, "train_frames": int(len(data.images)), "frames_per_scene": a.frames,
            "eval_frames_per_scene": a.eval_frames, "fps": a.fps, "generation_s": round(gen_s, 1),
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
    print(json.dumps({"onnx": str(out), "held_out_miou": held["miou"], "held_out_pixel_accuracy": held["pixel_accuracy"],
                      "train_s": round(result.seconds, 1), "steps": result.steps, "size_bytes": report["size_bytes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
