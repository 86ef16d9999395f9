"""`nis-slam run --segmenter`: the shipped ONNX model drives the semantics, 2-D vs 3-D scored."""

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from nis_slam_core.cli import main
from nis_slam_core.datasets import open_sequence
from nis_slam_core.eval.semantic import semantic_metrics
from nis_slam_core.segmentation import OnnxSegmenter, load_label_map
from nis_slam_core.synthetic import generate_scene

MODEL = Path(__file__).resolve().parents[2] / "models" / "nis_segmenter.onnx"
TINY = {
    "encoding": {"log2_hashmap_size": 12},
    "mapping": {"iterations": 8, "first_frame_iterations": 40, "rays": 256, "rays_per_keyframe": 256,
                "keyframe_every": 3, "mesh_voxel_size": 0.1},
    "render": {"n_uniform": 16, "n_surface": 8},
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    generate_scene(root / "room", seed=3, n_frames=6, width=80, height=60, room_size=(4, 3.5, 2.6), progress=False)
    cfg = root / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    return root / "room", cfg


def test_segmenter_run_scores_2d_input_and_3d_field(scene, tmp_path):
    room, cfg = scene
    out = tmp_path / "out"
    assert main(["run", str(room), "--out", str(out), "--config", str(cfg), "--gt-poses",
                 "--segmenter", str(MODEL), "--semantic-eval-frames", "2"]) == 0
    for name in ("trajectory.txt", "map.npz", "mesh.ply", "semantic_mesh.ply", "config.yaml", "trajectory.png"):
        assert (out / name).is_file(), name
    sem = json.loads((out / "metrics.json").read_text())["semantic"]
    assert sem["frames"] == [0, 5] and sem["resolution"] == "80x60" and sem["poses"] == "ground truth"
    for part in ("input_2d", "field_3d"):
        for key in ("miou", "total_accuracy", "mean_class_accuracy", "fwiou"):
            assert 0.0 <= sem[part][key] <= 1.0, (part, key)
    assert sem["field_3d"]["surface_hit_fraction"] > 0.5
    # the 2-D figure is the shipped model's labels against the ground truth on valid-depth pixels
    seq = open_sequence(room)
    seg = OnnxSegmenter(MODEL, load_label_map(MODEL.with_suffix(".labels.yaml")))
    preds, gts = [], []
    for i in sem["frames"]:
        f = seq[i]
        preds.append(seg.segment(f.color).labels.astype(np.int64))
        gts.append(np.where(f.depth > 0, f.labels_gt, 255))
    m = semantic_metrics(preds, gts, len(seq.class_names))
    assert sem["pixels"] == m.num_pixels and sem["input_2d"]["miou"] == pytest.approx(m.miou, abs=1e-4)
    picture = cv2.imread(str(out / "semantic_views.png"))
    assert picture is not None and picture.shape == (22 + 2 * 180, 4 * 240, 3)  # title + 2 frames


def test_segmenter_errors(scene, tmp_path, caplog):
    room, cfg = scene
    base = ["run", str(room), "--out", str(tmp_path / "o"), "--config", str(cfg)]
    caplog.set_level(logging.ERROR)
    assert main(base + ["--segmenter", str(MODEL), "--labels-dir", str(room / "labels")]) == 2
    assert "mutually exclusive" in caplog.text
    caplog.clear()
    assert main(base + ["--segmenter", str(tmp_path / "missing.onnx")]) == 2
    assert "missing.onnx" in caplog.text and "not found" in caplog.text
    caplog.clear()
    other = tmp_path / "other.yaml"  # 11 classes, as the model outputs, but not the scene's
    other.write_text(yaml.safe_dump({"classes": [{"name": f"c{i}"} for i in range(11)]}))
    assert main(base + ["--segmenter", str(MODEL), "--classes", str(other)]) == 2
    assert "not the dataset's ground-truth classes" in caplog.text
    caplog.clear()
    few = tmp_path / "few.yaml"
    few.write_text(yaml.safe_dump(["wall", "floor"]))
    assert main(base + ["--segmenter", str(MODEL), "--classes", str(few)]) == 2
    assert "model outputs 11 classes but the label map has 2" in caplog.text
    caplog.clear()
    assert main(base + ["--segmenter", str(MODEL), "--semantic-eval-frames", "-1"]) == 2
    assert "--semantic-eval-frames must be >= 0" in caplog.text
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_noisy_labels_run_scores_the_noisy_input(scene, tmp_path, caplog):
    """--noisy-labels: the ground truth with NoisySegmenter's errors drives the semantics; its
    2-D score is that of the same noise recomputed independently."""
    from nis_slam_core.segmentation.noisy import NoiseConfig, NoisySegmenter

    room, cfg = scene
    out = tmp_path / "noisy"
    assert main(["run", str(room), "--out", str(out), "--config", str(cfg), "--gt-poses", "--noisy-labels",
                 "--semantic-eval-frames", "2"]) == 0
    sem = json.loads((out / "metrics.json").read_text())["semantic"]
    seq = open_sequence(room)
    noisy = NoisySegmenter(len(seq.class_names), NoiseConfig(seed=0))
    preds = [noisy.segment(seq[i].labels_gt, i).labels.astype(np.int64) for i in sem["frames"]]
    gts = [np.where(seq[i].depth > 0, seq[i].labels_gt, 255) for i in sem["frames"]]
    m = semantic_metrics(preds, gts, len(seq.class_names))
    assert sem["input_2d"]["miou"] == pytest.approx(m.miou, abs=1e-4) and m.miou < 1.0
    caplog.set_level(logging.ERROR)
    assert main(["run", str(room), "--out", str(tmp_path / "o"), "--noisy-labels", "--segmenter", str(MODEL)]) == 2
    assert "mutually exclusive" in caplog.text
