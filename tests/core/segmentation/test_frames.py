"""Labelled frames from a synthetic-scene folder, and evaluation of a segmenter on them."""

import cv2
import numpy as np
import pytest
import yaml

from nis_slam_core.segmentation.frames import evaluate, load_scene_frames
from nis_slam_core.segmentation.result import SegmentationResult


def write_scene(root, labels_per_frame, names=("wall", "floor", "chair")):
    """A minimal scene folder in the layout nis_slam_core.datasets.SyntheticSequence reads."""
    n, (h, w) = len(labels_per_frame), labels_per_frame[0].shape
    for sub in ("rgb", "depth", "labels"):
        (root / sub).mkdir(parents=True)
    meta = {
        "format": "nis_slam_synthetic", "version": 1, "n_frames": n, "depth_scale": 5000.0,
        "camera": {"fx": 20.0, "fy": 20.0, "cx": w / 2 - 0.5, "cy": h / 2 - 0.5, "width": w, "height": h},
        "classes": [{"id": i, "name": c, "color": [i * 40, 0, 0]} for i, c in enumerate(names)],
        "room": {"bounds": [[-1, -1, 0], [1, 1, 2]]},
    }
    (root / "scene.yaml").write_text(yaml.safe_dump(meta))
    (root / "poses.txt").write_text("".join(f"{i / 30:.6f} 0 0 0 0 0 0 1\n" for i in range(n)))
    for i, lab in enumerate(labels_per_frame):
        rgb = np.stack([lab * 80, lab * 40, 255 - lab * 60], -1).astype(np.uint8)
        cv2.imwrite(str(root / f"rgb/{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"depth/{i:06d}.png"), np.full((h, w), 5000, np.uint16))
        cv2.imwrite(str(root / f"labels/{i:06d}.png"), lab.astype(np.uint8))
    return root


class Oracle:
    """Stands in for OnnxSegmenter: answers from a lookup of the image's colour."""

    def segment(self, image):
        labels = (image[..., 0] // 80).astype(np.uint16)
        labels[:, 0] = 2  # one wrong column
        return SegmentationResult(labels, np.ones(labels.shape, np.float32), None)


def test_load_and_evaluate(tmp_path):
    lab = np.zeros((12, 16), np.uint8)
    lab[6:, :] = 1
    lab[2:5, 4:9] = 2
    lab[0, 0] = 255  # void
    scene = write_scene(tmp_path / "s", [lab, lab[:, ::-1].copy(), lab])
    frames = load_scene_frames([scene], every=2)
    assert frames.images.shape == (2, 12, 16, 3) and frames.labels.shape == (2, 12, 16)
    assert frames.class_names == ("wall", "floor", "chair") and frames.labels[0, 0, 0] == 255
    small = load_scene_frames([scene], size=(6, 8))
    assert small.images.shape == (3, 6, 8, 3) and set(np.unique(small.labels)) <= {0, 1, 2, 255}
    s = evaluate(Oracle(), frames)
    valid = 2 * (12 * 16 - 1)
    wrong = 2 * 11  # column 0 is predicted "chair": 11 non-void pixels in each of the 2 frames
    assert s["frames"] == 2 and s["pixels"] == valid
    assert s["pixel_accuracy"] == pytest.approx(1 - wrong / valid)
    assert 0 < s["per_class"]["chair"]["iou"] < 1 and s["per_class"]["floor"]["iou"] < 1


def test_scenes_with_other_classes_refused(tmp_path):
    lab = np.zeros((4, 4), np.uint8)
    a = write_scene(tmp_path / "a", [lab])
    b = write_scene(tmp_path / "b", [lab], names=("wall", "floor", "sofa"))
    with pytest.raises(ValueError, match="differ"):
        load_scene_frames([a, b])
