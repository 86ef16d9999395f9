"""Mapping: the keyframe ray database and global bundle adjustment (paper Sec. Mapping).

Co-SLAM style: each keyframe contributes a random subset of its valid-depth pixels to a ray
database; every mapping step draws M_m rays from the whole database (plus a share from the
newest keyframe's full image) and optimises the map and, optionally, the keyframe poses
jointly with all six losses. The first keyframe initialises the map for more iterations.

The mapper has a plain API (``add_keyframe`` / ``optimize`` / ``snapshot``) so that it can run
in its own process and feed a tracker elsewhere through :class:`~nis_slam_core.model.MapSnapshot`.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import SlamConfig
from .frames import FrameError, sanitize_depth
from .geometry import Intrinsics, backproject_pixels
from .lie import se3_exp
from .fused_mapping import fused_applies, fused_mapping_loss
from .losses import LossTerms, distance_scale, smoothness_loss, total_loss
from .model import ImplicitMap, MapSnapshot
from .render import pixel_rays, render_rays, sample_depths

log = logging.getLogger(__name__)


@dataclass
class KeyframeInput:
    """One frame handed to the mapper.

    color: [H,W,3] uint8 RGB; depth: [H,W] float32 metres (0 = invalid; non-finite is masked);
    pose: [4,4] camera-to-world; sem_prob: [h,w,C] class probabilities at any resolution
    (nearest-sampled to pixels) or None; sem_fused: the multi-view fused target, same layout.
    """

    index: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    sem_prob: np.ndarray | None = None
    sem_fused: np.ndarray | None = None


@dataclass
class StageClock:
    """Wall time of the mapping iterations by stage (seconds, summed over iterations), for the
    profile benchmark: a :class:`Mapper` times its iterations while its ``clock`` is set.
    Stages: batch (ray draw), sample (poses, rays, sample depths), smoothness (L_reg), forward
    (rendering + losses), backward, step (the optimisers)."""

    seconds: dict[str, float] = field(default_factory=dict)
    iterations: int = 0

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def _untimed(name: str) -> contextlib.nullcontext:
    """The stage context of a mapper without a clock."""
    return contextlib.nullcontext()


def _sem_at(sem: np.ndarray, u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-sample a [h,w,C] semantic map at full-resolution pixels (u, v)."""
    h, w = sem.shape[:2]
    su = np.minimum((u * w / width).astype(np.int64), w - 1)
    sv = np.minimum((v * h / height).astype(np.int64), h - 1)
    return sem[sv, su]


class RayDatabase:
    """Per-keyframe ray subsets: pixel coordinates, colour, depth, semantic targets and the
    factor from projective to tangent-plane distance (:func:`~nis_slam_core.losses.distance_scale`;
    None = 1, the projective distance)."""

    def __init__(self, n_classes: int):
        self.n_classes = n_classes
        self.u: list[torch.Tensor] = []
        self.v: list[torch.Tensor] = []
        self.color: list[torch.Tensor] = []
        self.depth: list[torch.Tensor] = []
        self.sem: list[torch.Tensor | None] = []
        self.fused: list[torch.Tensor | None] = []
        self.scale: list[torch.Tensor | None] = []
        self._cat: dict[str, torch.Tensor] | None = None

    def __len__(self) -> int:
        return sum(len(x) for x in self.u)

    def add(self, u, v, color, depth, sem, fused, scale=None) -> None:
        self.u.append(u)
        self.v.append(v)
        self.color.append(color)
        self.depth.append(depth)
        self.sem.append(sem)
        self.fused.append(fused)
        self.scale.append(scale)
        self._cat = None

    def replace_fused(self, slot: int, fused: torch.Tensor | None) -> None:
        self.fused[slot] = fused
        self._cat = None

    def tensors(self) -> dict[str, torch.Tensor]:
        """Concatenated database; missing semantics become zero rows (masked by ``has_sem``)."""
        if self._cat is None:
            kf = torch.cat([torch.full((len(u),), i, dtype=torch.long) for i, u in enumerate(self.u)])
            zeros = [torch.zeros(len(u), self.n_classes) for u in self.u]
            self._cat = {
                "kf": kf,
                "u": torch.cat(self.u), "v": torch.cat(self.v),
                "color": torch.cat(self.color), "depth": torch.cat(self.depth),
                "sem": torch.cat([s if s is not None else z for s, z in zip(self.sem, zeros)]),
                "has_sem": torch.cat([torch.full((len(u),), s is not None) for s, u in zip(self.sem, self.u)]),
                "fused": torch.cat([f if f is not None else z for f, z in zip(self.fused, zeros)]),
                "has_fused": torch.cat([torch.full((len(u),), f is not None) for f, u in zip(self.fused, self.u)]),
                "scale": torch.cat([s if s is not None else torch.ones(len(u)) for s, u in zip(self.scale, self.u)]),
            }
        return self._cat


class Mapper:
    """Owns the implicit map, the keyframes' poses and the ray database."""

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int, bounds: np.ndarray | None = None):
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.device = torch.device(cfg.device)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self._bounds = None if bounds is None else np.asarray(bounds, dtype=np.float64).reshape(2, 3)
        self.model: ImplicitMap | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.db = RayDatabase(n_classes)
        self.frame_indices: list[int] = []
        self.poses0: list[torch.Tensor] = []  # [4,4] poses as received
        self.pose_delta = torch.zeros(0, 6)  # left corrections from BA, [K,6]
        self.version = 0
        self._last_keyframe: KeyframeInput | None = None
        self._last_valid: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        self._last_scale: np.ndarray | None = None
        self.observed_min = np.full(3, np.inf)
        self.observed_max = np.full(3, -np.inf)
        self.clock: StageClock | None = None  # set: optimize times its stages (profile mode)

    # --- keyframes -------------------------------------------------------------------
    @property
    def last_keyframe(self) -> KeyframeInput | None:
        """The newest keyframe (sanitised depth); a quarter of every BA batch is drawn from it."""
        return self._last_keyframe

    @last_keyframe.setter
    def last_keyframe(self, kf: KeyframeInput) -> None:
        """``kf.depth`` must be sanitised (0 = invalid), as add_keyframe and saved states have it."""
        self._last_keyframe = kf
        vv, uu = np.nonzero(kf.depth > 0)
        self._last_valid = (uu, vv)  # its valid-depth pixels, found once rather than per BA iteration
        self._last_scale = self._distance_scale(kf.depth)

    def _distance_scale(self, depth: np.ndarray) -> np.ndarray | None:
        """Projective -> tangent-plane distance factor [H,W] of a sanitised depth map, or None
        with ``loss.sdf_distance: projective`` (the paper's)."""
        lc, cam = self.cfg.loss, self.camera
        if lc.sdf_distance != "normal":
            return None
        return distance_scale(depth, cam, lc.sdf_min_scale)

    def _check(self, kf: KeyframeInput) -> tuple[np.ndarray, np.ndarray]:
        cam = self.camera
        if kf.color.shape != (cam.height, cam.width, 3):
            raise FrameError(f"frame {kf.index}: colour shape {kf.color.shape}, expected {(cam.height, cam.width, 3)}")
        if kf.depth.shape != (cam.height, cam.width):
            raise FrameError(f"frame {kf.index}: depth shape {kf.depth.shape}, expected {(cam.height, cam.width)}")
        pose = np.asarray(kf.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise FrameError(f"frame {kf.index}: pose must be a finite 4x4 matrix")
        depth = sanitize_depth(kf.depth, self.cfg.render.far)
        if not np.any(depth > 0):
            raise FrameError(f"frame {kf.index}: no valid depth pixel")
        for name in ("sem_prob", "sem_fused"):
            s = getattr(kf, name)
            if s is not None and (s.ndim != 3 or s.shape[2] != self.n_classes or not np.all(np.isfinite(s))):
                raise FrameError(f"frame {kf.index}: {name} must be finite [h,w,{self.n_classes}], got {s.shape}")
        return depth, pose

    def create_model(self, pose: np.ndarray) -> None:
        """A fresh map (over the bounds given, else ``map_half_extent`` around the camera
        position of ``pose`` [4,4]) and its Adam optimiser; add_keyframe calls it for the first
        keyframe, a restore before loading saved parameters."""
        if self._bounds is None:
            half = self.cfg.mapping.map_half_extent
            centre = pose[:3, 3]
            self._bounds = np.stack([centre - half, centre + half])
        self.model = ImplicitMap(self.cfg, self._bounds, self.n_classes).to(self.device)
        o = self.cfg.optim
        # fused: one pass over the ~2M map parameters instead of one per Adam op
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=o.lr, betas=(o.beta1, o.beta2), eps=o.eps,
                                          fused=True)

    def add_keyframe(self, kf: KeyframeInput) -> None:
        """Store a keyframe's ray subset; the first one creates and initialises the map."""
        depth, pose = self._check(kf)
        if self.model is None:
            self.create_model(pose)
        cam = self.camera
        self.last_keyframe = KeyframeInput(kf.index, kf.color, depth, pose, kf.sem_prob, kf.sem_fused)
        uu, vv = self._last_valid
        n = min(self.cfg.mapping.rays_per_keyframe, len(uu))
        pick = self.rng.choice(len(uu), size=n, replace=False)
        u, v = uu[pick], vv[pick]
        self._observe(u, v, depth[v, u], pose)
        sem = None if kf.sem_prob is None else torch.from_numpy(_sem_at(kf.sem_prob, u, v, cam.width, cam.height).astype(np.float32))
        fused = None if kf.sem_fused is None else torch.from_numpy(_sem_at(kf.sem_fused, u, v, cam.width, cam.height).astype(np.float32))
        scale = None if self._last_scale is None else torch.from_numpy(self._last_scale[v, u])
        self.db.add(
            torch.from_numpy(u.astype(np.float32)), torch.from_numpy(v.astype(np.float32)),
            torch.from_numpy(kf.color[v, u].astype(np.float32) / 255.0), torch.from_numpy(depth[v, u]),
            sem, fused, scale,
        )
        self.frame_indices.append(kf.index)
        self.poses0.append(torch.from_numpy(pose).float())
        self.pose_delta = torch.cat([self.pose_delta, torch.zeros(1, 6)])
        if len(self.frame_indices) == 1:
            self.optimize(self.cfg.mapping.first_frame_iterations, optimize_poses=False)

    def _observe(self, u: np.ndarray, v: np.ndarray, d: np.ndarray, pose: np.ndarray) -> None:
        """Grow the observed-space box (for mesh extraction bounds)."""
        pts = backproject_pixels(self.camera, u, v, d) @ pose[:3, :3].T + pose[:3, 3]
        self.observed_min = np.minimum(self.observed_min, pts.min(axis=0))
        self.observed_max = np.maximum(self.observed_max, pts.max(axis=0))

    # --- optimisation ----------------------------------------------------------------
    def keyframe_poses(self) -> np.ndarray:
        """Current (BA-refined) camera-to-world poses [K,4,4] of all keyframes."""
        with torch.no_grad():
            return (se3_exp(self.pose_delta) @ torch.stack(self.poses0)).double().numpy()

    def _batch(self, n_rays: int) -> dict[str, torch.Tensor]:
        """Rays from the whole database plus a quarter from the newest keyframe's full image;
        the first keyframe's batches come all from its full image (Co-SLAM's first-frame
        initialisation: the database holds only ``rays_per_keyframe`` of its pixels, and a map
        fitted to those alone sits behind the surface everywhere else)."""
        db = self.db.tensors()
        n_new = n_rays // 4 if len(self.frame_indices) > 1 else n_rays
        idx = torch.randint(len(db["u"]), (n_rays - n_new,), generator=self.gen)
        batch = {k: t[idx] for k, t in db.items()}
        if n_new:
            kf = self.last_keyframe
            cam = self.camera
            uu, vv = self._last_valid
            pick = self.rng.integers(0, len(uu), n_new)
            u, v = uu[pick], vv[pick]
            new = {
                "kf": torch.full((n_new,), len(self.frame_indices) - 1, dtype=torch.long),
                "u": torch.from_numpy(u.astype(np.float32)), "v": torch.from_numpy(v.astype(np.float32)),
                "color": torch.from_numpy(kf.color[v, u].astype(np.float32) / 255.0),
                "depth": torch.from_numpy(kf.depth[v, u]),
                "sem": torch.zeros(n_new, self.n_classes), "has_sem": torch.zeros(n_new, dtype=torch.bool),
                "fused": torch.zeros(n_new, self.n_classes), "has_fused": torch.zeros(n_new, dtype=torch.bool),
                "scale": (torch.ones(n_new) if self._last_scale is None
                          else torch.from_numpy(self._last_scale[v, u])),
            }
            for name, key in (("sem_prob", "sem"), ("sem_fused", "fused")):
                s = getattr(kf, name)
                if s is not None:
                    new[key] = torch.from_numpy(_sem_at(s, u, v, cam.width, cam.height).astype(np.float32))
                    new["has_" + key] = torch.ones(n_new, dtype=torch.bool)
            batch = {k: torch.cat([batch[k], new[k]]) for k in batch}
        return {k: t.to(self.device) for k, t in batch.items()}

    def optimize(self, iterations: int | None = None, optimize_poses: bool | None = None) -> LossTerms | None:
        """One mapping step: ``iterations`` of joint map (and pose) optimisation. Returns the
        last iteration's loss terms, or None when there is nothing to optimise."""
        if self.model is None:
            return None
        m, r = self.cfg.mapping, self.cfg.render
        iterations = m.iterations if iterations is None else iterations
        optimize_poses = (m.optimize_poses if optimize_poses is None else optimize_poses) and len(self.frame_indices) > 1
        poses0 = torch.stack(self.poses0).to(self.device)
        delta = self.pose_delta.clone().to(self.device).requires_grad_(optimize_poses)
        pose_opt = torch.optim.Adam([delta], lr=m.pose_lr) if optimize_poses else None
        cam, lc = self.camera, self.cfg.loss
        trunc = self.cfg.model.truncation
        terms = None
        fused = self.uses_fused_kernels()
        stage = _untimed if self.clock is None else self.clock.stage
        self.model.train()
        for _ in range(iterations):
            with stage("batch"):
                b = self._batch(m.rays)
            with stage("sample"):
                c2w = (se3_exp(delta) @ poses0)[b["kf"]]  # one exponential per keyframe, not per ray
                rays = pixel_rays(c2w, b["u"], b["v"], cam)
                z = sample_depths(b["depth"], r.mapping_n_uniform, r.n_surface, r.near, r.far, r.surface_range, self.gen,
                                  inner_range=r.surface_inner_range,
                                  uniform_to_depth=r.mapping_uniform_span == "depth")
            has_sem = bool(b["has_sem"].any())
            sem_target = sem_fused = None
            if has_sem:
                sem_target = b["sem"]
                if self.cfg.semantic.fusion and bool(b["has_fused"].any()):
                    sem_fused = b["fused"]
            smooth = None
            with stage("smoothness"):
                if lc.smoothness > 0:
                    smooth = smoothness_loss(self.model, lc.smoothness_points, lc.smoothness_epsilon,
                                             4 * lc.smoothness_epsilon, self.gen)
            scale = b["scale"] if lc.sdf_distance == "normal" else None
            with stage("forward"):
                if fused:
                    terms = fused_mapping_loss(self.model, rays, z, r.delta, lc, b["color"], b["depth"],
                                               sem_target, sem_fused, b["has_sem"], smooth, scale)
                else:
                    res = render_rays(self.model, rays, z, r.delta, semantics=has_sem)  # no targets: no semantic pass
                    terms = total_loss(lc, res, b["color"], b["depth"], trunc, sem_target, sem_fused,
                                       sem_valid=b["has_sem"], smoothness=smooth, sdf_scale=scale)
            with stage("backward"):
                self.optimizer.zero_grad(set_to_none=True)
                if pose_opt is not None:
                    pose_opt.zero_grad(set_to_none=True)
                terms.total.backward()
            with stage("step"):
                self.optimizer.step()
                if pose_opt is not None:
                    with torch.no_grad():
                        delta.grad[0] = 0.0  # the first keyframe anchors the world frame
                    pose_opt.step()
            if self.clock is not None:
                self.clock.iterations += 1
        self.model.eval()
        self.pose_delta = delta.detach().cpu()
        self.version += 1
        return terms

    def uses_fused_kernels(self) -> bool:
        """Whether the iterations run the fused CPU kernels (``mapping.kernels``: "auto" where
        they apply, "fused" insists and raises RuntimeError where they do not)."""
        choice = self.cfg.mapping.kernels
        if choice == "reference" or self.model is None:
            return False
        ok = fused_applies(self.model)
        if choice == "fused" and not ok:
            raise RuntimeError("mapping.kernels is 'fused' but the fused kernels do not apply to this map "
                               "(not built, the encoding's reference backend, or not a CPU float32 map)")
        return ok

    def snapshot(self) -> MapSnapshot:
        """The current map parameters with this mapper's version number."""
        if self.model is None:
            raise RuntimeError("the map does not exist before the first keyframe")
        return self.model.snapshot(self.version)

    def mesh_bounds(self) -> np.ndarray:
        """[2,3] metres: the box of all observed surface points padded by one truncation
        (inside the map box), for marching cubes. Without the pad the outermost surfaces
        (floor, walls, ceiling of a room) lie on the grid's first layer, with no sample behind
        them, and come out full of holes wherever the SDF there is slightly positive."""
        pad = self.cfg.model.truncation
        lo, hi = self.observed_min - pad, self.observed_max + pad
        if self._bounds is not None:
            lo, hi = np.maximum(lo, self._bounds[0]), np.minimum(hi, self._bounds[1])
        return np.stack([lo, hi])
