"""The hybrid implicit semantic map: lattice features + positional encoding -> SDF, colour, class.

Paper Sec. Tetrahedron-based Representation: the geometry MLP decodes [PE(p), F(p)] into a
signed distance and a 15-d latent h; the colour MLP decodes [F(p), h] (sigmoid); the semantic
MLP decodes [PE(p), h] with h detached (stop-gradient from semantics to geometry).

The SDF output is in units of the truncation distance (``ModelConfig.truncation``, metres):
``sdf = 1`` is free space at least one truncation in front of a surface.

Parameters travel between processes as a :class:`MapSnapshot` (flat float32 array + layout +
version), never as a pickle.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import MAX_CLASSES, ConfigError, EncodingConfig, SlamConfig, config_from_dict, config_to_dict
from .fileio import atomic_write_bytes
from .encoding._kernels import kernel_applies, load_extension


def make_grid_encoding(cfg: EncodingConfig, extent: tuple[float, float, float]) -> nn.Module:
    """The multi-resolution feature encoding chosen by ``cfg.kind`` (lattice or cube ablation);
    ``extent`` (metres, the map box's sides) sizes coarse levels' tables unless
    ``cfg.table_sizing`` is "uniform"."""
    kwargs = dict(
        extent=extent if cfg.table_sizing == "scene" else None,
        n_levels=cfg.n_levels,
        n_features=cfg.n_features,
        log2_hashmap_size=cfg.log2_hashmap_size,
        finest_scale=cfg.finest_scale,
        coarsest_scale=cfg.coarsest_scale,
        backend=cfg.backend,
    )
    if cfg.kind == "permutohedral":
        from .encoding.permutohedral import PermutohedralEncoding

        return PermutohedralEncoding(**kwargs)
    from .encoding.hashgrid import HashGridEncoding

    return HashGridEncoding(**kwargs)


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    """Two fully connected layers with a ReLU between them (paper: 2 FC layers, 32 wide)."""
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_out))


@dataclass
class MapQuery:
    """Decoded properties of N points. sdf: [N] (truncation units); rgb: [N,3] in 0..1 or
    None; sem_logits: [N,C] or None."""

    sdf: torch.Tensor
    rgb: torch.Tensor | None
    sem_logits: torch.Tensor | None


@dataclass
class MapSnapshot:
    """A versioned, pickle-free copy of every map parameter and buffer.

    data: float32 [P] all tensors concatenated in ``names`` order; shapes: their shapes;
    bounds: [2,3] metres (min, max corner of the box the positional encoding normalises to).
    """

    version: int
    names: list[str]
    shapes: list[tuple[int, ...]]
    data: np.ndarray
    bounds: np.ndarray

    @property
    def n_classes(self) -> int | None:
        """The semantic classes of the map (the rows of the semantic MLP's last bias), or None."""
        biases = [shape for name, shape in zip(self.names, self.shapes)
                  if name.startswith("semantic.") and name.endswith(".bias")]
        return int(biases[-1][0]) if biases else None


def class_probabilities(logits: torch.Tensor) -> torch.Tensor:
    """softmax over the class axis of logits [N,C] -> [N,C]. Fewer than 16 classes are padded
    to 16 with -inf logits (probability 0) first: torch's CPU softmax over a last dimension
    shorter than its vector width takes a much slower path (about 7x, forward + backward, at
    13500 x 10 here)."""
    c = logits.shape[-1]
    if c >= 16:
        return torch.softmax(logits, dim=-1)
    padded = torch.nn.functional.pad(logits, (0, 16 - c), value=float("-inf"))
    return torch.softmax(padded, dim=-1)[..., :c]


class ImplicitMap(nn.Module):
    """Lattice-feature + PE implicit map of one scene.

    bounds: [2,3] metres, the box mapped to [0,1]^3 for the positional encoding (points outside
    still decode; the lattice itself is unbounded). n_classes: semantic classes C.
    """

    def __init__(self, cfg: SlamConfig, bounds: torch.Tensor | np.ndarray, n_classes: int):
        super().__init__()
        from .encoding.positional import PositionalEncoding

        self.cfg = cfg
        self.n_classes = int(n_classes)
        bounds = (bounds.detach().to("cpu", torch.float32).clone() if isinstance(bounds, torch.Tensor)
                  else torch.from_numpy(np.array(bounds, dtype=np.float32))).reshape(2, 3)
        if not torch.all(bounds[1] > bounds[0]):
            raise ValueError(f"map bounds must have max > min, got {bounds.tolist()}")
        self.register_buffer("bounds", bounds)
        with torch.random.fork_rng(devices=[]):  # seeded decoders, the caller's RNG untouched
            torch.manual_seed(cfg.model.seed)
            self.grid = make_grid_encoding(cfg.encoding, tuple((bounds[1] - bounds[0]).tolist()))
            self.pe = PositionalEncoding(cfg.encoding.n_frequencies)
            hidden, latent = cfg.model.hidden_dim, cfg.model.latent_dim
            self.geo = _mlp(self.pe.out_dim + self.grid.out_dim, hidden, 1 + latent)
            self.color = _mlp(self.grid.out_dim + latent, hidden, 3)
            self.semantic = _mlp(self.pe.out_dim + latent, hidden, self.n_classes)

    def normalize(self, points: torch.Tensor) -> torch.Tensor:
        """World metres [N,3] -> [0,1]^3 inside the map box."""
        return (points - self.bounds[0]) / (self.bounds[1] - self.bounds[0])

    def geometry(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sdf [N], latent [N,15], lattice features [N,L*F], PE [N,48]) at points [N,3] metres."""
        feats = self.grid(points)
        pe = self.pe(self.normalize(points))
        geo = self.geo(torch.cat([pe, feats], dim=-1))
        return geo[:, 0], geo[:, 1:], feats, pe

    def decode_color(self, feats: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """RGB [N,3] in 0..1 from lattice features and the geometry latent."""
        return torch.sigmoid(self.color(torch.cat([feats, latent], dim=-1)))

    def decode_semantics(self, pe: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """Class logits [N,C] from PE and the latent, both detached (stop-gradient: the
        semantic loss moves neither the geometry nor, through the sample positions, the poses)."""
        return self.semantic(torch.cat([pe.detach(), latent.detach()], dim=-1))

    def query(self, points: torch.Tensor, color: bool = True, semantics: bool = True) -> MapQuery:
        """Decode points [N,3] (world metres). Colour and semantics are skipped when not needed."""
        sdf, latent, feats, pe = self.geometry(points)
        rgb = self.decode_color(feats, latent) if color else None
        sem = self.decode_semantics(pe, latent) if semantics else None
        return MapQuery(sdf=sdf, rgb=rgb, sem_logits=sem)

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance [N] in truncation units at points [N,3] (world metres)."""
        return self.query(points, color=False, semantics=False).sdf

    def sdf_and_gradient(self, points: torch.Tensor,
                         gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(sdf [N] truncation units, d sdf / d points [N,3] per metre or None without
        ``gradient``) at points [N,3] world metres, for the tracker's Gauss-Newton steps on a
        frozen map (nothing flows to the parameters). One compiled call where the encoding
        kernels apply (CPU float32), else autograd through :meth:`sdf`; both agree to float
        rounding."""
        grid, lin1, lin2 = self.grid, self.geo[0], self.geo[2]
        if grid.backend == "compiled" and kernel_applies(points, grid.table):
            head = getattr(load_extension(), f"{grid.kernel}_sdf_head")
            with torch.no_grad():
                sdf, grad = head(points.contiguous(), grid.table, grid.offsets, grid.level_scale, grid.shift,
                                 self.bounds[0], self.bounds[1] - self.bounds[0], self.pe.powers, self.pe.phase,
                                 lin1.weight, lin1.bias, lin2.weight[0].contiguous(), float(lin2.bias[0]),
                                 gradient)
            return sdf, grad
        if not gradient:
            with torch.no_grad():
                return self.sdf(points), None
        x = points.detach().requires_grad_(True)
        with torch.enable_grad():
            sdf = self.sdf(x)
            (grad,) = torch.autograd.grad(sdf.sum(), x)
        return sdf.detach(), grad

    def features(self, points: torch.Tensor) -> torch.Tensor:
        """Multi-resolution lattice features [N, L*F] (for the smoothness term)."""
        return self.grid(points)

    def size_bytes(self) -> int:
        """Bytes of all learnable parameters (float32), the paper's 'memory' figure."""
        return sum(p.numel() * p.element_size() for p in self.parameters())

    # --- pickle-free transport and checkpoints -------------------------------------------
    def snapshot(self, version: int) -> MapSnapshot:
        """All parameters and buffers as one flat float32 array with its layout."""
        state = self.state_dict()
        names = list(state.keys())
        data = np.concatenate(
            [state[n].detach().to("cpu", torch.float32).reshape(-1).numpy() for n in names]
        ).astype(np.float32, copy=False)
        return MapSnapshot(
            version=int(version),
            names=names,
            shapes=[tuple(state[n].shape) for n in names],
            data=data,
            bounds=self.bounds.cpu().numpy().astype(np.float64),
        )

    def layout_matches(self, snap: MapSnapshot) -> bool:
        """Whether ``snap`` has this map's box, tensors and shapes (they follow the config, the
        number of classes and, through the level tables' split, the box)."""
        state = self.state_dict()
        same_box = np.array_equal(np.asarray(snap.bounds, np.float32), self.bounds.cpu().numpy())
        return same_box and list(state) == list(snap.names) and all(
            tuple(state[n].shape) == tuple(s) for n, s in zip(snap.names, snap.shapes))

    def load_snapshot(self, snap: MapSnapshot) -> None:
        """Overwrite parameters from a snapshot; a layout mismatch is a clear error."""
        state = self.state_dict()
        if list(state.keys()) != list(snap.names):
            raise ValueError("map snapshot layout does not match this map (different config?)")
        sizes = [int(np.prod(s)) for s in snap.shapes]
        if sum(sizes) != snap.data.size:
            raise ValueError(f"map snapshot holds {snap.data.size} values, layout needs {sum(sizes)}")
        if not np.all(np.isfinite(snap.data)):
            raise ValueError("map snapshot contains non-finite values")
        for name, shape in zip(snap.names, snap.shapes):  # validate everything before copying
            if tuple(state[name].shape) != tuple(shape):
                raise ValueError(f"map snapshot layout: {name} has shape {tuple(shape)}, expected {tuple(state[name].shape)}")
        offset = 0
        with torch.no_grad():
            for name, shape, size in zip(snap.names, snap.shapes, sizes):
                target = state[name]
                chunk = torch.from_numpy(snap.data[offset:offset + size].reshape(shape))
                target.copy_(chunk.to(target.dtype))
                offset += size


def save_checkpoint(path: str | Path, model: ImplicitMap, snap_version: int, extra: dict | None = None) -> None:
    """Write a map checkpoint as a pickle-free ``.npz`` (arrays + JSON metadata)."""
    snap = model.snapshot(snap_version)
    meta = {
        "format": "nis-slam-map/1",
        "version": snap.version,
        "names": snap.names,
        "shapes": [list(s) for s in snap.shapes],
        "n_classes": model.n_classes,
        "config": config_to_dict(model.cfg),
        "extra": extra or {},
    }
    buf = io.BytesIO()
    np.savez(buf, data=snap.data, bounds=snap.bounds, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[ImplicitMap, dict]:
    """Read a checkpoint written by :func:`save_checkpoint` (never unpickles). Returns (map, meta).

    What the file declares is checked before anything is allocated from it: the config's
    ranges (which cap the encoding tables and decoder sizes), ``n_classes`` within
    1..``MAX_CLASSES``, shapes that add up to the stored parameters, finite (2, 3) bounds."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"map checkpoint not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data, bounds = z["data"], z["bounds"]
            meta = json.loads(z["meta"].tobytes().decode())
    except (ValueError, KeyError, OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a nis-slam map checkpoint ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != "nis-slam-map/1":
        raise ValueError(f"{path}: unknown checkpoint format {meta.get('format') if isinstance(meta, dict) else meta!r}")
    try:
        cfg = config_from_dict(meta["config"])
        n_classes, shapes = meta["n_classes"], [tuple(int(n) for n in s) for s in meta["shapes"]]
        names, version = [str(n) for n in meta["names"]], int(meta["version"])
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad checkpoint metadata ({exc})") from None
    if isinstance(n_classes, bool) or not isinstance(n_classes, int) or not 1 <= n_classes <= MAX_CLASSES:
        raise ValueError(f"{path}: n_classes must be an integer in 1..{MAX_CLASSES}, got {n_classes!r}")
    if len(shapes) != len(names) or any(n < 0 for s in shapes for n in s) or \
            sum(int(np.prod(s)) for s in shapes) != data.size:
        raise ValueError(f"{path}: the declared parameter shapes do not match the {data.size} stored values")
    if bounds.shape != (2, 3) or not np.all(np.isfinite(bounds)):
        raise ValueError(f"{path}: bounds must be finite (2, 3), got shape {bounds.shape}")
    model = ImplicitMap(cfg, bounds, n_classes)
    try:
        model.load_snapshot(MapSnapshot(version, names, shapes, data, bounds))
    except (ValueError, RuntimeError, KeyError) as exc:
        raise ValueError(f"{path}: the parameters do not fit the declared map ({exc})") from None
    return model.to(device), meta
