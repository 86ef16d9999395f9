"""The project's own small Mask2Former-style segmenter (torch; exported to ONNX for inference).

Backbone CNN (strides 4..32) -> FPN pixel decoder (mask features at stride 4, memories at
strides 32/16/8) -> transformer decoder of learned queries with masked cross-attention,
round-robin over the scales -> class head [B, Q, C+1] and mask head [B, Q, H/4, W/4].
Attention is written with matmuls (no ``nn.MultiheadAttention``), so one exported ONNX file
serves any input size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class TinyMask2FormerConfig:
    """Sizes of :class:`TinyMask2Former`."""

    n_classes: int
    channels: tuple[int, int, int, int] = (24, 48, 64, 96)  # backbone at strides 4, 8, 16, 32
    dim: int = 64  # pixel decoder / transformer width
    n_queries: int = 16
    n_layers: int = 3  # decoder layers, cycling over strides 32, 16, 8
    n_heads: int = 4
    ffn_dim: int = 128


def _conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


def _separable(dim: int) -> nn.Sequential:
    """Depthwise 3x3 + pointwise 1x1 conv, each with BN + ReLU (cheap at stride 4)."""
    return nn.Sequential(
        nn.Conv2d(dim, dim, 3, 1, 1, groups=dim, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True),
        nn.Conv2d(dim, dim, 1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True),
    )


class Backbone(nn.Module):
    """[B, 3, H, W] -> features at strides 4, 8, 16, 32."""

    def __init__(self, channels: tuple[int, int, int, int]) -> None:
        super().__init__()
        c1, c2, c3, c4 = channels
        self.stem = nn.Sequential(_conv_bn(3, 16, 2), _conv_bn(16, c1, 2), _conv_bn(c1, c1))
        self.s8 = nn.Sequential(_conv_bn(c1, c2, 2), _conv_bn(c2, c2))
        self.s16 = nn.Sequential(_conv_bn(c2, c3, 2), _conv_bn(c3, c3))
        self.s32 = nn.Sequential(_conv_bn(c3, c4, 2), _conv_bn(c4, c4))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f4 = self.stem(x)
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        return [f4, f8, f16, self.s32(f16)]


class PixelDecoder(nn.Module):
    """FPN (separable smoothing convs): backbone features -> mask features [B, D, H/4, W/4]
    and memories at strides 32, 16, 8."""

    def __init__(self, channels: tuple[int, ...], dim: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in channels)
        self.smooth = nn.ModuleList(_separable(dim) for _ in channels)
        self.mask_proj = nn.Conv2d(dim, dim, 1)

    def forward(self, feats: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        outs: list[torch.Tensor] = []
        y = self.smooth[3](self.lateral[3](feats[3]))
        outs.append(y)
        for i in (2, 1, 0):
            lat = self.lateral[i](feats[i])
            y = self.smooth[i](lat + F.interpolate(y, size=lat.shape[-2:], mode="bilinear", align_corners=False))
            outs.append(y)
        return self.mask_proj(outs[3]), outs[:3]  # memories: strides 32, 16, 8


def sine_position(feat: torch.Tensor, dim: int) -> torch.Tensor:
    """2-D sine positional encoding of a [B, *, h, w] map -> [1, h*w, dim] (coords in 0..1)."""
    h, w = feat.shape[-2], feat.shape[-1]
    ys = (torch.arange(h, device=feat.device, dtype=feat.dtype) + 0.5) / h
    xs = (torch.arange(w, device=feat.device, dtype=feat.dtype) + 0.5) / w
    n = dim // 4
    freq = (2.0 ** torch.arange(n, device=feat.device, dtype=feat.dtype)) * math.pi
    py = ys[:, None] * freq[None]  # [h, n]
    px = xs[:, None] * freq[None]  # [w, n]
    ey = torch.cat([py.sin(), py.cos()], dim=1)[:, None, :].expand(h, w, 2 * n)
    ex = torch.cat([px.sin(), px.cos()], dim=1)[None, :, :].expand(h, w, 2 * n)
    return torch.cat([ey, ex], dim=2).reshape(1, h * w, 4 * n)


class Attention(nn.Module):
    """Multi-head attention from matmuls: q [B, Nq, D], k/v [B, Nk, D], bias [B, 1, Nq, Nk]."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim) for _ in range(4))

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        b = q.shape[0]
        split = lambda t: t.reshape(b, -1, self.heads, self.head_dim).transpose(1, 2)  # noqa: E731
        qh, kh, vh = split(self.q(q)), split(self.k(k)), split(self.v(v))
        scores = qh @ kh.transpose(-1, -2) * (1.0 / math.sqrt(self.head_dim))
        if bias is not None:
            scores = scores + bias
        out = scores.softmax(dim=-1) @ vh  # [B, heads, Nq, head_dim]
        return self.out(out.transpose(1, 2).reshape(b, -1, self.heads * self.head_dim))


class DecoderLayer(nn.Module):
    """Masked cross-attention, self-attention, FFN; post-norm (as in Mask2Former)."""

    def __init__(self, dim: int, heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.cross, self.self_attn = Attention(dim, heads), Attention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(inplace=True), nn.Linear(ffn_dim, dim))
        self.n1, self.n2, self.n3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, qpos: torch.Tensor, mem: torch.Tensor, pos: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        x = self.n1(x + self.cross(x + qpos, mem + pos, mem, bias))
        q = x + qpos
        x = self.n2(x + self.self_attn(q, q, x))
        return self.n3(x + self.ffn(x))


class TinyMask2Former(nn.Module):
    """[B, 3, H, W] normalised RGB -> class logits [B, Q, C+1], mask logits [B, Q, H/4, W/4].

    ``forward_all`` also returns the predictions before and after each decoder layer (for the
    deeply supervised training loss). H and W should be multiples of 32.
    """

    def __init__(self, cfg: TinyMask2FormerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.backbone = Backbone(cfg.channels)
        self.pixel_decoder = PixelDecoder(cfg.channels, d)
        self.query_feat = nn.Parameter(torch.randn(1, cfg.n_queries, d) * 0.02)
        self.query_pos = nn.Parameter(torch.randn(1, cfg.n_queries, d) * 0.02)
        self.level_embed = nn.Parameter(torch.randn(3, d) * 0.02)
        self.layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.ffn_dim) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(d)
        self.class_head = nn.Linear(d, cfg.n_classes + 1)
        self.mask_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))

    def _heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries [B, Q, D] -> class logits [B, Q, C+1] and mask embeddings [B, Q, D]."""
        x = self.norm(x)
        return self.class_head(x), self.mask_head(x)

    @staticmethod
    def _masks(emb: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """Mask logits [B, Q, h, w] = embeddings [B, Q, D] . features [B, D, h, w]."""
        b, q = emb.shape[:2]
        return (emb @ feat.flatten(2)).reshape(b, q, feat.shape[-2], feat.shape[-1])

    @staticmethod
    def _attention_bias(emb: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """Masked attention: -1e4 where the predicted mask (at the memory's size) is background.

        Bilinear resizing is linear, so resizing the mask features first equals resizing the
        mask logits (Mask2Former's order) at a fraction of the cost. A query whose mask is
        empty gets the same bias everywhere, i.e. attends everywhere.
        """
        logits = emb.detach() @ feat.flatten(2)  # [B, Q, hw]
        return ((logits < 0).to(logits.dtype) * -1e4)[:, None]

    def _decode(self, x: torch.Tensor, all_outputs: bool) -> list[tuple[torch.Tensor, torch.Tensor]]:
        mask_feat, mems = self.pixel_decoder(self.backbone(x))
        b = x.shape[0]
        memories = [m.flatten(2).transpose(1, 2) + self.level_embed[i] for i, m in enumerate(mems)]
        positions = [sine_position(m, self.cfg.dim) for m in mems]
        small = [F.interpolate(mask_feat, size=m.shape[-2:], mode="bilinear", align_corners=False) for m in mems]
        q = self.query_feat.expand(b, -1, -1)
        qpos = self.query_pos.expand(b, -1, -1)
        cls, emb = self._heads(q)
        preds = [(cls, self._masks(emb, mask_feat))] if all_outputs else []
        for i, layer in enumerate(self.layers):
            lvl = i % 3
            q = layer(q, qpos, memories[lvl], positions[lvl], self._attention_bias(emb, small[lvl]))
            cls, emb = self._heads(q)
            if all_outputs or i == len(self.layers) - 1:
                preds.append((cls, self._masks(emb, mask_feat)))
        return preds

    def forward_all(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Predictions (class logits, mask logits) before and after each decoder layer."""
        return self._decode(x, all_outputs=True)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._decode(x, all_outputs=False)[-1]
