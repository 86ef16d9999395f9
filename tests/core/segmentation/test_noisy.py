"""The noisy segmenter made from ground truth: its errors are where and how large they should be."""

import numpy as np
import pytest

from nis_slam_core.segmentation.noisy import NoiseConfig, NoisySegmenter


def scene_labels() -> np.ndarray:
    """[120, 160] labels: class 0 background, four rectangles of classes 1-4, a void strip."""
    lab = np.zeros((120, 160), np.int32)
    lab[10:60, 10:70], lab[20:100, 90:150], lab[70:110, 20:60], lab[65:80, 70:85] = 1, 2, 3, 4
    lab[:, :3] = 255
    return lab


def test_errors_concentrate_at_edges_and_confidence_says_so():
    gt = scene_labels()
    seg = NoisySegmenter(5, NoiseConfig(confusion=0.0, blob_fraction=0.0, seed=1))
    res = seg.segment(gt, 0)
    valid = gt < 5
    wrong = (res.labels != gt) & valid
    assert 0.0 < wrong.mean() < 0.2
    edge = np.zeros_like(valid)
    edge[:, 1:] |= gt[:, 1:] != gt[:, :-1]
    edge[1:, :] |= gt[1:, :] != gt[:-1, :]
    near_edge = np.zeros_like(valid)
    for dy in range(-4, 5):
        for dx in range(-4, 5):
            near_edge |= np.roll(edge, (dy, dx), axis=(0, 1))
    assert not (wrong & ~near_edge).any()  # boundary noise only within the band
    assert res.confidence[wrong].max() < res.confidence[valid & ~near_edge].min()
    assert np.all(res.labels[~valid] == 255) and np.all(res.confidence[~valid] == 0)


def test_per_view_confusions_differ_between_views_and_repeat_per_seed():
    gt = scene_labels()
    seg = NoisySegmenter(5, NoiseConfig(confusion=0.5, boundary_width=0, blob_fraction=0.0, seed=3))
    views = [seg.segment(gt, i).labels for i in range(12)]
    wrong = [float(((v != gt) & (gt < 5)).mean()) for v in views]
    assert min(wrong) < max(wrong) and max(wrong) > 0.1  # some views confuse whole classes
    np.testing.assert_array_equal(seg.segment(gt, 5).labels, views[5])
    other = NoisySegmenter(5, NoiseConfig(confusion=0.5, boundary_width=0, blob_fraction=0.0, seed=4))
    assert any(not np.array_equal(other.segment(gt, i).labels, views[i]) for i in range(12))
    # a majority vote over the views undoes most confusions: what multi-view fusion relies on
    votes = np.stack([np.eye(5)[np.where(v < 5, v, 0)] for v in views]).sum(0).argmax(-1)
    assert ((votes != gt) & (gt < 5)).mean() < 0.5 * np.mean(wrong)


def test_probabilities_are_normalised_and_downsampled():
    gt = scene_labels()
    res = NoisySegmenter(5, NoiseConfig(seed=2), probabilities_downsample=4).segment(gt, 7)
    assert res.probabilities.shape == (30, 40, 5)
    sums = res.probabilities.sum(-1)
    inside = sums[:, 1:]  # the first column of cells overlaps the void strip
    np.testing.assert_allclose(inside, 1.0, atol=1e-5)
    full = NoisySegmenter(5, NoiseConfig(seed=2)).segment(gt, 7)
    picked = np.take_along_axis(full.probabilities, np.where(gt < 5, full.labels, 0)[..., None].astype(np.int64), -1)[..., 0]
    np.testing.assert_allclose(picked[gt < 5], full.confidence[gt < 5])


def test_bad_arguments():
    with pytest.raises(ValueError):
        NoiseConfig(confusion=1.5)
    with pytest.raises(ValueError):
        NoisySegmenter(1)
    with pytest.raises(ValueError):
        NoisySegmenter(5).segment(np.zeros((4, 4, 3), np.int32), 0)
