#!/usr/bin/env python3
"""Shipped segmenter: held-out accuracy and CPU latency (2 onnxruntime threads).

    .venv/bin/python benchmarks/bench_segmentation.py [--model models/nis_segmenter.onnx]

Accuracy: mIoU, pixel accuracy and per-class IoU against chance on frames of synthetic scenes
whose seeds the model never saw (generated into --scenes-dir if missing; checked against the
training seeds in the model's scores JSON). Latency: ``OnnxSegmenter.segment``
(pre-processing, network, post-processing) on 320x240 and 640x480 images, network input at the
model's default size. Wall-clock figures stretch when other processes share the cores (the load
average is printed with them); ``cpu_ms`` is the process CPU time per frame, summed over threads.
Prints its figures last as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from nis_slam_core.segmentation import OnnxSegmenter, SegmenterConfig, load_label_map
from nis_slam_core.segmentation.frames import evaluate, load_scene_frames
from results_file import record_result

ROOT = Path(__file__).resolve().parents[1]
TARGET_MS_320 = 20.0


def held_out_scenes(root: Path, seeds: list[int], n_frames: int) -> list[Path]:
    from nis_slam_core.synthetic.generate import generate_scene

    dirs = []
    for seed in seeds:
        d = root / f"seed{seed:04d}_320x240_f{n_frames}_fps4"
        if not (d / "scene.yaml").is_file():
            generate_scene(d, seed=seed, n_frames=n_frames, width=320, height=240, fps=4.0, overwrite=True)
        dirs.append(d)
    return dirs


def latency(seg: OnnxSegmenter, image: np.ndarray, runs: int) -> dict:
    for _ in range(3):
        seg.segment(image)
    times = []
    cpu = time.process_time()
    for _ in range(runs):
        t = time.perf_counter()
        seg.segment(image)
        times.append((time.perf_counter() - t) * 1e3)
    cpu_ms = (time.process_time() - cpu) * 1e3 / runs  # all threads: unaffected by waiting for a core
    return {
        "median_ms": round(float(np.median(times)), 2),
        "p90_ms": round(float(np.percentile(times, 90)), 2),
        "cpu_ms": round(cpu_ms, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "nis_segmenter.onnx"))
    p.add_argument("--scenes-dir", default=str(ROOT / "out" / "bench_segmentation_scenes"))
    p.add_argument("--seeds", default="2000,2001", help="held-out scene seeds (never trained on)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    model = Path(a.model)
    seeds = [int(s) for s in a.seeds.split(",")]
    scores_path = model.with_suffix(".scores.json")
    if scores_path.is_file():
        trained = set(json.loads(scores_path.read_text())["data"]["train_seeds"])
        if trained & set(seeds):
            raise SystemExit(f"seeds {sorted(trained & set(seeds))} were trained on; pick others")
    label_map = load_label_map(model.with_suffix(".labels.yaml"))
    cfg = SegmenterConfig(num_threads=a.threads)

    frames = load_scene_frames(held_out_scenes(Path(a.scenes_dir), seeds, a.frames))
    seg = OnnxSegmenter(model, label_map, SegmenterConfig(num_threads=a.threads, return_probabilities=False))
    acc = evaluate(seg, frames)
    for name, c in acc["per_class"].items():
        print(f"  {name:10s} IoU {c['iou']:.3f}  (chance {c['chance_iou']:.3f}, {c['frequency'] * 100:.1f}% of pixels)")
    ratio = {n: c["iou"] / c["chance_iou"] if c["chance_iou"] > 0 else float("inf") for n, c in acc["per_class"].items()}
    print(f"held-out: mIoU {acc['miou']:.3f}, pixel accuracy {acc['pixel_accuracy']:.3f} on {acc['frames']} frames")

    img320 = frames.images[0]
    img640 = cv2.resize(img320, (640, 480), interpolation=cv2.INTER_LINEAR)
    full = OnnxSegmenter(model, label_map, cfg)
    quarter = OnnxSegmenter(model, label_map, SegmenterConfig(num_threads=a.threads, probabilities_downsample=4))
    bare = OnnxSegmenter(model, label_map, SegmenterConfig(num_threads=a.threads, return_probabilities=False))
    native = OnnxSegmenter(model, label_map, SegmenterConfig(num_threads=a.threads, input_height=480, input_width=640))
    lat = {
        "320x240": latency(full, img320, a.runs),
        "640x480": latency(full, img640, a.runs),
        "320x240_no_probabilities": latency(bare, img320, a.runs),
        "640x480_probabilities_quarter": latency(quarter, img640, a.runs),
        "640x480_network_at_640x480": latency(native, img640, max(5, a.runs // 3)),
    }
    for k, v in lat.items():
        print(f"latency {k:32s} median {v['median_ms']:7.2f} ms  p90 {v['p90_ms']:7.2f} ms  cpu {v['cpu_ms']:7.2f} ms")
    out = {
        "bench": "segmentation",
        "model": model.name,
        "model_bytes": model.stat().st_size,
        "held_out_seeds": seeds,
        "held_out_frames": acc["frames"],
        "miou": round(acc["miou"], 4),
        "pixel_accuracy": round(acc["pixel_accuracy"], 4),
        "mean_class_accuracy": round(acc["mean_class_accuracy"], 4),
        "per_class_iou": {n: c["iou"] for n, c in acc["per_class"].items()},
        "per_class_chance_iou": {n: c["chance_iou"] for n, c in acc["per_class"].items()},
        "min_iou_over_chance": round(min(ratio.values()), 2),
        "classes_below_3x_chance": [n for n, r in ratio.items() if r < 3.0],
        "threads": a.threads,
        "latency_ms_320x240": lat["320x240"]["median_ms"],
        "latency_ms_640x480": lat["640x480"]["median_ms"],
        "latency": lat,
        "target_ms_320x240": TARGET_MS_320,
        "meets_target_320x240": lat["320x240"]["median_ms"] <= TARGET_MS_320,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    record_result("segmentation", out, p, a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
