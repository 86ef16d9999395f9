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
    """Optimisation settings. Training stops at ``steps``, or earlier at ``cpu_budget_s`` seconds
    of this process's CPU time (all threads together) or at ``wall_budget_s`` where these are
    set; the cosine learning-rate schedule follows whichever is furthest along. Without budgets
    (the default) a run is a fixed number of steps and so the same on any machine."""

    steps: int = 3600
    cpu_budget_s: float | None = None
    wall_budget_s: float | None = None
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
    class_balance: float = 0.5  # class weights (median frequency / frequency) ** this; 0 = none
    rare_sampling: float = 0.5  # share of frames drawn with weight sum_c 1 / frames-with-c
    crop: tuple[int, int] = (192, 256)  # (h, w) of the training crops
    scale_range: tuple[float, float] = (0.8, 1.6)  # random rescale of the frame before cropping
    log_every: int = 50


# --- data ------------------------------------------------------------------------------
def augment(
    image: np.ndarray,
    labels: np.ndarray,
    rng: np.random.Generator,
    crop: tuple[int, int],
    scale_range: tuple[float, float] = (0.8, 1.6),
) -> tuple[np.ndarray, np.ndarray]:
    """Random flip, rescale + crop to ``crop`` (h, w) and colour jitter.

    image [H, W, 3] uint8, labels [H, W] uint8 -> [h, w, 3] uint8, [h, w] uint8. The source
    window is ``crop / scale`` (clamped to the frame), resized to ``crop``.
    """
    h, w = labels.shape
    if rng.random() < 0.5:
        image, labels = image[:, ::-1], labels[:, ::-1]
    s = rng.uniform(*scale_range)
    ch, cw = min(h, int(round(crop[0] / s))), min(w, int(round(crop[1] / s)))
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    size = (crop[1], crop[0])
    image = cv2.resize(np.ascontiguousarray(image[y0 : y0 + ch, x0 : x0 + cw]), size, interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(np.ascontiguousarray(labels[y0 : y0 + ch, x0 : x0 + cw]), size, interpolation=cv2.INTER_NEAREST)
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


def _match_costs(logits: torch.Tensor, targets: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise costs of mask logits [B, Q, N] against soft targets [B, C, N] with pixel
    weights [B, N]: weighted BCE and dice, each [B, Q, C]."""
    w = weight[:, None]
    wsum = weight.sum(-1).clamp_min(1e-6)[:, None, None]
    t_t = targets.transpose(1, 2)
    bce = ((F.softplus(-logits) * w) @ t_t + (F.softplus(logits) * w) @ (1 - t_t)) / wsum
    p = logits.sigmoid() * w
    dice = 1 - (2 * p @ t_t + 1) / (p.sum(-1)[..., None] + (targets * w).sum(-1)[:, None] + 1)
    return bce, dice


def set_loss(
    class_logits: torch.Tensor,
    mask_logits: torch.Tensor,
    frac: torch.Tensor,
    vfrac: torch.Tensor,
    cfg: TrainConfig,
    class_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Matched Mask2Former loss of one decoder output: [B, Q, C+1], [B, Q, h, w] logits against
    class-area fractions [B, C, h, w] with valid fractions [B, h, w]. ``class_weights`` [C]
    weight the class cross-entropy (default 1; the no-object class gets ``no_object_weight``)."""
    b, q, c1 = class_logits.shape
    n_classes = c1 - 1
    logits = mask_logits.flatten(2)  # [B, Q, N]
    w = vfrac.flatten(1)  # [B, N]
    area = frac.flatten(2)
    tgt = area / w.clamp_min(1e-6)[:, None]  # class share of the valid pixels, [B, C, N]
    present = area.sum(-1) > 0  # [B, C]
    with torch.no_grad():
        bce, dice = _match_costs(logits, tgt, w)
        prob = class_logits.softmax(-1)[..., :n_classes]
        cost = -cfg.class_weight * prob + cfg.mask_weight * bce + cfg.dice_weight * dice
    bi, qi, ti = [], [], []
    for i in range(b):
        cols = torch.nonzero(present[i]).flatten()
        if cols.numel() == 0:
            continue
        rows, picked = linear_sum_assignment(cost[i][:, cols].numpy())
        bi.append(torch.full((len(rows),), i, dtype=torch.long))
        qi.append(torch.from_numpy(rows).long())
        ti.append(cols[torch.from_numpy(picked).long()])
    cls_target = torch.full((b, q), n_classes, dtype=torch.long)
    weights = torch.ones(c1)
    if class_weights is not None:
        weights[:-1] = class_weights
    weights[-1] = cfg.no_object_weight
    if not bi:
        return cfg.class_weight * F.cross_entropy(class_logits.reshape(-1, c1), cls_target.reshape(-1), weight=weights)
    bi_t, qi_t, ti_t = torch.cat(bi), torch.cat(qi), torch.cat(ti)
    cls_target[bi_t, qi_t] = ti_t
    loss = cfg.class_weight * F.cross_entropy(class_logits.reshape(-1, c1), cls_target.reshape(-1), weight=weights)
    lm, tm, wm = logits[bi_t, qi_t], tgt[bi_t, ti_t], w[bi_t]  # matched pairs, [M, N]
    bce_m = (F.binary_cross_entropy_with_logits(lm, tm, reduction="none") * wm).sum(-1) / wm.sum(-1).clamp_min(1e-6)
    pm = lm.sigmoid() * wm
    dice_m = 1 - (2 * (pm * tm).sum(-1) + 1) / (pm.sum(-1) + (tm * wm).sum(-1) + 1)
    return loss + cfg.mask_weight * bce_m.mean() + cfg.dice_weight * dice_m.mean()


def class_weights(labels: np.ndarray, n_classes: int, power: float) -> torch.Tensor:
    """[C] weights (median pixel frequency / frequency) ** power, from labels [N, H, W] (VOID
    ignored); classes that never occur get the largest weight of those that do."""
    counts = np.bincount(labels[labels != VOID].ravel(), minlength=n_classes)[:n_classes].astype(np.float64)
    seen = counts > 0
    w = np.ones(n_classes)
    if seen.any() and power > 0:
        w[seen] = (np.median(counts[seen]) / counts[seen]) ** power
        w[~seen] = w[seen].max()
    return torch.tensor(w, dtype=torch.float32)


def frame_sampling_weights(labels: np.ndarray, n_classes: int, rare_share: float) -> np.ndarray:
    """[N] probabilities: ``1 - rare_share`` uniform, ``rare_share`` proportional to the sum over
    the classes in a frame of 1 / (number of frames showing that class)."""
    present = np.stack([np.bincount(lab[lab != VOID].ravel(), minlength=n_classes)[:n_classes] > 0 for lab in labels])
    per_class = 1.0 / np.maximum(present.sum(0), 1)
    rare = (present * per_class).sum(1)
    rare = rare / rare.sum() if rare.sum() > 0 else np.full(len(labels), 1 / len(labels))
    return (1 - rare_share) / len(labels) + rare_share * rare


def total_loss(
    model: TinyMask2Former,
    x: torch.Tensor,
    labels: torch.Tensor,
    cfg: TrainConfig,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Deeply supervised matched loss + semantic pixel NLL for a batch x [B, 3, H, W], labels
    [B, H, W]; ``weights`` [C] are per-class loss weights (None = all 1)."""
    preds = model.forward_all(x)
    n_classes = model.cfg.n_classes
    frac, vfrac = mask_targets(labels, n_classes, preds[-1][1].shape[-2:])
    loss = sum(set_loss(c, m, frac, vfrac, cfg, weights) for c, m in preds)
    if cfg.semantic_weight > 0:
        p = semantic_probabilities(*preds[-1])
        p = F.interpolate(p, size=labels.shape[-2:], mode="bilinear", align_corners=False)
        nll = F.nll_loss(torch.log(p.clamp_min(1e-6)), labels.long(), weight=weights, ignore_index=VOID)
        loss = loss + cfg.semantic_weight * nll
    return loss


# --- loop -------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainResult:
    """steps: optimiser steps done; seconds: wall time; cpu_seconds: process CPU time;
    history: (step, wall seconds, smoothed loss) every ``log_every`` steps and at the end."""

    steps: int
    seconds: float
    cpu_seconds: float
    history: list[tuple[int, float, float]]


def train(model: TinyMask2Former, images: np.ndarray, labels: np.ndarray, cfg: TrainConfig) -> TrainResult:
    """Train in place on frames images [N, H, W, 3] uint8, labels [N, H, W] uint8 (VOID = 255)."""
    if images.ndim != 4 or images.shape[:3] != labels.shape or images.shape[-1] != 3:
        raise ValueError(f"images {images.shape} and labels {labels.shape} do not pair up as [N,H,W,3]/[N,H,W]")
    rng = np.random.default_rng(cfg.seed)
    n_classes = model.cfg.n_classes
    weights = class_weights(labels, n_classes, cfg.class_balance)
    sampling = frame_sampling_weights(labels, n_classes, cfg.rare_sampling)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    model.train()
    history: list[tuple[int, float, float]] = []
    start, cpu_start = time.monotonic(), time.process_time()
    running = None
    step = 0
    for step in range(cfg.steps):
        wall, cpu = time.monotonic() - start, time.process_time() - cpu_start
        progress = max(
            step / cfg.steps, cpu / (cfg.cpu_budget_s or math.inf), wall / (cfg.wall_budget_s or math.inf)
        )
        if progress >= 1.0:
            break
        lr = cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps) * 0.5 * (1 + math.cos(math.pi * progress))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = rng.choice(len(images), size=cfg.batch_size, p=sampling)
        batch = [augment(images[i], labels[i], rng, cfg.crop, cfg.scale_range) for i in idx]
        x = to_tensor(np.stack([b[0] for b in batch]))
        y = torch.from_numpy(np.stack([b[1] for b in batch]))
        loss = total_loss(model, x, y, cfg, weights)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        running = loss.item() if running is None else 0.9 * running + 0.1 * loss.item()
        if step % cfg.log_every == 0:
            history.append((step, round(time.monotonic() - start, 1), round(running, 4)))
            log.info("step %d  %.0fs  loss %.4f  lr %.2e", step, time.monotonic() - start, running, lr)
    else:
        step = cfg.steps
    seconds, cpu = time.monotonic() - start, time.process_time() - cpu_start
    if running is not None:
        history.append((step, round(seconds, 1), round(running, 4)))
    model.eval()
    return TrainResult(steps=step, seconds=seconds, cpu_seconds=cpu, history=history)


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
