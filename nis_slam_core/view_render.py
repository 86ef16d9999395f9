"""Rendering a trained map from any camera, with no depth measurement (novel views, AR).

Training renders rays around a *measured* depth (``render.sample_depths``). A novel view has
none, so each ray first searches for its surface, then is rendered with the same bell weights
as in training (``render.render_rays``):

1. **Coarse search**: SDF-only samples every ``step`` metres (along the optical axis) from the
   ray's start to its end (``[near, far]`` clipped to the map box), evaluated in growing
   segments (4, 8, ... ``segment`` samples) so that a ray stops at its first
   positive-to-negative zero crossing. A step below the truncation distance cannot jump over
   the supervised negative band ``[surface, surface + truncation]``. A crossing counts only if
   the SDF ``confirm`` truncations behind it is clearly negative, as behind a real surface:
   shallow dips of under-fitted free space ("floaters") are stepped over (a ray with nothing
   better keeps its first crossing).
2. **Refinement**: ``refine_iterations`` regula-falsi steps inside the bracketing interval.
3. **Rendering**: ``n_fine`` samples evenly spread over ``root +- fine_range``, bell-weighted
   (``render.bell_weights``) into colour, depth and class probabilities.

Rays with no crossing are background: depth 0, ``background`` colour, ``ignore_label``,
confidence 0. Confidence is the rendered probability of the chosen class.

Speed: with ``prepass = f > 1`` a 1/f-resolution depth image is searched first; a full-resolution
ray then starts its search ``prepass_margin`` in front of the nearest surface of the 3x3
low-resolution neighbourhood around it (from ``near`` where that neighbourhood has a
background ray). This skips the free space in front of surfaces; a surface narrower than about
``f`` pixels that all nine low-resolution rays miss can be lost. ``prepass = 1`` searches
every ray over its whole extent.

Memory is bounded by ``tile_pixels``: rays are processed that many at a time (at most
``tile_pixels * max(segment, n_fine)`` decoded points at once). Results do not depend on the
tile size (up to the last bit of batched matrix products). Everything runs under
``torch.no_grad`` on the map's device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import minimum_filter

from .geometry import Intrinsics
from .model import ImplicitMap
from .render import Rays, pixel_rays, render_rays

IGNORE_LABEL = 255
"""Class id of background pixels (matches the synthetic scenes' void label and the default
ignore label of ``eval.semantic``)."""


@dataclass(frozen=True)
class ViewRenderOptions:
    """How novel views are rendered. ``None`` fields take the map config's value.

    tile_pixels: rays per tile; step: coarse sample spacing (metres along the optical axis;
    None: 0.75 * truncation); segment: most coarse samples evaluated per ray at once;
    refine_iterations: regula-falsi steps; confirm: truncations behind a crossing where the SDF
    must be below ``-confirm / 2`` for it to count (0 = off; see ``surface_search``); n_fine:
    rendering samples; fine_range: their half-width (metres; None: 3 * delta); near, far,
    delta: metres (None: ``cfg.render``); prepass: resolution divisor of the free-space-skipping pre-pass (1 = off); prepass_margin:
    metres (None: 2 * truncation); color / semantics: decode them (off: depth only);
    background: RGB in 0..1 of rays with no surface; ignore_label: their class id.
    """

    tile_pixels: int = 4096
    step: float | None = None
    segment: int = 16
    refine_iterations: int = 3
    confirm: float = 1.0
    n_fine: int = 8
    fine_range: float | None = None
    near: float | None = None
    far: float | None = None
    delta: float | None = None
    prepass: int = 4
    prepass_margin: float | None = None
    color: bool = True
    semantics: bool = True
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ignore_label: int = IGNORE_LABEL

    def __post_init__(self) -> None:
        for name, least in (("tile_pixels", 1), ("segment", 1), ("n_fine", 2), ("prepass", 1)):
            if int(getattr(self, name)) < least:
                raise ValueError(f"ViewRenderOptions.{name} must be >= {least}, got {getattr(self, name)}")
        if self.refine_iterations < 0:
            raise ValueError(f"ViewRenderOptions.refine_iterations must be >= 0, got {self.refine_iterations}")
        if not (np.isfinite(self.confirm) and self.confirm >= 0):
            raise ValueError(f"ViewRenderOptions.confirm must be a finite number >= 0, got {self.confirm}")
        for name in ("step", "fine_range", "near", "far", "delta", "prepass_margin"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"ViewRenderOptions.{name} must be a finite number >= 0, got {value}")
        for name in ("step", "delta"):
            if getattr(self, name) == 0:
                raise ValueError(f"ViewRenderOptions.{name} must be > 0")


@dataclass(frozen=True)
class _Resolved:
    """Options with every default filled in from the map config (metres)."""

    step: float
    near: float
    far: float
    delta: float
    fine_range: float
    margin: float


def _resolve(model: ImplicitMap, opts: ViewRenderOptions) -> _Resolved:
    r, tr = model.cfg.render, model.cfg.model.truncation
    near = r.near if opts.near is None else opts.near
    far = r.far if opts.far is None else opts.far
    if not far > near:
        raise ValueError(f"view rendering needs far > near, got near={near} far={far}")
    delta = r.delta if opts.delta is None else opts.delta
    return _Resolved(
        step=0.75 * tr if opts.step is None else opts.step,
        near=near,
        far=far,
        delta=delta,
        fine_range=3.0 * delta if opts.fine_range is None else opts.fine_range,
        margin=2.0 * tr if opts.prepass_margin is None else opts.prepass_margin,
    )


@dataclass
class PixelRender:
    """Rendered rays [R]: hit bool; depth float32 metres (0 = no surface); color float32 [R,3]
    in 0..1 or None; labels int64 or None; confidence float32 in 0..1 or None."""

    hit: np.ndarray
    depth: np.ndarray
    color: np.ndarray | None
    labels: np.ndarray | None
    confidence: np.ndarray | None


@dataclass
class RenderedView:
    """A rendered image of H x W pixels: hit bool [H,W]; depth float32 [H,W] metres along the
    optical axis (0 = no surface); color float32 [H,W,3] in 0..1; labels int64 [H,W] class ids
    (``ignore_label`` = no surface); confidence float32 [H,W] in 0..1. Colour, labels and
    confidence are None when not rendered."""

    hit: np.ndarray
    depth: np.ndarray
    color: np.ndarray | None
    labels: np.ndarray | None
    confidence: np.ndarray | None


def _box_interval(rays: Rays, bounds: torch.Tensor, near: float, far: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-ray [start, end] depth interval: [near, far] clipped to the map box (slab test).
    Rays that miss the box get start > end."""
    d = rays.directions
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t0 = (bounds[0] - rays.origins) / safe
    t1 = (bounds[1] - rays.origins) / safe
    enter = torch.minimum(t0, t1).amax(dim=1).clamp(min=near)
    leave = torch.maximum(t0, t1).amin(dim=1).clamp(max=far)
    return enter, leave


def _sdf_at(model: ImplicitMap, rays: Rays, z: torch.Tensor) -> torch.Tensor:
    """SDF [R,K] (truncation units) at depths z [R,K] along the rays."""
    pts = rays.origins[:, None, :] + z[..., None] * rays.directions[:, None, :]
    return model.sdf(pts.reshape(-1, 3)).reshape(z.shape)


@torch.no_grad()
def surface_search(model: ImplicitMap, rays: Rays, start: torch.Tensor, end: torch.Tensor,
                   step: float, segment: int = 16, refine_iterations: int = 3,
                   confirm: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """First positive-to-negative SDF zero crossing of each ray in [start, end] (depths [R]).

    Returns (hit bool [R], depth float [R] metres of the refined crossing, 0 where no hit).
    Coarse samples are ``start + k * step`` (clamped to ``end``), evaluated in segments of 4, 8,
    ... up to ``segment`` samples; a ray stops being sampled after the segment holding its first
    crossing. With ``confirm = c > 0`` a crossing only counts when the SDF ``c`` truncation
    distances behind it is below ``-c / 2`` (half what a true surface gives there): shallow dips
    of an under-fitted free space ("floaters") are skipped and the search goes on behind them;
    a ray with no confirmed crossing takes its first unconfirmed one.
    """
    n = start.shape[0]
    dev = start.device
    tr = model.cfg.model.truncation
    hit = torch.zeros(n, dtype=torch.bool, device=dev)
    za, sa = torch.zeros(n, device=dev), torch.zeros(n, device=dev)
    zb, sb = torch.zeros(n, device=dev), torch.zeros(n, device=dev)
    has_dip = torch.zeros(n, dtype=torch.bool, device=dev)
    da, dsa, db, dsb = (torch.zeros(n, device=dev) for _ in range(4))
    z_prev = start.clone()
    s_prev = _sdf_at(model, rays, start[:, None])[:, 0]
    k = torch.zeros(n, device=dev, dtype=start.dtype)  # coarse steps done per ray
    active = torch.nonzero(start < end).squeeze(1)
    size = min(4, segment)  # segments grow 4, 8, ... up to ``segment`` samples
    while active.numel():
        sub = Rays(rays.origins[active], rays.directions[active])
        steps = k[active, None] + torch.arange(1, size + 1, device=dev, dtype=start.dtype)
        z = torch.minimum(start[active, None] + step * steps, end[active, None])
        s = _sdf_at(model, sub, z)
        zz = torch.cat([z_prev[active, None], z], dim=1)
        ss = torch.cat([s_prev[active, None], s], dim=1)
        cross = (ss[:, :-1] > 0) & (ss[:, 1:] <= 0)
        found = cross.any(dim=1)
        first = torch.argmax(cross.to(torch.int8), dim=1, keepdim=True)
        a, fa = zz.gather(1, first).squeeze(1), ss.gather(1, first).squeeze(1)
        b, fb = zz.gather(1, first + 1).squeeze(1), ss.gather(1, first + 1).squeeze(1)
        resume = torch.zeros_like(found)
        if confirm > 0 and bool(found.any()):
            f_idx = torch.nonzero(found).squeeze(1)
            zc = a[f_idx] + (b[f_idx] - a[f_idx]) * fa[f_idx] / (fa[f_idx] - fb[f_idx])
            behind = _sdf_at(model, Rays(sub.origins[f_idx], sub.directions[f_idx]), (zc + confirm * tr)[:, None])[:, 0]
            resume[f_idx[behind >= -0.5 * confirm]] = True
            found &= ~resume
            keep = active[resume] if bool(resume.any()) else active[:0]
            first_dip = keep[~has_dip[keep]]  # the first unconfirmed crossing: the fallback
            sel = ~has_dip[keep]
            has_dip[first_dip] = True
            da[first_dip], dsa[first_dip] = a[resume][sel], fa[resume][sel]
            db[first_dip], dsb[first_dip] = b[resume][sel], fb[resume][sel]
        idx = active[found]
        hit[idx] = True
        za[idx], sa[idx], zb[idx], sb[idx] = a[found], fa[found], b[found], fb[found]
        last = torch.full_like(k[active], float(size))
        last[resume] = first[resume, 0].to(last.dtype) + 1  # go on from the sample behind the dip
        pick = last.long()[:, None] - 1
        z_prev[active] = z.gather(1, pick).squeeze(1)
        s_prev[active] = s.gather(1, pick).squeeze(1)
        k[active] += last
        active = active[~found & (z_prev[active] < end[active])]
        size = min(2 * size, segment)
    fallback = has_dip & ~hit  # rays whose only crossings were unconfirmed take the first one
    hit |= fallback
    za, sa = torch.where(fallback, da, za), torch.where(fallback, dsa, sa)
    zb, sb = torch.where(fallback, db, zb), torch.where(fallback, dsb, sb)
    depth = torch.zeros(n, device=dev)
    idx = torch.nonzero(hit).squeeze(1)
    if idx.numel() == 0:
        return hit, depth
    sub = Rays(rays.origins[idx], rays.directions[idx])
    a, fa, b, fb = za[idx], sa[idx], zb[idx], sb[idx]
    for _ in range(refine_iterations):  # regula falsi: fa > 0 >= fb throughout
        m = a + (b - a) * fa / (fa - fb)
        fm = _sdf_at(model, sub, m[:, None])[:, 0]
        pos = fm > 0
        a, fa = torch.where(pos, m, a), torch.where(pos, fm, fa)
        b, fb = torch.where(pos, b, m), torch.where(pos, fb, fm)
    depth[idx] = a + (b - a) * fa / (fa - fb)
    return hit, depth


def _render_tile(model: ImplicitMap, rays: Rays, start: torch.Tensor, end: torch.Tensor,
                 opts: ViewRenderOptions, res: _Resolved) -> dict[str, torch.Tensor]:
    n, dev = start.shape[0], start.device
    hit, z0 = surface_search(model, rays, start, end, res.step, opts.segment, opts.refine_iterations, opts.confirm)
    out = {"hit": hit, "depth": torch.zeros(n, device=dev)}
    if opts.color:
        out["color"] = torch.tensor(opts.background, dtype=torch.float32, device=dev).repeat(n, 1)
    if opts.semantics:
        out["labels"] = torch.full((n,), opts.ignore_label, dtype=torch.int64, device=dev)
        out["confidence"] = torch.zeros(n, device=dev)
    idx = torch.nonzero(hit).squeeze(1)
    if idx.numel() == 0:
        return out
    offs = torch.linspace(-res.fine_range, res.fine_range, opts.n_fine, device=dev)
    z = (z0[idx, None] + offs).clamp(min=res.near)
    r = render_rays(model, Rays(rays.origins[idx], rays.directions[idx]), z, res.delta,
                    color=opts.color, semantics=opts.semantics)
    out["depth"][idx] = r.depth
    if opts.color:
        out["color"][idx] = r.rgb
    if opts.semantics:
        conf, lab = r.sem_prob.max(dim=1)
        out["labels"][idx] = lab
        out["confidence"][idx] = conf.clamp(0.0, 1.0)
    return out


def _check_pose(pose) -> torch.Tensor:
    p = np.asarray(pose.detach().cpu() if isinstance(pose, torch.Tensor) else pose, dtype=np.float64)
    if p.shape != (4, 4) or not np.all(np.isfinite(p)):
        raise ValueError(f"camera pose must be a finite 4x4 camera-to-world matrix, got shape {p.shape}")
    return torch.tensor(p, dtype=torch.float32)


TileFn = Callable[[Rays, torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]


def _over_tiles(model: ImplicitMap, pose, camera: Intrinsics, u, v, start, tile_pixels: int,
                res: _Resolved, fn: TileFn) -> dict[str, np.ndarray]:
    """Run ``fn(rays, start, end)`` on the rays through pixels (u, v), ``tile_pixels`` at a
    time, under no_grad; concatenated numpy outputs."""
    dev = model.bounds.device
    c2w = _check_pose(pose).to(dev)
    u_t = torch.as_tensor(np.asarray(u, np.float32).reshape(-1), device=dev)
    v_t = torch.as_tensor(np.asarray(v, np.float32).reshape(-1), device=dev)
    if u_t.shape != v_t.shape:
        raise ValueError(f"u and v must have the same length, got {u_t.shape[0]} and {v_t.shape[0]}")
    n = u_t.shape[0]
    start_t = None
    if start is not None:
        start_t = torch.as_tensor(np.asarray(start, np.float32).reshape(-1), device=dev)
        if start_t.shape[0] != n or not bool(torch.all(torch.isfinite(start_t))):
            raise ValueError("start must hold one finite depth per pixel")
    parts: dict[str, list[torch.Tensor]] = {}
    with torch.no_grad():
        for i in range(0, max(n, 1), tile_pixels):  # an empty batch still yields empty outputs
            sl = slice(i, min(n, i + tile_pixels))
            rays = pixel_rays(c2w, u_t[sl], v_t[sl], camera)
            lo, hi = _box_interval(rays, model.bounds, res.near, res.far)
            if start_t is not None:
                lo = torch.maximum(lo, start_t[sl])
            for key, val in fn(rays, lo, hi).items():
                parts.setdefault(key, []).append(val.cpu())
    return {k: torch.cat(v).numpy() for k, v in parts.items()}


def render_pixels(model: ImplicitMap, pose, camera: Intrinsics, u: np.ndarray, v: np.ndarray,
                  opts: ViewRenderOptions = ViewRenderOptions(), start: np.ndarray | None = None) -> PixelRender:
    """Render the rays through pixels (u, v) [R] (pixel centres at integers) of ``camera`` at
    ``pose`` [4,4] camera-to-world. ``start`` [R] (metres, optional): depth from which each
    ray's surface search begins (never before ``near``)."""
    res = _resolve(model, opts)
    out = _over_tiles(model, pose, camera, u, v, start, opts.tile_pixels, res,
                      lambda rays, lo, hi: _render_tile(model, rays, lo, hi, opts, res))
    return PixelRender(
        hit=out["hit"],
        depth=out["depth"].astype(np.float32),
        color=out["color"].astype(np.float32) if opts.color else None,
        labels=out["labels"] if opts.semantics else None,
        confidence=out["confidence"].astype(np.float32) if opts.semantics else None,
    )


def prepass_start(model: ImplicitMap, pose, camera: Intrinsics, opts: ViewRenderOptions = ViewRenderOptions()) -> np.ndarray:
    """Search-start depths [H,W] (metres) from a 1/``opts.prepass``-resolution surface search:
    ``prepass_margin`` in front of the nearest surface of the 3x3 low-resolution neighbourhood,
    ``near`` where that neighbourhood has a ray with no surface."""
    res = _resolve(model, opts)
    f = int(opts.prepass)
    h, w = camera.height, camera.width
    hl, wl = -(-h // f), -(-w // f)
    vl, ul = np.mgrid[0:hl, 0:wl]
    u = np.minimum(ul * f + (f - 1) / 2.0, w - 1)
    v = np.minimum(vl * f + (f - 1) / 2.0, h - 1)

    def search(rays: Rays, lo: torch.Tensor, hi: torch.Tensor) -> dict[str, torch.Tensor]:
        hit, depth = surface_search(model, rays, lo, hi, res.step, opts.segment, opts.refine_iterations, opts.confirm)
        return {"hit": hit, "depth": depth}

    low = _over_tiles(model, pose, camera, u.ravel(), v.ravel(), None, opts.tile_pixels, res, search)
    first = np.where(low["hit"], low["depth"], res.near).reshape(hl, wl)
    first = minimum_filter(first, size=3, mode="nearest")
    start = np.maximum(first - res.margin, res.near)
    rows = np.minimum(np.arange(h) // f, hl - 1)
    cols = np.minimum(np.arange(w) // f, wl - 1)
    return start[rows[:, None], cols[None, :]].astype(np.float32)


def render_view(model: ImplicitMap, pose, camera: Intrinsics, opts: ViewRenderOptions = ViewRenderOptions()) -> RenderedView:
    """Render the whole image of ``camera`` (its width x height) at ``pose`` [4,4]
    camera-to-world: colour, depth, labels and confidence (see the module docstring)."""
    h, w = camera.height, camera.width
    v, u = np.mgrid[0:h, 0:w]
    start = prepass_start(model, pose, camera, opts).ravel() if opts.prepass > 1 else None
    px = render_pixels(model, pose, camera, u.ravel(), v.ravel(), opts, start)
    return RenderedView(
        hit=px.hit.reshape(h, w),
        depth=px.depth.reshape(h, w),
        color=None if px.color is None else px.color.reshape(h, w, 3),
        labels=None if px.labels is None else px.labels.reshape(h, w),
        confidence=None if px.confidence is None else px.confidence.reshape(h, w),
    )


# --------------------------------------------------------------------------- image files

def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Depth [H,W] metres -> uint16 millimetres (rounded; 0 stays 0 = no surface; beyond
    65.535 m clipped)."""
    return np.clip(np.round(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def view_images(view: RenderedView) -> dict[str, np.ndarray]:
    """The image files of one view: ``color`` uint8 [H,W,3] RGB, ``depth`` uint16 mm,
    ``labels`` uint8 (uint16 when an id exceeds 255) and ``confidence`` uint8 (255 = 1.0);
    colour, labels and confidence only when rendered."""
    out = {"depth": depth_to_mm(view.depth)}
    if view.color is not None:
        out["color"] = np.clip(np.round(view.color * 255.0), 0, 255).astype(np.uint8)
    if view.labels is not None:
        top = int(view.labels.max()) if view.labels.size else 0
        out["labels"] = view.labels.astype(np.uint8 if top < 256 else np.uint16)
        out["confidence"] = np.clip(np.round(view.confidence * 255.0), 0, 255).astype(np.uint8)
    return out


def sheet_rows(n_views: int, max_rows: int = 16) -> list[int]:
    """Indices of the views a contact sheet shows: all, or ``max_rows`` evenly spread."""
    return sorted({int(i) for i in np.linspace(0, n_views - 1, min(max_rows, n_views)).round()})


def contact_sheet(views: list[RenderedView], n_classes: int, panel_width: int = 240,
                  max_depth: float | None = None) -> np.ndarray:
    """uint8 [H,W,3] picture with one row per view (pick them with :func:`sheet_rows`):
    colour | depth (turbo up to ``max_depth``, default the largest depth; black = no surface) |
    labels (``mesh.default_palette``; black = none) | confidence (grey), each panel
    ``panel_width`` pixels wide."""
    import cv2

    from .mesh import default_palette
    from .synthetic.generate import depth_image_rgb

    if not views:
        raise ValueError("contact_sheet needs at least one view")
    top = max_depth or max(float(v.depth.max()) for v in views) or 1.0
    palette = np.zeros((max(n_classes, 1) + 1, 3), np.uint8)
    palette[:-1] = default_palette(max(n_classes, 1))
    rows = []
    for v in views:
        h, w = v.depth.shape
        blank = np.zeros((h, w, 3), np.uint8)
        color = blank if v.color is None else np.clip(np.round(v.color * 255), 0, 255).astype(np.uint8)
        labels = blank
        conf = blank
        if v.labels is not None:
            lab = np.where((v.labels >= 0) & (v.labels < n_classes), v.labels, len(palette) - 1)
            labels = palette[lab]
            conf = np.repeat(np.clip(np.round(v.confidence * 255), 0, 255).astype(np.uint8)[..., None], 3, -1)
        row = np.concatenate([color, depth_image_rgb(v.depth, top), labels, conf], axis=1)
        scale = panel_width / w
        rows.append(cv2.resize(row, (4 * panel_width, max(1, round(h * scale))), interpolation=cv2.INTER_AREA
                               if scale < 1 else cv2.INTER_NEAREST))
    return np.concatenate(rows, axis=0)
