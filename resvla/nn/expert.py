"""The flow expert: a transformer over the chunk's action tokens (plus a
proprio-state token), conditioned on the flow time through adaLN and on the
observation through cross-attention to the condition tokens. It predicts the
velocity of the flow (π0, ResVLA) or, for the regression baseline, the chunk."""

from __future__ import annotations

import torch
from torch import nn

from resvla.nn.layers import Block, sinusoidal_embedding


class FlowExpert(nn.Module):
    def __init__(self, cfg, context_width: int):
        super().__init__()
        w, T, D = cfg.hidden, cfg.chunk_size, cfg.action_dim
        self.width = w
        self.action_in = nn.Linear(D, w)
        self.state_proj = nn.Linear(cfg.state_dim, w) if cfg.state_dim else None
        self.pos = nn.Parameter(torch.randn(1, T + (1 if cfg.state_dim else 0), w) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.context_proj = nn.Linear(context_width, w) if context_width != w else nn.Identity()
        self.blocks = nn.ModuleList(
            Block(w, cfg.heads, dropout=cfg.dropout, adaptive=True) for _ in range(cfg.expert_depth)
        )
        self.norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, D)

    def forward(self, x_t, t, context, context_mask, state=None):
        """x_t (B,T,D), t (B,) → (B,T,D)."""
        tokens = self.action_in(x_t)
        if self.state_proj is not None:
            tokens = torch.cat([self.state_proj(state)[:, None], tokens], dim=1)
        tokens = tokens + self.pos
        c = self.time_mlp(sinusoidal_embedding(t, self.width).to(tokens.dtype))
        context = self.context_proj(context)
        for block in self.blocks:
            tokens = block(tokens, context, context_mask, c)
        return self.action_out(self.norm(tokens[:, -x_t.shape[1]:]))
