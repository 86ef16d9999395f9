#!/usr/bin/env python3
"""Export a Hugging Face Mask2Former (Mask2FormerForUniversalSegmentation) to ONNX.

    .venv/bin/python scripts/export_mask2former.py --model facebook/mask2former-swin-tiny-ade-semantic \
        --out models/m2f_ade_480x640.onnx --height 480 --width 640

``--model`` is a hub name (needs network or the local HF cache) or a directory written by
``save_pretrained``. Writes the ONNX file (normalisation and class names in its metadata) and a
label map YAML beside it, then checks onnxruntime against torch on a random input.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from nis_slam_core.segmentation.hf_export import export_mask2former, load_mask2former, normalisation_of


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="hub name or save_pretrained directory")
    p.add_argument("--out", required=True, help="output .onnx file")
    p.add_argument("--height", type=int, required=True, help="fixed input height (multiple of 32)")
    p.add_argument("--width", type=int, required=True, help="fixed input width (multiple of 32)")
    p.add_argument("--labels-out", default=None, help="label map YAML (default: OUT with .labels.yaml)")
    p.add_argument("--opset", type=int, default=18)
    p.add_argument("--atol", type=float, default=1e-3, help="largest allowed |onnxruntime - torch|")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-torch check")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        model = load_mask2former(a.model)
    except OSError as exc:
        print(f"error: cannot load Mask2Former {a.model!r}: {exc}", file=sys.stderr)
        return 2
    mean, std = normalisation_of(a.model)
    rep = export_mask2former(
        model, a.out, a.height, a.width, mean, std, a.labels_out, opset=a.opset, check=not a.no_check
    )
    summary = {
        "onnx": str(rep.onnx_path),
        "labels": str(rep.labels_path),
        "classes": len(rep.class_names),
        "input": [1, 3, a.height, a.width],
        "max_abs_diff_class_logits": rep.max_abs_diff_class,
        "max_abs_diff_mask_logits": rep.max_abs_diff_mask,
    }
    print(json.dumps(summary))
    bad = [d for d in (rep.max_abs_diff_class, rep.max_abs_diff_mask) if d is not None and d > a.atol]
    if bad:
        print(f"error: onnxruntime differs from torch by {max(bad):.3g} > {a.atol}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
