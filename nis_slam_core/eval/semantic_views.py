"""2-D input vs 3-D field: semantic label maps scored on a sequence's evaluation frames.

``nis-slam run`` with 2-D semantics on a sequence with ground-truth labels scores, on the same
frames and the same pixels (:mod:`nis_slam_core.eval.semantic`):

* the **2-D input**: the labels the map was given (the segmenter's argmax at full resolution,
  or the label PNGs), and
* the **3-D field**: labels rendered from the final map with
  :func:`~nis_slam_core.view_render.render_view` (no depth input) at each evaluation frame's
  *ground-truth* pose, so the figure measures the learned field, not tracking (the map is
  anchored to the first ground-truth pose).

Evaluation frames: ``count`` frames spread evenly over the sequence, first and last included.
Pixels: a regular grid of every ``stride``-th full-resolution pixel, ``stride =
ceil(width / max_width)`` (640x480 -> 80x60, 320x240 -> 80x60), restricted to pixels with a
ground-truth label in ``[0, C)`` and valid depth. A pixel where the rendered ray finds no
surface counts as wrong for the 3-D field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import Intrinsics
from .semantic import SemanticMetrics, semantic_metrics


def eval_frame_indices(n_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over ``0..n_frames-1`` (all when fewer)."""
    if n_frames < 1 or count < 1:
        return []
    return sorted({int(i) for i in np.linspace(0, n_frames - 1, min(count, n_frames)).round()})


@dataclass(frozen=True)
class EvalGrid:
    """Every ``stride``-th pixel of ``full`` (offset ``stride // 2``) as an image of its own:
    ``camera`` [w = W // stride, h = H // stride] sees exactly those pixels' rays."""

    full: Intrinsics
    stride: int

    @property
    def camera(self) -> Intrinsics:
        """Intrinsics of the grid image (pixel i is full-resolution pixel stride*i + stride//2)."""
        s, o, f = self.stride, self.stride // 2, self.full
        return Intrinsics(f.fx / s, f.fy / s, (f.cx - o) / s, (f.cy - o) / s, f.width // s, f.height // s)

    def sample(self, image: np.ndarray) -> np.ndarray:
        """The grid pixels [h, w, ...] of a full-resolution image [H, W, ...]."""
        s, o, cam = self.stride, self.stride // 2, self.camera
        if image.shape[:2] != (self.full.height, self.full.width):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, expected {self.full.width}x{self.full.height}")
        return np.ascontiguousarray(image[o::s, o::s][: cam.height, : cam.width])


def eval_grid(camera: Intrinsics, max_width: int = 80) -> EvalGrid:
    """The evaluation grid of ``camera``: at most ``max_width`` pixels wide."""
    return EvalGrid(camera, max(1, math.ceil(camera.width / max_width)))


@dataclass
class EvalView:
    """One evaluation frame on the grid: pose [4,4] ground-truth camera-to-world; color
    [h,w,3] uint8; gt / input_2d / field_3d [h,w] int64 class ids (``ignore`` = none);
    hit [h,w] bool where the rendered ray found a surface."""

    index: int
    pose: np.ndarray
    color: np.ndarray
    gt: np.ndarray
    input_2d: np.ndarray
    field_3d: np.ndarray | None = None
    hit: np.ndarray | None = None


def _metrics_report(m: SemanticMetrics, names: list[str]) -> dict:
    """Fractions in [0,1] rounded to 4 digits; per-class IoU by name (None = undefined)."""
    return {"total_accuracy": round(m.total_accuracy, 4), "mean_class_accuracy": round(m.mean_class_accuracy, 4),
            "miou": round(m.miou, 4), "fwiou": round(m.fwiou, 4),
            "class_iou": {n: None if math.isnan(v) else round(float(v), 4) for n, v in zip(names, m.class_iou)}}


class SemanticEvaluation:
    """Collects the evaluation frames during a run, renders the field at the end, scores both.

    class_names: the map's classes (= the ground truth's); n_frames: frames in the run;
    count: evaluation frames; max_width: grid width bound (pixels)."""

    def __init__(self, camera: Intrinsics, class_names: list[str], n_frames: int, count: int = 10,
                 max_width: int = 80):
        self.grid = eval_grid(camera, max_width)
        self.class_names = list(class_names)
        self.n_classes = len(self.class_names)
        self.ignore = 255 if self.n_classes < 255 else 65535
        self.indices = set(eval_frame_indices(n_frames, count))
        self.views: list[EvalView] = []

    def wants(self, index: int) -> bool:
        """Whether frame ``index`` is an evaluation frame."""
        return index in self.indices

    def _labels(self, labels: np.ndarray) -> np.ndarray:
        lab = self.grid.sample(np.asarray(labels)).astype(np.int64)
        return np.where((lab >= 0) & (lab < self.n_classes), lab, self.ignore)

    def add(self, index: int, color: np.ndarray, depth: np.ndarray, gt_labels: np.ndarray,
            labels_2d: np.ndarray, pose_gt: np.ndarray) -> None:
        """Keep one frame: color [H,W,3] uint8, depth [H,W] metres (0 = invalid), gt_labels and
        labels_2d [H,W] class ids (outside [0, C) = none), pose_gt [4,4] camera-to-world."""
        gt = self._labels(gt_labels)
        d = self.grid.sample(np.asarray(depth, np.float32))
        gt[~(np.isfinite(d) & (d > 0))] = self.ignore
        self.views.append(EvalView(int(index), np.asarray(pose_gt, np.float64), self.grid.sample(color), gt,
                                   self._labels(labels_2d)))

    def render(self, model, progress: bool = True) -> None:
        """Render the field's labels at every kept frame's ground-truth pose (grid camera)."""
        from tqdm import tqdm

        from ..view_render import ViewRenderOptions, render_view

        opts = ViewRenderOptions(color=False, ignore_label=self.ignore)
        for view in tqdm(self.views, desc="semantic evaluation", unit="view", disable=not progress):
            out = render_view(model, view.pose, self.grid.camera, opts)
            view.field_3d, view.hit = out.labels.astype(np.int64), out.hit

    def report(self) -> dict:
        """The ``semantic`` section of metrics.json (after :meth:`render`)."""
        if not self.views or any(v.field_3d is None for v in self.views):
            raise ValueError("nothing to report: add evaluation frames and render them first")
        gts = [v.gt for v in self.views]
        scored = np.concatenate([(g != self.ignore).ravel() for g in gts])
        if not scored.any():
            raise ValueError("no evaluation pixel has a ground-truth label and valid depth")
        m2 = semantic_metrics([v.input_2d for v in self.views], gts, self.n_classes, self.ignore)
        m3 = semantic_metrics([v.field_3d for v in self.views], gts, self.n_classes, self.ignore)
        hit = np.concatenate([v.hit.ravel() for v in self.views])[scored]
        cam = self.grid.camera
        return {"frames": [v.index for v in self.views], "resolution": f"{cam.width}x{cam.height}",
                "stride": self.grid.stride, "pixels": m2.num_pixels, "poses": "ground truth",
                "input_2d": _metrics_report(m2, self.class_names),
                "field_3d": _metrics_report(m3, self.class_names) | {"surface_hit_fraction": round(float(hit.mean()), 4)}}

    def picture(self, colors: np.ndarray, rows: int = 2, panel_width: int = 240) -> np.ndarray:
        """uint8 [H,W,3] RGB strip per shown frame: colour | ground truth | 2-D input | 3-D
        field (class ``colors`` [C,3] uint8; black = no label), under a title row; ``rows``
        frames spread over the evaluation frames, inner ones where there are enough."""
        if not self.views or any(v.field_3d is None for v in self.views):
            raise ValueError("nothing to show: add evaluation frames and render them first")
        n, k = len(self.views), min(rows, len(self.views))
        picks = sorted({int(i) for i in np.linspace(0, n - 1, k + 2).round()[1:-1]})
        if len(picks) < k:  # too few frames to skip the ends: the last k
            picks = list(range(n - k, n))
        lut = np.zeros((self.ignore + 1, 3), np.uint8)
        lut[: self.n_classes] = np.asarray(colors, np.uint8).reshape(-1, 3)[: self.n_classes]
        cam = self.grid.camera
        height = max(1, round(cam.height * panel_width / cam.width))
        header = np.full((22, 4 * panel_width, 3), 255, np.uint8)
        for k, title in enumerate(("RGB", "ground truth", "2-D input", "3-D field")):
            _text(header, title, (k * panel_width + 6, 16), (0, 0, 0))
        strips = [header]
        for i in picks:
            v = self.views[i]
            panels = [v.color, lut[v.gt], lut[v.input_2d], lut[v.field_3d]]
            panels = [cv2.resize(p, (panel_width, height), interpolation=cv2.INTER_NEAREST) for p in panels]
            _text(panels[0], f"frame {v.index}", (6, 16), (255, 255, 255))
            for k, pred in ((2, v.input_2d), (3, v.field_3d)):
                valid = v.gt != self.ignore
                if valid.any():
                    miou = semantic_metrics([pred], [v.gt], self.n_classes, self.ignore).miou
                    _text(panels[k], f"mIoU {miou:.2f}", (6, 16), (255, 255, 255))
            strips.append(np.concatenate(panels, axis=1))
        return np.concatenate(strips, axis=0)


def _text(image: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int]) -> None:
    """Draw ``text`` in place, outlined so it reads on any background."""
    outline = tuple(255 - c for c in color)
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, outline, 3, cv2.LINE_AA)
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
