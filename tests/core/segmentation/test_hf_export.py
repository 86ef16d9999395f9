"""Round trip: a tiny random transformers Mask2Former -> scripts/export_mask2former.py -> onnxruntime."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nis_slam_core.segmentation import OnnxSegmenter, load_label_map, preprocess
from nis_slam_core.segmentation.postprocess import mask2former_probabilities, resize_probabilities

ROOT = Path(__file__).resolve().parents[3]
NAMES = ["floor", "wall", "chair", "table"]
MEAN, STD = [0.5, 0.45, 0.4], [0.2, 0.25, 0.3]


def _tiny_mask2former():
    from transformers import Mask2FormerConfig, Mask2FormerForUniversalSegmentation, SwinConfig

    swin = SwinConfig(
        image_size=64, patch_size=4, embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 2, 2],
        window_size=4, out_features=["stage1", "stage2", "stage3", "stage4"],
    )
    cfg = Mask2FormerConfig(
        backbone_config=swin, feature_size=32, mask_feature_size=32, hidden_dim=32,
        encoder_feedforward_dim=64, encoder_layers=1, decoder_layers=2, num_attention_heads=2,
        dim_feedforward=64, num_queries=6, num_labels=len(NAMES),
        id2label=dict(enumerate(NAMES)), label2id={n: i for i, n in enumerate(NAMES)},
    )
    torch.manual_seed(0)
    model = Mask2FormerForUniversalSegmentation(cfg).eval()
    with torch.no_grad():  # make the random model decisive, so labels do not hinge on ties
        model.class_predictor.weight.mul_(30.0)
        for param in model.model.transformer_module.decoder.mask_predictor.mask_embedder.parameters():
            param.mul_(4.0)
    return model


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("hf")
    model = _tiny_mask2former()
    model.save_pretrained(tmp / "tiny")
    (tmp / "tiny" / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": MEAN, "image_std": STD, "rescale_factor": 1 / 255, "do_normalize": True})
    )
    spec = importlib.util.spec_from_file_location("export_mask2former", ROOT / "scripts" / "export_mask2former.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp / "tiny.onnx"
    rc = script.main(["--model", str(tmp / "tiny"), "--out", str(out), "--height", "64", "--width", "96", "--threads", "1"])
    return rc, model, out


def test_export_script_round_trip(exported, capsys):
    rc, _, out = exported
    assert rc == 0 and out.is_file()
    assert load_label_map(out.with_suffix(".labels.yaml")).names == tuple(NAMES)


def test_onnxruntime_equals_torch(exported):
    _, model, out = exported
    seg = OnnxSegmenter(out, load_label_map(out.with_suffix(".labels.yaml")))
    assert seg.output_format == "mask2former" and seg.n_model_classes == len(NAMES)
    assert seg.input_size((50, 80)) == (64, 96)
    np.testing.assert_allclose(seg.mean, MEAN) and np.testing.assert_allclose(seg.std, STD)
    img = np.random.default_rng(0).integers(0, 256, (50, 80, 3), dtype=np.uint8)
    x = preprocess(img, (64, 96), tuple(MEAN), tuple(STD))
    got_c, got_m = seg.session.run(None, {"pixel_values": x})
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(x))
    assert got_c.shape == (1, 6, len(NAMES) + 1) and got_m.shape == (1, 6, 16, 24)
    np.testing.assert_allclose(got_c, ref.class_queries_logits.numpy(), atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(got_m, ref.masks_queries_logits.numpy(), atol=1e-4, rtol=1e-4)


def test_project_postprocessing_on_export(exported):
    _, model, out = exported
    seg = OnnxSegmenter(out)
    img = np.random.default_rng(1).integers(0, 256, (50, 80, 3), dtype=np.uint8)
    res = seg.segment(img)
    assert res.labels.shape == (50, 80) and res.probabilities.shape == (50, 80, len(NAMES))
    np.testing.assert_allclose(res.probabilities.sum(-1), 1.0, atol=1e-5)
    x = torch.from_numpy(preprocess(img, (64, 96), tuple(MEAN), tuple(STD)))
    with torch.no_grad():
        ref = model(pixel_values=x)
    p = mask2former_probabilities(ref.class_queries_logits[0].numpy(), ref.masks_queries_logits[0].numpy())
    np.testing.assert_allclose(res.probabilities, resize_probabilities(p, (50, 80)), atol=1e-4)
    # transformers' own semantic post-processing (upsamples logits first) agrees on most pixels
    from transformers.models.mask2former.image_processing_pil_mask2former import Mask2FormerImageProcessorPil

    hf = Mask2FormerImageProcessorPil().post_process_semantic_segmentation(ref, target_sizes=[(50, 80)])[0]
    agree = float((hf.numpy() == res.labels).mean())
    assert agree > 0.9, agree
    assert len(np.unique(res.labels)) >= 2  # the decisive random model is not constant
