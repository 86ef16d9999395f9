"""Tracking: per-frame SE(3) estimation against a frozen, read-only map (paper Sec. Tracking).

The tracker holds its own :class:`~nis_slam_core.model.ImplicitMap` copy, refreshed from
:class:`~nis_slam_core.model.MapSnapshot` objects (newest version wins), so it can live in a
different process from the mapper. Every frame starts from the constant-velocity prediction;
``TrackingConfig.method`` picks the estimator:

- "render" (the paper's): pixels drawn with probability proportional to segmentation confidence
  (uniform without one), a left SE(3) update ``exp(xi) @ T_init`` optimised with Adam on the
  rendering loss while the bell width delta shrinks from delta_max to delta_min on the paper's
  sine schedule, semantic weight 0; the lowest-loss pose is kept.
- "sdf": a subset of the valid depth pixels (a jittered grid over the image, drawn by
  confidence), back-projected and aligned to the map's zero level set by Levenberg-Marquardt
  on their signed distances: residual ``r_i = sdf(T p_i)`` (metres), Jacobian
  ``[grad, (T p_i) x grad]`` of the left update from the SDF gradient (both from one compiled
  call, :meth:`~nis_slam_core.model.ImplicitMap.sdf_and_gradient`), Huber weights times
  1/depth^2 (depth noise grows with distance); points outside the map box or at the truncation
  (no gradient there) are left out. ``final_iterations`` more steps on a denser draw of
  ``final_points`` points finish the fit.
  With ``icp_weight`` > 0 the same Levenberg-Marquardt also minimises the points'
  point-to-plane distances to the last well-tracked frame's depth (projective association,
  :class:`~nis_slam_core.plane_target.PlaneTarget`), weighted alike times ``icp_weight``.
  With ``photometric_weight`` > 0, on frames whose depth terms are degenerate (a wall, a
  corridor: the last tracked frame's depth terms, :class:`DepthConstraint`, are anisotropic,
  :attr:`~nis_slam_core.degeneracy.Constraint.spread` below ``degenerate_spread``, and leave a
  direction with less than ``degenerate_information`` per depth point), it also minimises the
  intensity differences of the frame's textured pixels against the last well-tracked frame's
  image (:class:`~nis_slam_core.photometric.PhotometricTarget`), coarse to fine on an image
  pyramid: texture pins the directions that one or two planes leave free. Elsewhere the map
  alone tracks. The final normal equations give the pose's information matrix and its weak
  directions (:mod:`~nis_slam_core.degeneracy`), in :class:`TrackResult`.
- "sdf+render": "sdf", then a few steps of "render" from its pose.

A frame whose residual (median depth error of rendered rays for "render", median
point-to-surface distance for the SDF modes) or valid-pixel count is out of bounds is re-tracked
from the last good pose without the velocity prior. If the residual is still out of bounds, or
``relocalise_factor`` times the typical residual of the recent good frames (a fit that slid
along the walls into a wrong minimum: a jump or a gap in the input moves the camera far
outside the Levenberg-Marquardt basin of about one truncation), the camera is searched for
far from the prediction (:meth:`Tracker.relocalise`: the ORB + PnP pose against the last
well-tracked frame, else a grid of positions around the last good pose scored by the SDF fit;
each refined), whose result replaces the fit when clearly better. Still out of bounds:
reported as lost, with the motion model reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import SlamConfig
from .lie import se3_exp, se3_exp_np
from .losses import total_loss
from .degeneracy import analyse
from .geometry import Intrinsics, backproject_pixels
from .frames import FrameError, sanitize_depth
from .model import ImplicitMap, MapSnapshot
from .photometric import ImageLevel, PhotoMatch, PhotoReference, PhotoTerm, image_pyramid, select_pixels
from .plane_target import PlaneMatch, PlaneTarget
from .relocalisation import FeatureRelocaliser
from .render import pixel_rays, render_rays, sample_depths


def progressive_delta(i: int, n: int, delta_max: float, delta_min: float) -> float:
    """delta = delta_max + (delta_min - delta_max) * sin(i / N * pi / 2), metres."""
    return delta_max + (delta_min - delta_max) * math.sin(i / max(n, 1) * math.pi / 2)


@dataclass
class TrackResult:
    """pose: [4,4] camera-to-world; ok: tracking succeeded; residual (metres) at the final pose:
    median |depth error| of the rendered rays ("render") or median point-to-surface distance of
    the aligned points, counted as one truncation where off the surface band (SDF modes);
    valid_pixels: pixels with valid depth.

    SDF modes also report how well the pose is pinned down, from the last normal equations of
    the fit (None / False / empty in "render" mode, on the first frame and on frames without
    enough depth): information [6,6], the Gauss-Newton matrix J^T W J of all terms divided by
    the a-posteriori variance factor sum(w r^2) / (N - 6), over the tracker's left update
    ``pose <- exp(xi) @ pose`` with xi = (rho_x, rho_y, rho_z metres, phi_x, phi_y, phi_z
    radians), world axes (units 1/m^2, 1/(m rad), 1/rad^2; :func:`~nis_slam_core.degeneracy.
    camera_centred` moves it to the camera centre's displacement and rotation);
    degenerate (only where the depth terms are anisotropic: see ``degenerate_spread``): the
    whole system leaves directions weak, weak_directions [K,6] those
    (camera-centred unit vectors, (v, 0) a weak slide v, (0, v) a weak rotation axis v, world
    axes: see :class:`~nis_slam_core.degeneracy.Constraint`); geometry_degenerate: the depth terms alone
    (SDF, point-to-plane) leave some weak, i.e. the pose leans on texture where this is True
    and ``degenerate`` is False."""

    pose: np.ndarray
    ok: bool
    residual: float
    valid_pixels: int
    recovered: bool = False  # tracked only from the last good pose (no velocity prior)
    relocalised: bool = False  # tracked only after the search around the last good pose
    information: np.ndarray | None = None
    degenerate: bool = False
    weak_directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    geometry_degenerate: bool = False


@dataclass
class SurfaceFit:
    """The SDF alignment at one pose, in numpy float64 on the CPU (per-op cost is what counts
    at a few thousand points): cost (sum of the points' weighted Huber losses), dist [N]
    metres (|sdf|, one truncation outside the map box or band), and for the Jacobian points
    [N,3] (world metres), sdf [N] (their SDF in truncation units), grad [N,3] (its gradient
    per metre, None when not needed), band [N] bool (inside the box and the surface band:
    those that carry a gradient), weight [N] (1/depth^2);
    with the point-to-plane term, plane (its matches of all N points), plane_points [P,3]
    (world, the matched ones) and plane_weight [P] (1/depth^2 times icp_weight); with the
    photometric term, photo (its matches of the textured pixels) and photo_points [M,3]
    (world, the matched ones)."""

    cost: float
    dist: np.ndarray
    points: np.ndarray
    sdf: np.ndarray
    grad: np.ndarray | None
    band: np.ndarray
    weight: np.ndarray
    plane: PlaneMatch | None = None
    plane_points: np.ndarray | None = None
    plane_weight: np.ndarray | None = None
    photo: PhotoMatch | None = None
    photo_points: np.ndarray | None = None


@dataclass
class NormalEquations:
    """One Gauss-Newton system of the left update (tracker twist order, see
    :class:`TrackResult`): hess [6,6] and grad [6] of all terms, geometry [6,6] the depth
    terms' share of hess, weighted_sq sum(w r^2) and count N of the residuals that entered
    (IRLS weights included), points: the fit's depth points (the degeneracy test's unit)."""

    hess: np.ndarray
    grad: np.ndarray
    geometry: np.ndarray
    weighted_sq: float
    count: int
    points: int

    @property
    def information(self) -> np.ndarray:
        """hess over the a-posteriori variance factor sum(w r^2) / (N - 6)."""
        factor = self.weighted_sq / max(self.count - 6, 1)
        return self.hess / max(factor, 1e-300)


@dataclass(frozen=True)
class DepthConstraint:
    """What the depth terms alone (SDF, point-to-plane) said at a tracked pose: their
    Gauss-Newton matrix geometry [6,6] (tracker twist order), the spread of its per-point
    marginal information (:attr:`~nis_slam_core.degeneracy.Constraint.spread`) and
    degenerate: they are anisotropic (spread below ``degenerate_spread``) and leave a
    direction weak (marginal information per depth point below ``degenerate_information``),
    as :attr:`TrackResult.geometry_degenerate` reports. The next frame's photometric gate
    and its coarse levels' model of the depth terms."""

    geometry: np.ndarray
    spread: float
    degenerate: bool


def huber(r: np.ndarray, k: float) -> np.ndarray:
    """Huber loss of residuals r (metres) with threshold k (metres)."""
    a = np.abs(r)
    return np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))


def add_residuals(hess: np.ndarray, grad: np.ndarray, normal: np.ndarray, q: np.ndarray, r: np.ndarray,
                  w: np.ndarray, k: float) -> tuple[float, int]:
    """Add residuals r [M] with d r / d q = normal [M,3] at world points q [M,3], weights w [M]
    and Huber threshold k (IRLS) to the left update's normal equations hess [6,6], grad [6]
    (in place). Returns (sum of w r^2 with the Huber weights, count of weighted residuals)."""
    jac = np.concatenate([normal, np.cross(q, normal)], axis=1)  # d r / d [rho, phi]
    a = np.abs(r)
    w = w * np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))
    wjac = w[:, None] * jac
    hess += jac.T @ wjac
    grad += wjac.T @ r
    return float((w * r * r).sum()), int((w > 0).sum())


class Tracker:
    """Camera tracking against the newest map snapshot it was given."""

    min_valid_pixels = 100
    max_residual = 0.10  # metres: "render" median depth error above this means the frame is lost
    max_surface_residual = 0.5  # truncations: SDF modes' median point-to-surface distance limit
    surface_band = 0.9  # truncations: |sdf| at or above this carries no gradient (free space)
    converged = 3e-4  # LM stops when no twist component moves more (metres / radians)
    relocalise_floor = 0.1  # truncations: residuals below this never trigger a re-localisation
    relocalise_gain = 0.7  # a re-localised pose replaces the fit when its residual is this much smaller
    photo_unmatched = 0.1  # intensity: what a textured pixel the reference does not see costs

    def __init__(self, cfg: SlamConfig, camera: Intrinsics, n_classes: int):
        t = cfg.tracking
        if t.sdf_points < 16 or t.sdf_iterations < 1 or t.refine_iterations < 0 or t.sdf_huber <= 0:
            raise ValueError("tracking: need sdf_points >= 16, sdf_iterations >= 1, refine_iterations >= 0, "
                             f"sdf_huber > 0; got {t.sdf_points}, {t.sdf_iterations}, {t.refine_iterations}, {t.sdf_huber}")
        if t.final_iterations < 0 or (t.final_iterations > 0 and t.final_points < 16):
            raise ValueError(f"tracking: need final_iterations >= 0 and final_points >= 16; got {t.final_iterations}, "
                             f"{t.final_points}")
        if not (t.icp_weight >= 0 and t.icp_max_distance > 0):
            raise ValueError(f"tracking: need icp_weight >= 0, icp_max_distance > 0; got {t.icp_weight}, {t.icp_max_distance}")
        if not (t.photometric_weight >= 0 and t.photometric_points >= 16 and t.photometric_huber > 0
                and t.photometric_blur >= 0 and t.photometric_min_gradient >= 0 and t.degenerate_information >= 0):
            raise ValueError("tracking: need photometric_weight >= 0, photometric_points >= 16, photometric_huber > 0, "
                             "photometric_blur >= 0, photometric_min_gradient >= 0, degenerate_information >= 0; got "
                             f"{t.photometric_weight}, {t.photometric_points}, {t.photometric_huber}, "
                             f"{t.photometric_blur}, {t.photometric_min_gradient}, {t.degenerate_information}")
        if t.threads < 0:
            raise ValueError(f"tracking: need threads >= 0, got {t.threads}")
        if t.relocalise_radius < 0 or t.relocalise_step <= 0 or t.relocalise_candidates < 1 or t.relocalise_factor <= 1:
            raise ValueError("tracking: need relocalise_radius >= 0, relocalise_step > 0, relocalise_candidates >= 1, "
                             f"relocalise_factor > 1; got {t.relocalise_radius}, {t.relocalise_step}, "
                             f"{t.relocalise_candidates}, {t.relocalise_factor}")
        self.cfg = cfg
        self.camera = camera
        self.n_classes = n_classes
        self.device = torch.device(cfg.device)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.model: ImplicitMap | None = None
        self.map_version = -1
        self.prev: np.ndarray | None = None  # last good pose
        self.prev2: np.ndarray | None = None  # the one before, for constant velocity
        self.typical_residual: float | None = None  # running mean over good frames (metres)
        self.features = FeatureRelocaliser(camera) if t.relocalise_features else None
        self.plane: PlaneTarget | None = None  # the last well-tracked frame ("sdf" modes, icp_weight > 0)
        self.photo: PhotoReference | None = None  # its image ("sdf" modes, photometric_weight > 0)
        self.depth: DepthConstraint | None = None  # at the last tracked frame's pose (photometric gate)

    def update_map(self, snap: MapSnapshot) -> bool:
        """Load a snapshot if it is newer than the current map (a new map box or layout gets a
        new model). Returns whether it was loaded."""
        if snap.version <= self.map_version:
            return False
        if self.model is None or not self.model.layout_matches(snap):
            self.model = ImplicitMap(self.cfg, snap.bounds, self.n_classes).to(self.device)
            self.model.requires_grad_(False)
            self.model.eval()
        self.model.load_snapshot(snap)
        self.map_version = snap.version
        return True

    def set_pose(self, pose: np.ndarray) -> None:
        """Fix the current pose (first frame, or a refined pose from bundle adjustment)."""
        self.prev2, self.prev = self.prev, np.asarray(pose, dtype=np.float64)

    def remember_reference(self, color: np.ndarray, depth: np.ndarray, pose: np.ndarray) -> None:
        """Take a frame whose pose is known without tracking (the first frame: a fixed pose)
        as the reference of the terms against the last well-tracked frame: point-to-plane
        (``icp_weight``), photometric (``photometric_weight``), feature re-localisation.
        color [H,W,3] uint8, depth [H,W] metres, pose [4,4] camera-to-world. Without it the
        next frame's fit has the map alone, which leaves a wall's slide free."""
        cam, t = self.camera, self.cfg.tracking
        if color.shape != (cam.height, cam.width, 3) or depth.shape != (cam.height, cam.width):
            raise FrameError(f"frame size {color.shape}/{depth.shape} does not match the camera {cam.width}x{cam.height}")
        d = sanitize_depth(depth, self.cfg.render.far)
        pose = np.asarray(pose, np.float64)
        if self.features is not None:
            self.features.remember(color, d, pose)
        if t.method == "render":
            return
        if t.icp_weight > 0:
            self.plane = PlaneTarget(d, pose, cam)
        if t.photometric_weight > 0:
            self.photo = PhotoReference(color, d, pose, cam, t.photometric_levels, t.photometric_blur)
            self.depth = None

    def _pyramid(self, color: np.ndarray, depth: np.ndarray) -> list[ImageLevel]:
        """The photometric term's image pyramid of a frame (depth sanitised, metres)."""
        t = self.cfg.tracking
        return image_pyramid(color, depth, self.camera, t.photometric_levels, t.photometric_blur)

    def _depth_constraint(self, system: NormalEquations, pose: np.ndarray) -> DepthConstraint:
        """The depth terms' :class:`DepthConstraint` of normal equations ``system`` at ``pose``
        [4,4]."""
        t = self.cfg.tracking
        geometry = analyse(system.geometry / max(system.points, 1), pose, t.degenerate_information)
        degenerate = geometry.spread < t.degenerate_spread and geometry.degenerate
        return DepthConstraint(system.geometry, geometry.spread, degenerate)

    def align_texture(self, init: np.ndarray, geometry: np.ndarray, term: PhotoTerm, iterations: int) -> np.ndarray:
        """Levenberg-Marquardt on one coarse pyramid level's photometric residuals (``term``)
        plus a quadratic model of the depth terms about ``init`` [4,4]: 1/2 xi^T geometry xi,
        geometry [6,6] their Gauss-Newton matrix near it (the last tracked frame's). The
        coarse levels only bring the image into the fine level's basin, moving the pose along
        what the depth pins weakly and little elsewhere, at no SDF evaluation; the fine level
        then fits the SDF itself. Returns the pose [4,4]."""
        t = self.cfg.tracking

        def cost(pose: np.ndarray, xi: np.ndarray) -> tuple[float, PhotoMatch, np.ndarray]:
            q = term.points.cam @ pose[:3, :3].T + pose[:3, 3]
            m = term.target.match(q, term.points.value)
            r = np.full(len(q), self.photo_unmatched)
            r[m.ok] = np.abs(m.r)
            photo = t.photometric_weight * float(huber(r, t.photometric_huber).sum())
            return photo + 0.5 * float(xi @ geometry @ xi), m, q[m.ok]

        pose, xi = np.array(init, np.float64), np.zeros(6)  # xi: the twist from init (first order)
        c, m, q = cost(pose, xi)
        lam = 1e-3
        for _ in range(iterations):
            hess, g = geometry.copy(), geometry @ xi
            add_residuals(hess, g, m.n, q, m.r, np.full(len(m.r), t.photometric_weight), t.photometric_huber)
            diag = np.diagonal(hess)
            if not diag.max() > 0:
                break
            step = -np.linalg.solve(hess + lam * np.diag(diag.clip(min=1e-6 * diag.max())), g)
            cand = se3_exp_np(step) @ pose
            c_new, m_new, q_new = cost(cand, xi + step)
            if c_new < c:
                pose, xi, c, m, q, lam = cand, xi + step, c_new, m_new, q_new, max(lam / 4, 1e-7)
                if np.abs(step).max() < self.converged:
                    break
            else:
                lam *= 8
        return pose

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

    # --- "render": the paper's rendering-based optimisation ----------------------------------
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
            rays = pixel_rays(c2w, u, v, cam)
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
        rays = pixel_rays(torch.tensor(pose, dtype=torch.float32), u, v, cam)
        with torch.no_grad():
            z = sample_depths(depth[pick], r.n_uniform, r.n_surface, r.near, r.far, r.surface_range, perturb=False)
            res = render_rays(self.model, rays, z, r.delta, color=False, semantics=False)
        return float((res.depth - depth[pick]).abs().median())

    # --- "sdf": point-to-surface Levenberg-Marquardt ----------------------------------------
    def surface_points(self, depth: np.ndarray, confidence: np.ndarray | None, n: int | None = None) -> torch.Tensor:
        """Up to n (default ``sdf_points``) valid pixels of depth [H,W] (metres, sanitised),
        back-projected to camera coordinates [N,3] metres: a grid of about 4N cells with a random
        offset, N of its valid pixels drawn without replacement with probability ~ confidence
        (uniform without)."""
        cam = self.camera
        n = self.cfg.tracking.sdf_points if n is None else n
        stride = max(1, int(math.sqrt(cam.width * cam.height / (4 * n))))
        oy, ox = (int(o) for o in torch.randint(stride, (2,), generator=self.gen))
        vs, us = np.arange(oy, cam.height, stride), np.arange(ox, cam.width, stride)
        vv, uu = np.meshgrid(vs, us, indexing="ij")
        d = depth[vv, uu].reshape(-1)
        weight = (d > 0).astype(np.float32)
        if confidence is not None and self.cfg.tracking.confidence_sampling:
            conf = np.asarray(confidence, dtype=np.float32)
            cy = np.minimum(vv * conf.shape[0] // cam.height, conf.shape[0] - 1)
            cx = np.minimum(uu * conf.shape[1] // cam.width, conf.shape[1] - 1)
            weight *= np.nan_to_num(conf[cy, cx], nan=0.0).clip(0, 1).reshape(-1) + 1e-3
        valid = np.flatnonzero(weight > 0)
        if len(valid) > n:  # weighted sampling without replacement (exponential race)
            race = -torch.log(torch.rand(len(valid), generator=self.gen, dtype=torch.float64)).numpy() / weight[valid]
            valid = valid[np.argpartition(race, n)[:n]]
        z, u, v = d[valid], uu.reshape(-1)[valid], vv.reshape(-1)[valid]
        pts = backproject_pixels(cam, u, v, z)
        return torch.from_numpy(pts.astype(np.float32)).to(self.device)

    def _surface_fit(self, pose: np.ndarray, pts: torch.Tensor, gradient: bool = True,
                     plane: bool = True, photo: PhotoTerm | None = None) -> SurfaceFit:
        """Forward pass of the SDF alignment of camera points pts [N,3] at pose [4,4] (float64);
        ``gradient``: also the SDF gradient, for :meth:`_surface_system`; ``plane``: add the
        terms against the last well-tracked frame when there are some: point-to-plane
        (unmatched points cost ``icp_max_distance``, as points off the SDF band cost one
        truncation, so dropping matches never pays) and ``photo``, photometric on textured
        pixels at one pyramid level (unmatched ones cost ``photo_unmatched``)."""
        t = self.cfg.tracking
        k = t.sdf_huber
        cam_pts = pts.cpu().numpy().astype(np.float64)
        x = (cam_pts @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)  # what the map decodes
        # every point decodes; those outside the box get no say
        sdf, grad = self.model.sdf_and_gradient(torch.from_numpy(x).to(pts.device), gradient)
        if grad is not None:
            grad = grad.cpu().numpy().astype(np.float64)
        q, sdf = x.astype(np.float64), sdf.cpu().numpy().astype(np.float64)
        band, dist = self._surface_distance(q, sdf)
        weight = 1.0 / cam_pts[:, 2] ** 2
        cost = float((weight * huber(dist, k)).sum())
        fit = SurfaceFit(cost, dist, q, sdf, grad, band, weight)
        if plane and self.plane is not None and t.icp_weight > 0:
            qw = cam_pts @ pose[:3, :3].T + pose[:3, 3]
            m = self.plane.match(qw, t.icp_max_distance)
            r = np.full(len(qw), t.icp_max_distance)
            r[m.ok] = np.abs(m.r)
            fit.cost += t.icp_weight * float((weight * huber(r, k)).sum())
            fit.plane, fit.plane_points, fit.plane_weight = m, qw[m.ok], t.icp_weight * weight[m.ok]
        if plane and photo is not None and len(photo.points) and t.photometric_weight > 0:
            qp = photo.points.cam @ pose[:3, :3].T + pose[:3, 3]
            pm = photo.target.match(qp, photo.points.value)
            r = np.full(len(qp), self.photo_unmatched)
            r[pm.ok] = np.abs(pm.r)
            fit.cost += t.photometric_weight * float(huber(r, t.photometric_huber).sum())
            fit.photo, fit.photo_points = pm, qp[pm.ok]
        return fit

    def _surface_distance(self, q: np.ndarray, sdf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(band [N] bool, dist [N] metres) of world points q [N,3] with SDF sdf [N] (truncation
        units, float64): band = inside the map box, finite and within ``surface_band`` (those
        carry a gradient); dist = |sdf| there, one truncation elsewhere."""
        trunc = self.cfg.model.truncation
        lo, hi = self.model.bounds.cpu().numpy().astype(np.float64)
        a = np.abs(sdf)
        band = ((q >= lo) & (q <= hi)).all(axis=1) & (a < self.surface_band)  # NaN, inf: False
        return band, np.where(band, a * trunc, trunc)

    def _surface_system(self, fit: SurfaceFit) -> NormalEquations:
        """Gauss-Newton normal equations of the left update at ``fit``'s pose."""
        t = self.cfg.tracking
        trunc = self.cfg.model.truncation
        hess, g = np.zeros((6, 6)), np.zeros(6)
        stats = [0.0, 0]  # sum(w r^2), residual count

        def add(normal: np.ndarray, q: np.ndarray, r: np.ndarray, w: np.ndarray, k: float = t.sdf_huber) -> None:
            sq, count = add_residuals(hess, g, normal, q, r, w, k)
            stats[0] += sq
            stats[1] += count

        if fit.band.any():  # points off the band (or with a non-finite gradient) get weight 0
            grad = fit.grad * trunc  # d sdf(metres) / dx
            use = fit.band & np.isfinite(grad).all(axis=1)
            r = np.where(use, fit.sdf * trunc, 0.0)
            add(np.where(use[:, None], grad, 0.0), fit.points, r, np.where(use, fit.weight, 0.0))
        if fit.plane is not None and len(fit.plane.r):
            add(fit.plane.n, fit.plane_points, fit.plane.r, fit.plane_weight)
        geometry = hess.copy()
        if fit.photo is not None and len(fit.photo.r):
            add(fit.photo.n, fit.photo_points, fit.photo.r, np.full(len(fit.photo.r), t.photometric_weight),
                t.photometric_huber)
        return NormalEquations(hess, g, geometry, stats[0], stats[1], len(fit.dist))

    def align_surface(self, init: np.ndarray, pts: torch.Tensor, iterations: int, plane: bool = True,
                      photo: PhotoTerm | None = None) -> tuple[np.ndarray, np.ndarray, NormalEquations | None]:
        """Levenberg-Marquardt on the points' signed distances (and, with ``plane`` and a
        reference frame, point-to-plane distances and the ``photo`` term's intensity
        differences) from pose ``init`` [4,4]. Returns (pose [4,4], the points' SDF
        distances [N] metres at it, see :class:`SurfaceFit`, the last normal equations solved
        or None)."""
        pose = np.array(init, dtype=np.float64)  # the 6x6 algebra in numpy: torch's per-op cost dominates it
        fit = self._surface_fit(pose, pts, plane=plane, photo=photo)
        lam = 1e-3
        system = solved = None
        for i in range(iterations):
            if system is None:
                system = self._surface_system(fit)
            solved = system
            hess, g = system.hess, system.grad
            diag = np.diagonal(hess)
            if not diag.max() > 0:
                break
            damped = hess + lam * np.diag(diag.clip(min=1e-6 * diag.max()))
            step = -np.linalg.solve(damped, g)
            cand = se3_exp_np(step) @ pose
            converging = np.abs(step).max() < self.converged  # accepted, it ends the fit
            # neither the last step's nor a converging step's fit needs a system (its gradient)
            new = self._surface_fit(cand, pts, gradient=i + 1 < iterations and not converging, plane=plane, photo=photo)
            if new.cost < fit.cost:
                pose, fit, system, lam = cand, new, None, max(lam / 4, 1e-7)
                if converging:
                    break
            else:
                lam *= 8
        return pose, fit.dist, solved

    def relocalise(self, color: np.ndarray, pts: torch.Tensor, iterations: int,
                   good: float) -> tuple[np.ndarray, float] | None:
        """Find the camera far from where the local fits looked. First the ORB + PnP pose
        against the last well-tracked frame (:class:`FeatureRelocaliser`); if that is missing
        or its fit's residual is above ``good`` (metres), a search around the last good pose
        (its orientation kept): positions on a cubic grid of ``relocalise_step`` m within
        ``relocalise_radius`` m, each scored by the robust SDF cost of up to 128 of the points
        pts [N,3] (one batched forward), the ``relocalise_candidates`` cheapest kept. Every
        candidate is refined by ``iterations`` Levenberg-Marquardt steps on all points.
        Returns (pose [4,4], median point-to-surface distance m) of the best, or None when
        re-localisation is off or found nothing."""
        t = self.cfg.tracking
        best: tuple[np.ndarray, float] | None = None

        def refine(init: np.ndarray) -> None:  # SDF only: the last frame's planes are far away now
            nonlocal best
            pose, d, _ = self.align_surface(init, pts, iterations, plane=False)
            res = float(np.median(d))
            if best is None or res < best[1]:
                best = (pose, res)

        located = self.features.locate(color) if self.features is not None else None
        if located is not None:
            refine(located[0])
        if (best is None or best[1] > good) and t.relocalise_radius > 0:
            for init in self._grid_candidates(pts):
                refine(init)
        return best

    def _grid_candidates(self, pts: torch.Tensor) -> list[np.ndarray]:
        """The ``relocalise_candidates`` best poses of the position grid around the last good
        pose, by the robust SDF cost of up to 128 of the camera points pts [N,3]."""
        t = self.cfg.tracking
        k = int(t.relocalise_radius / t.relocalise_step)
        axis = np.arange(-k, k + 1) * t.relocalise_step
        grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
        offsets = grid[np.linalg.norm(grid, axis=1) <= t.relocalise_radius + 1e-9]  # [K,3] world metres
        sub = pts[torch.randperm(len(pts), generator=self.gen)[:128]].cpu().numpy().astype(np.float64)
        base = np.asarray(self.prev, np.float64)
        q = (sub @ base[:3, :3].T + base[:3, 3])[None] + offsets[:, None]  # [K,m,3]
        flat = q.reshape(-1, 3).astype(np.float32)
        sdf = self.model.sdf_and_gradient(torch.from_numpy(flat).to(pts.device), gradient=False)[0]
        _, dist = self._surface_distance(flat.astype(np.float64), sdf.cpu().numpy().astype(np.float64))
        weight = (1.0 / sub[:, 2] ** 2)[None]
        cost = (weight * huber(dist.reshape(q.shape[:2]), t.sdf_huber)).sum(axis=1)  # [K]
        out = []
        for i in np.argsort(cost, kind="stable")[: t.relocalise_candidates]:
            init = self.prev.copy()
            init[:3, 3] += offsets[i]
            out.append(init)
        return out

    def surface_residual(self, pose: np.ndarray, pts: torch.Tensor) -> float:
        """Median point-to-surface distance (metres) of camera points pts [N,3] at ``pose``."""
        fit = self._surface_fit(np.asarray(pose, np.float64), pts, gradient=False, plane=False)
        return float(np.median(fit.dist))

    # --- one frame ----------------------------------------------------------------------
    def track(self, color: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None = None) -> TrackResult:
        """Estimate the camera-to-world pose of one frame, on ``tracking.threads`` torch threads.

        color: [H,W,3] uint8; depth: [H,W] metres; confidence: [h,w] in 0..1 at any resolution
        (nearest-resampled) or None. The first frame gets the identity (or ``set_pose``'s pose).
        """
        threads = torch.get_num_threads()
        if self.cfg.tracking.threads:
            torch.set_num_threads(self.cfg.tracking.threads)
        try:
            return self._track(color, depth, confidence)
        finally:
            torch.set_num_threads(threads)

    def _track(self, color: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None) -> TrackResult:
        cam, t = self.camera, self.cfg.tracking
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
        prediction = self.initial_guess()
        if t.method != "sdf":  # the rendering loss needs the whole frame as tensors
            depth_t = torch.from_numpy(d.reshape(-1)).to(self.device)
            color_t = torch.from_numpy(color.reshape(-1, 3).astype(np.float32) / 255.0).to(self.device)
            prob = (depth_t > 0).float()
            if confidence is not None and t.confidence_sampling:
                conf = np.asarray(confidence, dtype=np.float32)
                ys = np.minimum(np.arange(cam.height) * conf.shape[0] // cam.height, conf.shape[0] - 1)
                xs = np.minimum(np.arange(cam.width) * conf.shape[1] // cam.width, conf.shape[1] - 1)
                c = np.nan_to_num(conf[ys][:, xs], nan=0.0).clip(0, 1).reshape(-1)
                prob = prob * (torch.from_numpy(c).to(self.device) + 1e-3)
        if t.method == "render":
            valid_idx = torch.nonzero(depth_t > 0).squeeze(1)
            limit = self.max_residual

            def estimate(init: np.ndarray, scale: int) -> tuple[np.ndarray, float, NormalEquations | None]:
                pose, _ = self._optimise(init, color_t, depth_t, prob, scale * t.iterations)
                return pose, self.residual(pose, depth_t, valid_idx), None
        else:
            pts = self.surface_points(d, confidence)
            fine = self.surface_points(d, confidence, t.final_points) if t.final_iterations > 0 else None
            limit = self.max_surface_residual * self.cfg.model.truncation
            levels: list[ImageLevel] | None = None
            terms: list[PhotoTerm] = []  # finest first
            if t.photometric_weight > 0 and self.photo is not None:
                # the depth terms degenerate (1 = every frame): at the last frame's pose, or here
                depth = self.depth or self._depth_constraint(self._surface_system(self._surface_fit(prediction, pts)),
                                                             prediction)
                if t.degenerate_spread >= 1 or depth.degenerate:
                    levels = self._pyramid(color, d)
                    terms = [PhotoTerm(select_pixels(lv, t.photometric_points, t.photometric_min_gradient), ref)
                             for lv, ref in zip(levels, self.photo.targets())]
            photo = terms[0] if terms else None

            def estimate(init: np.ndarray, scale: int) -> tuple[np.ndarray, float, NormalEquations | None]:
                pose = init
                for term in terms[:0:-1]:  # coarse to fine: a motion of pixels is under one up there
                    pose = self.align_texture(pose, depth.geometry, term, scale * t.photometric_level_iterations)
                pose, dist, system = self.align_surface(pose, pts, scale * t.sdf_iterations, photo=photo)
                if fine is not None:
                    pose, dist, last = self.align_surface(pose, fine, t.final_iterations, photo=photo)
                    system = last or system
                if t.method == "sdf":
                    return pose, float(np.median(dist)), system
                pose, _ = self._optimise(pose, color_t, depth_t, prob, scale * t.refine_iterations)
                return pose, self.surface_residual(pose, pts), system

        pose, res, system = estimate(prediction, 1)
        recovered = relocalised = False
        if res > limit and self.prev2 is not None:
            pose_b, res_b, system_b = estimate(self.prev, 2)
            if res_b < res:
                pose, res, system, recovered = pose_b, res_b, system_b, True
        trunc = self.cfg.model.truncation
        suspicious = (self.typical_residual is not None and res > self.relocalise_floor * trunc
                      and res > t.relocalise_factor * self.typical_residual)
        if res > limit or suspicious:
            pts_r = pts if t.method != "render" else self.surface_points(d, confidence)
            typical = self.typical_residual if self.typical_residual is not None else limit
            found = self.relocalise(color, pts_r, 2 * t.sdf_iterations, good=t.relocalise_factor * typical)
            if found is not None and found[1] <= self.max_surface_residual * trunc:
                pose_c = found[0]
                system_c = None
                if t.method != "sdf":  # the mode's own estimate and residual from there
                    pose_c, res_c, system_c = estimate(pose_c, 1)
                else:
                    res_c = found[1]
                if res_c < self.relocalise_gain * res:
                    pose, res, system, relocalised = pose_c, res_c, system_c, True
        ok = res <= limit
        if ok:
            self.set_pose(pose)
            self.typical_residual = res if self.typical_residual is None else 0.9 * self.typical_residual + 0.1 * res
            if self.features is not None and (relocalised or not suspicious):  # a trusted reference
                self.features.remember(color, d, pose)
            if t.icp_weight > 0 and t.method != "render":
                self.plane = PlaneTarget(d, pose, cam)
            if relocalised:
                self.prev2 = None  # the velocity across a jump means nothing
        else:  # lost: keep the last good pose, drop the velocity prior
            self.prev2 = None
        result = TrackResult(pose, ok, res, n_valid, recovered, relocalised)
        if t.method != "render":
            if system is None:  # re-localised: the map's normal equations at the pose it found
                system = self._surface_system(self._surface_fit(pose, pts, plane=False))
            depth = self._report_constraint(result, system)
            self.depth = depth if ok else None
            if ok and t.photometric_weight > 0:  # after the report: its reference is this frame's predecessor
                self.photo = PhotoReference(color, d, pose, cam, t.photometric_levels, t.photometric_blur, levels)
        return result

    def _report_constraint(self, result: TrackResult, system: NormalEquations) -> DepthConstraint:
        """Fill ``result``'s information matrix and degeneracy from the final normal equations:
        where the depth terms alone are anisotropic (spread below ``degenerate_spread``), the
        directions of the whole system, and of the depth terms alone, whose information per
        depth point is below ``degenerate_information``. A furnished room seen from afar has
        little information per point in every direction, evenly: not degenerate. Returns the
        depth terms' :class:`DepthConstraint` at the pose."""
        t = self.cfg.tracking
        result.information = system.information
        depth = self._depth_constraint(system, result.pose)
        if depth.spread < t.degenerate_spread:
            whole = analyse(system.hess / max(system.points, 1), result.pose, t.degenerate_information)
            result.degenerate, result.weak_directions = whole.degenerate, whole.weak
            result.geometry_degenerate = depth.degenerate
        return depth
