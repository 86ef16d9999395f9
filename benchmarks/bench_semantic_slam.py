#!/usr/bin/env python3
"""Semantics of the full offline SLAM run driven by the shipped segmenter: 2-D input vs 3-D field.

    .venv/bin/python benchmarks/bench_semantic_slam.py [--frames 30] [--size 320x240] [--out DIR]
                                                       [--input onnx|noisy]

The paper's semantic table (Replica, Mask2Former input: 68.20 -> 69.53 -> 70.68 mIoU) on one of
the project's synthetic rooms, all in one run and on the same frames and pixels:

* ``2d``: the shipped ONNX segmenter's labels (``models/nis_segmenter.onnx``; with ``--input
  noisy`` the ground truth with ``segmentation.noisy``'s errors, ``nis-slam run
  --noisy-labels``) against the ground truth (the paper's "Mask2Former" row);
* ``3d_no_fusion``: labels rendered from the map learnt from those labels without multi-view
  fusion (``semantic.fusion: false``; "Ours w/o Fusion");
* ``3d_fusion``: the same with fusion ("Ours");
* ``3d_uniform_weights``: fusion with equal view weights instead of softmax(confidence)
  (``semantic.fusion_weights: uniform``);
* ``3d_gt_labels``: the map learnt from the ground-truth labels (``--labels-dir``), the
  paper's "*" row: what the field can hold at these settings.

Each variant is one ``nis-slam run`` on the scene with the ground-truth poses (``--gt-poses``,
so only semantics differ), configs/synthetic.yaml under a CPU-light mapping override fixed
beforehand (the one of bench_render.py) and coarse meshes (not scored here). Scores come from
each run's metrics.json ``semantic`` section: ``--eval-frames`` frames spread over the run,
rendered at their ground-truth poses on an 80x60 pixel grid (see
``nis_slam_core.eval.semantic_views``). The scene's seed is checked against the segmenter's
training seeds. Torch and onnxruntime use the config's 2 threads. Prints a table, then its
figures last as one JSON line (fractions in [0,1]; seconds of wall time, with the load average,
since the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from nis_slam_core.cli import main as cli_main
from nis_slam_core.synthetic import generate_scene
from results_file import record_result, small_image

ROOT = Path(__file__).resolve().parents[1]
LIGHT = {  # CPU-light mapping, as bench_render.py; meshes are not scored here, so coarse
    "mapping": {"iterations": 30, "first_frame_iterations": 200, "rays": 1024, "rays_per_keyframe": 2048,
                "keyframe_every": 5, "mesh_voxel_size": 0.1},
}
VARIANTS = {  # name -> (config override, 2-D input)
    "3d_no_fusion": ({"semantic": {"fusion": False}}, "segmenter"),
    "3d_fusion": ({}, "segmenter"),
    "3d_uniform_weights": ({"semantic": {"fusion_weights": "uniform"}}, "segmenter"),
    "3d_gt_labels": ({}, "gt_labels"),
}
ROWS = (("2d", "2-D input"), ("3d_no_fusion", "3-D field, no fusion"),
        ("3d_fusion", "3-D field, fusion"), ("3d_uniform_weights", "3-D field, fusion, uniform weights"),
        ("3d_gt_labels", "3-D field from GT labels (*)"))
FIGURES = (("acc", "total_accuracy"), ("class_acc", "mean_class_accuracy"), ("miou", "miou"), ("fwiou", "fwiou"))


def _iou(value: float | None) -> str:
    return "  n/a" if value is None else f"{value:5.3f}"


def run_variant(name: str, scene: Path, out: Path, two_d: list[str], eval_frames: int) -> dict:
    """One ``nis-slam run`` (``two_d``: its arguments for the noisy 2-D input); its
    metrics.json plus the seconds it took."""
    override, source = VARIANTS[name]
    cfg = {k: dict(v) for k, v in LIGHT.items()}
    for section, values in override.items():
        cfg.setdefault(section, {}).update(values)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.yaml").write_text(yaml.safe_dump(cfg))
    args = ["run", str(scene), "--out", str(out / "run"), "--overwrite", "--config", str(out / "bench.yaml"), "--gt-poses",
            "--semantic-eval-frames", str(eval_frames)]
    args += two_d if source == "segmenter" else ["--labels-dir", str(scene / "labels")]
    t0 = time.perf_counter()
    if cli_main(args) != 0:
        raise RuntimeError(f"nis-slam run failed for {name}: {' '.join(args)}")
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    return metrics | {"seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "nis_segmenter.onnx"))
    p.add_argument("--seed", type=int, default=3000, help="scene seed (never trained on by the segmenter)")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--size", default="320x240", help="WxH of the scene's images")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the scene's hand-held camera path")
    p.add_argument("--eval-frames", type=int, default=10)
    p.add_argument("--out", help="keep the scene and every run here (default: a temporary folder)")
    p.add_argument("--input", choices=["onnx", "noisy"], default="onnx",
                   help="the noisy 2-D input: the ONNX model, or ground truth with synthetic errors")
    a = p.parse_args(argv)
    model = Path(a.model)
    if not model.is_file():
        raise SystemExit(f"segmenter model not found: {model}")
    scores = model.with_suffix(".scores.json")
    if scores.is_file() and a.seed in set(json.loads(scores.read_text())["data"]["train_seeds"]):
        raise SystemExit(f"seed {a.seed} was one of the segmenter's training scenes; pick another")
    try:
        width, height = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size: expected WxH, e.g. 320x240, got {a.size!r}") from None
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_semantic_slam_") as tmp:
        root = Path(a.out) if a.out else Path(tmp)
        scene = root / f"scene_seed{a.seed}_{width}x{height}_f{a.frames}"
        if not (scene / "scene.yaml").is_file():
            generate_scene(scene, seed=a.seed, n_frames=a.frames, width=width, height=height, fps=a.fps,
                           overwrite=True, progress=True)
        runs = {}
        for k, name in enumerate(VARIANTS, 1):
            print(f"[{k}/{len(VARIANTS)}] {name}", flush=True)
            two_d = ["--segmenter", str(model)] if a.input == "onnx" else ["--noisy-labels"]
            runs[name] = run_variant(name, scene, root / name, two_d, a.eval_frames)
    seconds = time.perf_counter() - t0
    sem = {name: r["semantic"] for name, r in runs.items()}
    inputs = {json.dumps(sem[n]["input_2d"], sort_keys=True) for n in VARIANTS if VARIANTS[n][1] == "segmenter"}
    if len(inputs) != 1:
        raise RuntimeError("the segmenter runs disagree on the 2-D input's scores (non-deterministic segmenter?)")
    scored = {"2d": sem["3d_fusion"]["input_2d"]} | {n: sem[n]["field_3d"] for n in VARIANTS}
    first = sem["3d_fusion"]
    print(f"\nsemantics on {len(first['frames'])} frames {first['frames']} at {first['resolution']} "
          f"({first['pixels']} pixels), field rendered at the ground-truth poses")
    print(f"{'':38s} {'Acc.':>7s} {'Avg.Acc.':>9s} {'mIoU':>7s} {'fwIoU':>7s} {'hit':>6s} {'run s':>7s}")
    for key, label in ROWS:
        m = scored[key]
        hit = f"{m['surface_hit_fraction']:6.3f}" if "surface_hit_fraction" in m else " " * 6
        secs = f"{runs[key]['seconds']:7.1f}" if key in runs else " " * 7
        print(f"{label:38s} {100 * m['total_accuracy']:7.2f} {100 * m['mean_class_accuracy']:9.2f} "
              f"{100 * m['miou']:7.2f} {100 * m['fwiou']:7.2f} {hit} {secs}")
    print("per-class IoU (2-D input -> 3-D field with fusion):")
    for cls, iou in scored["2d"]["class_iou"].items():
        after = scored["3d_fusion"]["class_iou"][cls]
        print(f"  {cls:10s} {_iou(iou)} -> {_iou(after)}")
    out = {"bench": "semantic_slam", "input": model.name if a.input == "onnx" else "noisy ground truth", "seed": a.seed, "size": f"{width}x{height}",
           "frames": a.frames, "fps": a.fps, "eval_frames": first["frames"], "eval_resolution": first["resolution"],
           "eval_pixels": first["pixels"], "poses": "ground truth (--gt-poses)"}
    for key, _ in ROWS:
        for short, long in FIGURES:
            out[f"{short}_{key}"] = scored[key][long]
    out |= {"hit_fraction_3d_fusion": scored["3d_fusion"]["surface_hit_fraction"],
            "field_minus_input_miou": round(scored["3d_fusion"]["miou"] - scored["2d"]["miou"], 4),
            "fusion_minus_no_fusion_miou": round(scored["3d_fusion"]["miou"] - scored["3d_no_fusion"]["miou"], 4),
            "confidence_minus_uniform_weights_miou": round(scored["3d_fusion"]["miou"] - scored["3d_uniform_weights"]["miou"], 4),
            "seconds_per_run": {n: round(r["seconds"], 1) for n, r in runs.items()},
            "seconds": round(seconds, 1),
            "load_average_1min_start": round(load_start, 2), "load_average_1min_end": round(os.getloadavg()[0], 2)}
    print(json.dumps(out))
    record_result("semantic_slam", out, p, a, lab=["CPU-light mapping config", *small_image(width, height)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
