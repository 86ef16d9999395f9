"""Label map files: load, save, mapping matrix, colours."""

import numpy as np

from nis_slam_core.segmentation import default_palette, load_label_map, save_label_map

TEXT = """\
classes:
  - name: floor
    color: [10, 20, 30]
  - name: wall
model_classes:
  - {name: rug, slam_class: floor}
  - {name: brick, slam_class: wall}
  - {name: tiles, slam_class: floor}
"""


def test_load_save_round_trip(tmp_path):
    path = tmp_path / "labels.yaml"
    path.write_text(TEXT)
    lm = load_label_map(path)
    assert lm.names == ("floor", "wall") and lm.n_classes == 2 and lm.n_model_classes == 3
    assert lm.colors.tolist() == [[10, 20, 30], default_palette(2)[1].tolist()]
    np.testing.assert_array_equal(lm.mapping_matrix(), [[1, 0], [0, 1], [1, 0]])
    save_label_map(lm, tmp_path / "again.yaml")
    again = load_label_map(tmp_path / "again.yaml")
    assert again.names == lm.names and again.model_names == lm.model_names
    np.testing.assert_array_equal(again.colors, lm.colors)
    np.testing.assert_array_equal(again.model_to_slam, lm.model_to_slam)


def test_one_to_one_and_colorize(tmp_path):
    path = tmp_path / "l.yaml"
    path.write_text("classes:\n  - {name: a, color: [255, 0, 0]}\n  - {name: b, color: [0, 0, 255]}\n")
    lm = load_label_map(path)
    assert lm.mapping_matrix() is None and lm.n_model_classes == 2
    rgb = lm.colorize(np.array([[0, 1, 7]], np.uint16))
    assert rgb.tolist() == [[[255, 0, 0], [0, 0, 255], [0, 0, 0]]]


def test_palette_distinct():
    p = default_palette(64)
    assert len({tuple(c) for c in p}) == 64
