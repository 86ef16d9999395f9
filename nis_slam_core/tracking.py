"""Tracking: per-frame SE(3) optimisation against a frozen, read-only map (paper Sec. Tracking).

The tracker holds its own :class:`~nis_slam_core.model.ImplicitMap` copy, refreshed from
:class:`~nis_slam_core.model.MapSnapshot` objects (newest version wins), so it can live in a
different process from the mapper. Per frame: constant-velocity initialisation, pixels drawn
with probability proportional to segmentation confidence (uniform without one), a left SE(3)
update ``exp(xi) @ T_init`` optimised with Adam while the bell width delta shrinks from
delta_max to delta_min on the paper's sine schedule, semantic weight 0; the lowest-loss pose
is kept. A frame whose depth residual or valid-pixel count is out of bounds is re-tracked from
the last good pose without the velocity prior; if that fails too it is reported as lost and
the motion model is reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import SlamConfig
from .lie import se3_exp
from .losses import total_loss
from .datasets.base import sanitize_depth
from .geometry import Intrinsics
from .mapping import FrameError
from .model import ImplicitMap, MapSnapshot
from .render import pixel_rays, render_rays, sample_depths


def progressive_delta(i: int, n: int, delta_max: float, delta_min: float) -> float:
    """delta = delta_max + (delta_min - delta_max) * sin(i / N * pi / 2), metres."""
    return delta_max + (delta_min - delta_max) * math.sin(i / max(n, 1) * math.pi / 2)


@dataclass
class TrackResult:
    """pose: [4,4] camera-to-world; ok: tracking succeeded; residual: median |depth error| (m)
    at the final pose over the sampled pixels; valid_pixels: pixels with valid depth."""

    pose: np.ndarray
    ok: bool
    residual: float
    valid_pixels: int
    recovered: bool = False


class Tracker:
    """Camera tracking against the newest map snapshot it was given."""

    min_valid_pixels = 100
    max_residual = 0.10  # metres: median depth error above this means the frame is lost

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int):
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.device = torch.device(cfg.device)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.model: ImplicitMap | None = None
        self.map_version = -1
        self.prev: np.ndarray | None = None  # last good pose
        self.prev2: np.ndarray | None = None  # the one before, for constant velocity

    def update_map(self, snap: MapSnapshot) -> bool:
        """Load a snapshot if it is newer than the current map. Returns whether it was loaded."""
        if snap.version <= self.map_version:
            return False
        if self.model is None:
            self.model = ImplicitMap(self.cfg, snap.bounds, self.n_classes).to(self.device)
            self.model.requires_grad_(False)
            self.model.eval()
        self.model.load_snapshot(snap)
        self.map_version = snap.version
        return True

    def set_pose(self, pose: np.ndarray) -> None:
        """Fix the current pose (first frame, or a refined pose from bundle adjustment)."""
        self.prev2, self.prev = self.prev, np.asarray(pose, dtype=np.float64)

    def correct_last_pose(self, pose: np.ndarray) -> None:
        """Replace the last pose by a BA-refined one, keeping the velocity between them."""
        if self.prev is not None and self.prev2 is not None:
            self.prev2 = pose @ np.linalg.inv(self.prev) @ self.prev2
        self.prev = np.asarray(pose, dtype=np.float64)

    def initial_guess(self) -> np.ndarray:
        """Constant-velocity prediction T_{t-1} (T_{t-2}^-1 T_{t-1})."""
        if self.prev2 is None:
            return self.prev.copy()
        return self.prev @ np.linalg.inv(self.prev2) @ self.prev

    def _optimise(self, init: np.ndarray, color: torch.Tensor, depth: torch.Tensor, prob: torch.Tensor,
                  iterations: int) -> tuple[np.ndarray, float]:
        cam, r, t = self.camera, self.cfg.render, self.cfg.tracking
        init_t = torch.tensor(init, dtype=torch.float32, device=self.device)
        xi = torch.zeros(6, device=self.device, requires_grad=True)
        opt = torch.optim.Adam([xi], lr=t.lr)
        best_loss, best_xi = math.inf, torch.zeros(6)
        width = self.camera.width
        for i in range(iterations):
            idx = torch.multinomial(prob, t.rays, replacement=True, generator=self.gen)
            u, v = (idx % width).float(), (idx // width).float()
            c2w = se3_exp(xi) @ init_t
            rays = pixel_rays(c2w, u, v, cam.fx, cam.fy, cam.cx, cam.cy)
            d = depth[idx]
            z = sample_depths(d, r.n_uniform, r.n_surface, r.near, r.far, r.surface_range, self.gen)
            delta = progressive_delta(i, iterations, t.delta_max, t.delta_min) if t.progressive_delta else r.delta
            res = render_rays(self.model, rays, z, delta, semantics=False)
            loss = total_loss(self.cfg.loss, res, color[idx], d, self.cfg.model.truncation, sem_weight=0.0).total
            value = float(loss.detach())
            if value < best_loss:
                best_loss, best_xi = value, xi.detach().clone()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        pose = (se3_exp(best_xi) @ init_t.cpu()).double().numpy()
        return pose, best_loss

    def residual(self, pose: np.ndarray, depth: torch.Tensor, valid_idx: torch.Tensor) -> float:
        """Median absolute depth error (metres) of up to 2048 valid pixels rendered at ``pose``."""
        cam, r = self.camera, self.cfg.render
        pick = valid_idx[torch.randperm(len(valid_idx), generator=self.gen)[:2048]]
        u, v = (pick % cam.width).float(), (pick // cam.width).float()
        rays = pixel_rays(torch.tensor(pose, dtype=torch.float32), u, v, cam.fx, cam.fy, cam.cx, cam.cy)
        with torch.no_grad():
            z = sample_depths(depth[pick], r.n_uniform, r.n_surface, r.near, r.far, r.surface_range, perturb=False)
            res = render_rays(self.model, rays, z, r.delta, color=False, semantics=False)
        return float((res.depth - depth[pick]).abs().median())

    def track(self, color: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None = None) -> TrackResult:
        """Estimate the camera-to-world pose of one frame.

        color: [H,W,3] uint8; depth: [H,W] metres; confidence: [h,w] in 0..1 at any resolution
        (nearest-resampled) or None. The first frame gets the identity (or ``set_pose``'s pose).
        """
        cam = self.camera
        if color.shape != (cam.height, cam.width, 3) or depth.shape != (cam.height, cam.width):
            raise FrameError(f"frame size {color.shape}/{depth.shape} does not match the camera {cam.width}x{cam.height}")
        d = sanitize_depth(depth, self.cfg.render.far)
        n_valid = int((d > 0).sum())
        if self.prev is None:
            self.set_pose(np.eye(4))
            return TrackResult(self.prev.copy(), n_valid >= self.min_valid_pixels, 0.0, n_valid)
        if self.model is None:
            raise RuntimeError("tracking needs a map: call update_map() first")
        if n_valid < self.min_valid_pixels:
            return TrackResult(self.initial_guess(), False, math.inf, n_valid)
        depth_t = torch.from_numpy(d.reshape(-1)).to(self.device)
        color_t = torch.from_numpy(color.reshape(-1, 3).astype(np.float32) / 255.0).to(self.device)
        prob = (depth_t > 0).float()
        if confidence is not None and self.cfg.tracking.confidence_sampling:
            conf = np.asarray(confidence, dtype=np.float32)
            ys = np.minimum(np.arange(cam.height) * conf.shape[0] // cam.height, conf.shape[0] - 1)
            xs = np.minimum(np.arange(cam.width) * conf.shape[1] // cam.width, conf.shape[1] - 1)
            c = np.nan_to_num(conf[ys][:, xs], nan=0.0).clip(0, 1).reshape(-1)
            prob = prob * (torch.from_numpy(c).to(self.device) + 1e-3)
        valid_idx = torch.nonzero(depth_t > 0).squeeze(1)
        iters = self.cfg.tracking.iterations
        pose, _ = self._optimise(self.initial_guess(), color_t, depth_t, prob, iters)
        res = self.residual(pose, depth_t, valid_idx)
        recovered = False
        if res > self.max_residual and self.prev2 is not None:
            pose_b, _ = self._optimise(self.prev, color_t, depth_t, prob, 2 * iters)
            res_b = self.residual(pose_b, depth_t, valid_idx)
            if res_b < res:
                pose, res, recovered = pose_b, res_b, True
        ok = res <= self.max_residual
        if ok:
            self.set_pose(pose)
        else:  # lost: keep the last good pose, drop the velocity prior
            self.prev2 = None
        return TrackResult(pose, ok, res, n_valid, recovered)
