"""The shipped segmenter (models/nis_segmenter.*): loads, fits the size limit, and its recorded
held-out scores belong to this file and beat chance clearly for every class."""

import json
from pathlib import Path

import numpy as np
import pytest

from nis_slam_core.segmentation import OnnxSegmenter, SegmenterConfig, load_label_map

MODEL = Path(__file__).resolve().parents[3] / "models" / "nis_segmenter.onnx"
SCORES = json.loads(MODEL.with_suffix(".scores.json").read_text())
HELD_OUT = [k for k in ("held_out", "held_out_benchmark_scenes") if k in SCORES]


def test_shipped_model_loads_and_segments():
    assert MODEL.stat().st_size <= 20 * 1024 * 1024
    labels = load_label_map(MODEL.with_suffix(".labels.yaml"))
    seg = OnnxSegmenter(MODEL, labels, SegmenterConfig(num_threads=1))
    assert seg.label_map.names == tuple(SCORES["classes"]) and len(SCORES["classes"]) == 11
    out = seg.segment(np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8))
    assert out.labels.shape == (240, 320) and out.labels.max() < 11
    assert out.probabilities.shape == (240, 320, 11)


def test_scores_describe_this_file():
    assert SCORES["model"] == MODEL.name and SCORES["size_bytes"] == MODEL.stat().st_size
    trained = set(SCORES["data"]["train_seeds"])
    for key in HELD_OUT:
        assert not trained & set(SCORES[key]["seeds"]), key


@pytest.mark.parametrize("key", HELD_OUT)
def test_every_class_clearly_above_chance_on_held_out_scenes(key):
    per_class = SCORES[key]["per_class"]
    assert set(per_class) <= set(SCORES["classes"]) and len(per_class) >= 9
    for name, c in per_class.items():
        assert c["iou"] >= 3 * c["chance_iou"], (key, name, c)
    assert SCORES[key]["miou"] > 0.5
