"""Transformer pieces shared by the intent anchor and the flow expert."""

from __future__ import annotations

import math

import torch
from torch import nn


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """π0's time embedding: sin/cos at periods log-spaced in [min_period, max_period] (t in [0, 1])."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2 * math.pi / period)[None, :] * t.double()[:, None]
    return torch.cat([angle.sin(), angle.cos()], dim=-1).to(t.dtype if t.is_floating_point() else torch.float32)


class Block(nn.Module):
    """Pre-norm block: self-attention, cross-attention to the condition tokens, MLP.

    With a conditioning vector c (the flow time), self-attention and MLP are
    modulated DiT-style (adaLN-Zero: shift, scale and a gate initialised at zero,
    so every block starts as the identity and time enters smoothly).
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, adaptive: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=not adaptive)
        self.self_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        self.cross_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=not adaptive)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, width))
        self.modulation = None
        if adaptive:
            self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
            nn.init.zeros_(self.modulation[1].weight)
            nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x, context, context_mask, c=None):
        if self.modulation is not None:
            s1, g1, b1, s2, g2, b2 = self.modulation(c)[:, None].chunk(6, dim=-1)
        else:
            s1 = s2 = b1 = b2 = 0.0
            g1 = g2 = 1.0
        h = self.norm1(x) * (1 + s1) + b1
        x = x + g1 * self.self_attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x)
        x = x + self.cross_attn(h, context, context, key_padding_mask=~context_mask, need_weights=False)[0]
        h = self.norm3(x) * (1 + s2) + b2
        return x + g2 * self.mlp(h)
