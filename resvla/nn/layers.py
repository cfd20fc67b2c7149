"""Transformer pieces shared by the intent anchor and the flow expert.

Attention keeps `nn.MultiheadAttention`'s parameters (names, shapes and initialisation:
checkpoints load unchanged) but runs batch-first throughout: one packed projection,
`F.scaled_dot_product_attention` on (B, heads, L, head_dim) views, no (L, B, E)
transposes or copies. A block can also run from precomputed pieces (the condition's
keys/values, the adaLN modulation): what the flow expert reuses across Euler steps.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """π0's time embedding: sin/cos at periods log-spaced in [min_period, max_period] (t in [0, 1])."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2 * math.pi / period)[None, :] * t.double()[:, None]
    return torch.cat([angle.sin(), angle.cos()], dim=-1).to(t.dtype if t.is_floating_point() else torch.float32)


def weights_key(params) -> tuple | None:
    """A key that changes when any of `params` changes in place (an optimizer step, load_state_dict) or
    moves (`.to`), for caches of what the weights compute; None for inference tensors (a module built or
    loaded under torch.inference_mode), which keep no version counter: nothing about them may be cached."""
    if any(p.is_inference() for p in params):
        return None
    return tuple((p.data_ptr(), p._version) for p in params)


def key_bias(mask: torch.Tensor | None, dtype: torch.dtype = torch.float32) -> torch.Tensor | None:
    """(B, N) bool, True where a key is valid → the additive (B, 1, 1, N) mask attention takes
    (0 or −inf, as nn.MultiheadAttention builds from a key_padding_mask); None when no mask."""
    if mask is None:
        return None
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, float("-inf"))
    return bias[:, None, None, :]


class Attention(nn.Module):
    """Multi-head attention, batch first, packed projections, `scaled_dot_product_attention`.

    The parameters are nn.MultiheadAttention's (`in_proj_weight` (3E, E), `in_proj_bias`,
    `out_proj`), created and initialised in the same order, so a seed gives the same weights
    and old checkpoints load.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.width, self.heads, self.head_dim, self.dropout = width, heads, width // heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * width))
        self.out_proj = nn.Linear(width, width)  # default init first, as in nn.MultiheadAttention
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """(B, L, n·E) → (n, B, heads, L, head_dim), a view."""
        B, L, _ = x.shape
        return x.view(B, L, n, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)

    def kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of `context` (B, N, E), each (B, heads, N, head_dim)."""
        E = self.width
        k, v = self._heads(F.linear(context, self.in_proj_weight[E:], self.in_proj_bias[E:]), 2).unbind(0)
        return k, v

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        """q (B, heads, L, hd) → output projection of the attention (B, L, E)."""
        p = self.dropout if self.training else 0.0
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, dropout_p=p)
        B, _, L, _ = o.shape
        return self.out_proj(o.transpose(1, 2).reshape(B, L, self.width))

    def self_attention(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self._heads(F.linear(x, self.in_proj_weight, self.in_proj_bias), 3).unbind(0)
        return self.attend(q, k, v, None)

    def cross_attention(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor],
                        bias: torch.Tensor | None) -> torch.Tensor:
        E = self.width
        q = self._heads(F.linear(x, self.in_proj_weight[:E], self.in_proj_bias[:E]), 1)[0]
        return self.attend(q, kv[0], kv[1], bias)


class Block(nn.Module):
    """Pre-norm block: self-attention, cross-attention to the condition tokens, MLP.

    With a conditioning vector c (the flow time), self-attention and MLP are
    modulated DiT-style (adaLN-Zero: shift, scale and a gate initialised at zero,
    so every block starts as the identity and time enters smoothly).
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, adaptive: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=not adaptive)
        self.self_attn = Attention(width, heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(width)
        self.cross_attn = Attention(width, heads, dropout=dropout)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=not adaptive)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, width))
        self.modulation = None
        if adaptive:
            self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
            nn.init.zeros_(self.modulation[1].weight)
            nn.init.zeros_(self.modulation[1].bias)

    def modulate(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """adaLN for conditioning c (B, E): (1 + scale1, gate1, shift1, 1 + scale2, gate2, shift2), each (B, 1, E)."""
        s1, g1, b1, s2, g2, b2 = self.modulation(c)[:, None].chunk(6, dim=-1)
        return 1 + s1, g1, b1, 1 + s2, g2, b2

    def run(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], bias: torch.Tensor | None,
            mod: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """The block from precomputed pieces: kv = `self.cross_attn.kv(context)`, bias = `key_bias(mask)`,
        mod = `self.modulate(c)` (None for a block without adaLN)."""
        if mod is None:
            x = x + self.self_attn.self_attention(self.norm1(x))
            x = x + self.cross_attn.cross_attention(self.norm2(x), kv, bias)
            return x + self._mlp(self.norm3(x))
        scale1, g1, b1, scale2, g2, b2 = mod
        x = x + g1 * self.self_attn.self_attention(self.norm1(x) * scale1 + b1)
        x = x + self.cross_attn.cross_attention(self.norm2(x), kv, bias)
        return x + g2 * self._mlp(self.norm3(x) * scale2 + b2)

    def _mlp(self, h: torch.Tensor) -> torch.Tensor:
        fc1, act, drop, fc2 = self.mlp
        h = act(fc1(h))
        if drop.p > 0 and self.training:
            h = drop(h)
        return fc2(h)

    def forward(self, x, context, context_mask, c=None):
        """x (B, L, E) attends to itself and to context (B, N, E) where context_mask (B, N) is True."""
        mod = self.modulate(c) if self.modulation is not None else None
        return self.run(x, self.cross_attn.kv(context), key_bias(context_mask, x.dtype), mod)
