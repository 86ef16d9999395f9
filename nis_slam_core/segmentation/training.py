"""Training of :class:`TinyMask2Former` on labelled RGB frames, and its ONNX export.

Loss (Mask2Former's): per image and per decoder output, a Hungarian match between queries and
the ground-truth class masks (cost 2 class + 5 BCE + 5 dice), then class cross-entropy (the
no-object class weighted 0.1) and mask BCE + dice on the matched pairs, summed over the
deeply supervised outputs; plus a pixel NLL on the final semantic probabilities (the exact
quantity the inference post-processing computes). Masks are compared at stride 4 against
area-averaged one-hot targets, ignoring void pixels.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from .config import IMAGENET_MEAN, IMAGENET_STD
from .metadata import ModelMetadata, write_metadata
from .model import TinyMask2Former

log = logging.getLogger(__name__)

VOID = 255


@dataclass
class TrainConfig:
    """Optimisation settings; training stops at ``steps`` or ``time_budget_s``, whichever first
    (the learning-rate schedule follows whichever is further along)."""

    steps: int = 4000
    time_budget_s: float = 840.0
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    seed: int = 0
    class_weight: float = 2.0
    mask_weight: float = 5.0
    dice_weight: float = 5.0
    semantic_weight: float = 1.0
    no_object_weight: float = 0.1
    zoom_max: float = 1.6  # random zoom-in crop factor in [1, zoom_max]
    log_every: int = 50


# --- data ------------------------------------------------------------------------------
def augment(
    image: np.ndarray, labels: np.ndarray, rng: np.random.Generator, zoom_max: float = 1.6
) -> tuple[np.ndarray, np.ndarray]:
    """Random flip, zoom-in crop (resized back to the frame size) and colour jitter.

    image [H, W, 3] uint8, labels [H, W] uint8 -> same shapes and dtypes.
    """
    h, w = labels.shape
    if rng.random() < 0.5:
        image, labels = image[:, ::-1], labels[:, ::-1]
    s = rng.uniform(1.0, zoom_max)
    ch, cw = int(round(h / s)), int(round(w / s))
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    image = cv2.resize(np.ascontiguousarray(image[y0 : y0 + ch, x0 : x0 + cw]), (w, h), interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(np.ascontiguousarray(labels[y0 : y0 + ch, x0 : x0 + cw]), (w, h), interpolation=cv2.INTER_NEAREST)
    x = image.astype(np.float32)
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, size=3)
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.75, 1.25) + mean
    x = x * gain + rng.normal(0.0, 3.0, size=x.shape)
    return np.clip(x, 0, 255).astype(np.uint8), labels


def to_tensor(images: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> torch.Tensor:
    """[B, H, W, 3] uint8 -> [B, 3, H, W] float32, ``(rgb / 255 - mean) / std``."""
    x = torch.from_numpy(images).float().permute(0, 3, 1, 2) / 255.0
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - m) / s


def mask_targets(labels: torch.Tensor, n_classes: int, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, H, W] ids (VOID ignored) -> class-area fractions [B, C, h, w] and valid fraction [B, h, w]."""
    valid = labels != VOID
    onehot = F.one_hot(torch.where(valid, labels, 0).long(), n_classes).permute(0, 3, 1, 2).float()
    onehot = onehot * valid[:, None].float()
    frac = F.adaptive_avg_pool2d(onehot, size)
    vfrac = F.adaptive_avg_pool2d(valid[:, None].float(), size)[:, 0]
    return frac, vfrac


# --- loss -------------------------------------------------------------------------------
def semantic_probabilities(class_logits: torch.Tensor, mask_logits: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`postprocess.mask2former_probabilities`: -> [B, C, h, w]."""
    cls = class_logits.softmax(-1)[..., :-1]
    scores = torch.einsum("bqc,bqhw->bchw", cls, mask_logits.sigmoid())
    return scores / scores.sum(1, keepdim=True).clamp_min(1e-12)


def _pairwise_costs(logits: torch.Tensor, targets: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """logits [Q, N], soft targets [T, N], pixel weights [N] -> BCE and dice costs [Q, T]."""
    wsum = weight.sum().clamp_min(1e-6)
    pos = F.softplus(-logits) * weight
    neg = F.softplus(logits) * weight
    bce = (pos @ targets.T + neg @ (1 - targets).T) / wsum
    p = logits.sigmoid() * weight
    tw = targets * weight
    dice = 1 - (2 * p @ targets.T + 1) / (p.sum(-1)[:, None] + tw.sum(-1)[None] + 1)
    return bce, dice


def set_loss(
    class_logits: torch.Tensor,
    mask_logits: torch.Tensor,
    frac: torch.Tensor,
    vfrac: torch.Tensor,
    cfg: TrainConfig,
) -> torch.Tensor:
    """Matched Mask2Former loss of one decoder output: [B, Q, C+1], [B, Q, h, w] logits against
    class-area fractions [B, C, h, w] with valid fractions [B, h, w]."""
    b, q, c1 = class_logits.shape
    n_classes = c1 - 1
    cls_target = torch.full((b, q), n_classes, dtype=torch.long)
    bce_terms, dice_terms = [], []
    for i in range(b):
        present = torch.nonzero(frac[i].flatten(1).sum(1) > 0).flatten()
        if present.numel() == 0:
            continue
        logits = mask_logits[i].flatten(1)
        tgt = frac[i, present].flatten(1) / vfrac[i].flatten().clamp_min(1e-6)[None]
        w = vfrac[i].flatten()
        with torch.no_grad():
            bce, dice = _pairwise_costs(logits, tgt, w)
            prob = class_logits[i].softmax(-1)[:, present]
            cost = cfg.class_weight * -prob + cfg.mask_weight * bce + cfg.dice_weight * dice
            rows, cols = linear_sum_assignment(cost.numpy())
        rows_t, cols_t = torch.from_numpy(rows), torch.from_numpy(cols)
        cls_target[i, rows_t] = present[cols_t]
        bce_m, dice_m = _pairwise_costs(logits[rows_t], tgt[cols_t], w)
        bce_terms.append(torch.diagonal(bce_m))
        dice_terms.append(torch.diagonal(dice_m))
    weights = torch.ones(c1)
    weights[-1] = cfg.no_object_weight
    loss = cfg.class_weight * F.cross_entropy(class_logits.reshape(-1, c1), cls_target.reshape(-1), weight=weights)
    if bce_terms:
        loss = loss + cfg.mask_weight * torch.cat(bce_terms).mean() + cfg.dice_weight * torch.cat(dice_terms).mean()
    return loss


def total_loss(model: TinyMask2Former, x: torch.Tensor, labels: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """Deeply supervised matched loss + semantic pixel NLL for a batch x [B, 3, H, W], labels [B, H, W]."""
    preds = model.forward_all(x)
    n_classes = model.cfg.n_classes
    frac, vfrac = mask_targets(labels, n_classes, preds[-1][1].shape[-2:])
    loss = sum(set_loss(c, m, frac, vfrac, cfg) for c, m in preds)
    if cfg.semantic_weight > 0:
        p = semantic_probabilities(*preds[-1])
        p = F.interpolate(p, size=labels.shape[-2:], mode="bilinear", align_corners=False)
        nll = F.nll_loss(torch.log(p.clamp_min(1e-6)), labels.long(), ignore_index=VOID)
        loss = loss + cfg.semantic_weight * nll
    return loss


# --- loop -------------------------------------------------------------------------------
def train(
    model: TinyMask2Former,
    images: np.ndarray,
    labels: np.ndarray,
    cfg: TrainConfig,
) -> list[tuple[int, float, float]]:
    """Train in place on frames images [N, H, W, 3] uint8, labels [N, H, W] uint8 (VOID = 255).

    Returns (step, seconds, loss) every ``log_every`` steps.
    """
    if images.ndim != 4 or images.shape[:3] != labels.shape or images.shape[-1] != 3:
        raise ValueError(f"images {images.shape} and labels {labels.shape} do not pair up as [N,H,W,3]/[N,H,W]")
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    model.train()
    history: list[tuple[int, float, float]] = []
    start = time.monotonic()
    running = None
    for step in range(cfg.steps):
        elapsed = time.monotonic() - start
        progress = max(step / cfg.steps, elapsed / cfg.time_budget_s)
        if progress >= 1.0:
            break
        lr = cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps) * 0.5 * (1 + math.cos(math.pi * progress))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = rng.integers(0, len(images), cfg.batch_size)
        batch = [augment(images[i], labels[i], rng, cfg.zoom_max) for i in idx]
        x = to_tensor(np.stack([b[0] for b in batch]))
        y = torch.from_numpy(np.stack([b[1] for b in batch]))
        loss = total_loss(model, x, y, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        running = loss.item() if running is None else 0.9 * running + 0.1 * loss.item()
        if step % cfg.log_every == 0:
            history.append((step, round(time.monotonic() - start, 1), round(running, 4)))
            log.info("step %d  %.0fs  loss %.4f  lr %.2e", step, time.monotonic() - start, running, lr)
    model.eval()
    return history


def export_tiny_mask2former(
    model: TinyMask2Former,
    path: str | Path,
    class_names: tuple[str, ...],
    input_size: tuple[int, int],
    mean: tuple[float, float, float] = IMAGENET_MEAN,
    std: tuple[float, float, float] = IMAGENET_STD,
) -> Path:
    """Export to one ONNX file with dynamic H/W (``input_size`` is the default input size
    recorded in the metadata, with the normalisation and class names)."""
    path = Path(path)
    model = model.eval()
    dims = ({2: torch.export.Dim("h", min=64, max=4096), 3: torch.export.Dim("w", min=64, max=4096)},)
    x = torch.zeros(1, 3, *input_size)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model, (x,), str(path), input_names=["pixel_values"], output_names=["class_logits", "mask_logits"],
            dynamo=True, dynamic_shapes=dims, external_data=False, verbose=False,
        )
    write_metadata(path, ModelMetadata("mask2former", tuple(mean), tuple(std), tuple(class_names), tuple(input_size)))
    return path
