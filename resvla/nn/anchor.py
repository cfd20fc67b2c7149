"""The Intent Anchoring Module (paper §4, Alg. 1 lines 3–4).

Learnable intent queries (with a proprio-state token and, for the released
per-sample cutoff, a cutoff token) attend to the condition tokens; a decoder maps
them to DCT coefficients of the chunk. Coefficients above the cutoff are zeroed
before the inverse DCT, so the anchor lies in the low-frequency subspace S by
construction, not by training.
"""

from __future__ import annotations

import torch
from torch import nn

from resvla import spectral
from resvla.nn.layers import Block


class IntentAnchor(nn.Module):
    def __init__(self, cfg, context_width: int):
        super().__init__()
        w, self.T, self.D = cfg.hidden, cfg.chunk_size, cfg.action_dim
        self.cutoff, self.k, self.tau = cfg.cutoff, cfg.cutoff_k, cfg.gumbel_tau
        self.queries = nn.Parameter(torch.randn(cfg.anchor_queries, w) * 0.02)
        self.state_proj = nn.Linear(cfg.state_dim, w) if cfg.state_dim else None
        self.cutoff_token = nn.Parameter(torch.randn(1, w) * 0.02) if cfg.cutoff == "learned" else None
        self.context_proj = nn.Linear(context_width, w) if context_width != w else nn.Identity()
        self.blocks = nn.ModuleList(Block(w, cfg.heads, dropout=cfg.dropout) for _ in range(cfg.anchor_depth))
        self.norm = nn.LayerNorm(w)
        self.decoder = nn.Linear(cfg.anchor_queries * w, self.T * self.D)
        self.cutoff_head = nn.Linear(w, self.T) if cfg.cutoff == "learned" else None

    def forward(self, context, context_mask, state=None):
        """→ (anchor (B,T,D), coefficients (B,T,D) already masked, low-pass mask (B|1,T,1), k (B,))."""
        B = context.shape[0]
        tokens = [self.queries.expand(B, -1, -1)]
        if self.state_proj is not None:
            tokens.append(self.state_proj(state)[:, None])
        if self.cutoff_token is not None:
            tokens.append(self.cutoff_token.expand(B, -1)[:, None])
        x = torch.cat(tokens, dim=1)
        context = self.context_proj(context)
        for block in self.blocks:
            x = block(x, context, context_mask)
        x = self.norm(x)
        n_q = self.queries.shape[0]
        # fp32 from here on under bf16 autocast: the coefficients, the cutoff's logits and the mask
        # (spectral.idct runs in fp32 outside autocast).
        coef = self.decoder(x[:, :n_q].flatten(1)).view(B, self.T, self.D).float()
        logits = self.cutoff_head(x[:, -1]).float() if self.cutoff_head is not None else None
        coef, mask, k = spectral.cutoff(coef, logits, self.k, self.tau, self.training)
        return spectral.idct(coef), coef, mask, k
