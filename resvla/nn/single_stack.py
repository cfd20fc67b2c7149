"""The released architecture (`architecture=single_stack`): the intent anchor and the flow expert as
two stages of one DiT stack, instead of two modules (nn/anchor.py, nn/expert.py).

The stack has L = `expert_depth` blocks; the first K = int(L · `anchor_fraction`) are the anchor
stage and the other L − K the flow stage (the released code's `int(num_layers * anchor_layer_ratio)`,
0.85 on LIBERO, 0.5 on OXE). How the tokens share it:

  anchor stage, blocks 0 … K−1, once per observation:
      [state token, intent queries (`anchor_queries`, 32 in the release), cutoff token]
      at a fixed flow time t = 1 (the release passes a dummy timestep one bucket past the last
      training time), each block cross-attending to its VLM layer;
      the queries' outputs → the anchor head (Flatten, LayerNorm, Linear, ReLU, Linear, LayerNorm)
      → T·D DCT coefficients; the cutoff token's output → the cutoff selector (Linear, LayerNorm,
      ReLU, Linear) → logits over k (learned cutoff only).
  flow stage, blocks K … L−1, once per velocity evaluation:
      the T action tokens (x_t) at the flow time t; each block's cross-attention keys are the
      anchor stage's state-token output followed by its VLM layer's tokens.

The action tokens never enter the anchor stage and the intent queries never enter the flow stage:
the stages share the stack by block index, the time embedding and the condition; the flow stage
sees the anchor only as its source x0 and the state only through the anchor stage's state token.
All of that is the release's (4DVLab/ResVLA, `ResVLA_ActionHead.py`).

Layer-wise cross-attention: the release's DiT has one block per VLM layer and block i reads layer i.
Here a stage reads `Condition.for_anchor()` (anchor stage) or `Condition.tokens` (flow stage); when
those concatenate as many VLM layers as the stage has blocks (Qwen-VL with `backbone.qwen.anchor_layers`
/ `expert_layers` listing K / L − K layers), block j reads the j-th; with one layer (the tiny and
frozen backbones, Qwen's defaults) every block reads it.

Our assumptions, where we keep this project's pieces rather than the release's:
  * the blocks are `layers.Block` (self-attention, cross-attention, MLP, adaLN-Zero); the release's
    blocks, called with the VLM tokens every time, are cross-attention + feed-forward only, with an
    adaLN (scale, shift) on the attention's norm: its intent queries and action tokens do not attend
    to each other;
  * time embedding, action input/output, position embedding and the state projection are the flow
    expert's (`FlowExpert`: sinusoidal + MLP, Linear in, LayerNorm + Linear out, learned positions,
    Linear state projection); the release uses its GR00T-style timestep encoder, an action encoder
    MLP with the time concatenated, an MLP decoder and a 2-layer MLP state encoder;
  * one projection of the condition tokens to the stack's width, shared by every block (Identity
    when the widths agree; the release's DiT is as wide as the VLM);
  * `detach_anchor=true` (the paper preset) also detaches the state-token output the flow stage
    reads, so that no flow-loss gradient reaches the anchor stage (the release detaches nothing).
"""

from __future__ import annotations

import torch
from torch import nn

from resvla import spectral
from resvla.errors import UserError
from resvla.nn.expert import ExpertContext, FlowExpert
from resvla.nn.layers import Block, key_bias, sinusoidal_embedding

ANCHOR_TIME = 1.0  # the flow time the anchor stage's adaLN sees (the release: one past the last bucket)


def split_point(depth: int, fraction: float) -> int:
    """K, the anchor stage's blocks: int(depth · fraction), as the release rounds."""
    return int(depth * fraction)


class AnchorHead(nn.Module):
    """The release's intent-anchor MLP: (B, Q, w) query outputs → (B, T·D) DCT coefficients."""

    def __init__(self, queries: int, width: int, out: int):
        super().__init__()
        self.model = nn.Sequential(nn.Flatten(), nn.LayerNorm(queries * width), nn.Linear(queries * width, width),
                                   nn.ReLU(), nn.Linear(width, out), nn.LayerNorm(out))

    def forward(self, x):
        return self.model(x)


class CutoffSelector(nn.Module):
    """The release's cutoff MLP: the cutoff token's output (B, w) → logits (B, T) over k = 1 … T."""

    def __init__(self, width: int, modes: int):
        super().__init__()
        self.model = nn.Sequential(nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(), nn.Linear(width, modes))

    def forward(self, x):
        return self.model(x)


def per_block(tokens: torch.Tensor, mask: torch.Tensor, layers: int, blocks: int, stage: str):
    """(tokens, mask) for each of a stage's `blocks`: the j-th of `layers` equal runs when there are
    as many as blocks, all of them when there is one (UserError otherwise)."""
    if layers == 1:
        return [(tokens, mask)] * blocks
    if layers != blocks:
        raise UserError(f"the single stack's {stage} stage has {blocks} block(s) but its condition holds {layers} "
                        f"VLM layers: give it 1 layer or {blocks}")
    n = tokens.shape[1] // layers
    return [(tokens[:, j * n:(j + 1) * n], mask[:, j * n:(j + 1) * n]) for j in range(layers)]


class SingleStack(FlowExpert):
    """Both stages; as the flow expert it is a `FlowExpert` whose `flow_blocks` are those after the split
    (the Euler-grid modulation cache and `step` are FlowExpert's). `prepare`/`forward` take the
    `Condition` and the anchor stage's state-token output instead of the condition tokens and the state."""

    def __init__(self, cfg, context_width: int):
        nn.Module.__init__(self)  # FlowExpert's attributes are made here, for this stack's shape
        w, T, D = cfg.hidden, cfg.chunk_size, cfg.action_dim
        self.width, self.T, self.D = w, T, D
        self.split = split_point(cfg.expert_depth, cfg.anchor_fraction)
        self.cutoff, self.k, self.tau = cfg.cutoff, cfg.cutoff_k, cfg.gumbel_tau
        self.detach_memory = cfg.detach_anchor
        self.context_proj = nn.Linear(context_width, w) if context_width != w else nn.Identity()
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(
            Block(w, cfg.heads, dropout=cfg.dropout, adaptive=True) for _ in range(cfg.expert_depth)
        )
        # The anchor stage.
        self.queries = nn.Parameter(torch.randn(cfg.anchor_queries, w) * 0.02)
        self.state_proj = nn.Linear(cfg.state_dim, w) if cfg.state_dim else None
        self.cutoff_token = nn.Parameter(torch.randn(1, w) * 0.02) if cfg.cutoff == "learned" else None
        self.anchor_head = AnchorHead(cfg.anchor_queries, w, T * D)
        self.cutoff_selector = CutoffSelector(w, T) if cfg.cutoff == "learned" else None
        # The flow stage.
        self.action_in = nn.Linear(D, w)
        self.pos = nn.Parameter(torch.randn(1, T, w) * 0.02)
        self.norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, D)
        self._grid_cache: dict = {}

    def flow_blocks(self):
        return self.blocks[self.split:]

    def anchor_blocks(self):
        return self.blocks[:self.split]

    # ---- the anchor stage ----------------------------------------------------------------------
    def anchor_stage(self, cond, state=None):
        """→ (anchor (B,T,D), coefficients (B,T,D) already masked, low-pass mask (B|1,T,1), k (B,),
        the state token's output (B,1,w) or None without state): what the flow stage reads)."""
        tokens, mask = cond.for_anchor()
        B = tokens.shape[0]
        context = self.context_proj(tokens)
        seq = [self.state_proj(state)[:, None]] if self.state_proj is not None else []
        seq.append(self.queries.expand(B, -1, -1).to(context.dtype))
        if self.cutoff_token is not None:
            seq.append(self.cutoff_token.expand(B, -1)[:, None].to(context.dtype))
        x = torch.cat(seq, dim=1)
        blocks = self.anchor_blocks()
        t = torch.full((1,), ANCHOR_TIME, device=context.device)
        c = self.time_mlp(sinusoidal_embedding(t, self.width).to(x.dtype))
        for block, (ctx, ctx_mask) in zip(blocks, per_block(context, mask, cond.anchor_layer_count(), len(blocks),
                                                            "anchor")):
            x = block.run(x, block.cross_attn.kv(ctx), key_bias(ctx_mask, ctx.dtype), block.modulate(c))
        s = 1 if self.state_proj is not None else 0
        n_q = self.queries.shape[0]
        # fp32 from here on under bf16 autocast, as in IntentAnchor.
        coef = self.anchor_head(x[:, s:s + n_q]).view(B, self.T, self.D).float()
        logits = self.cutoff_selector(x[:, -1]).float() if self.cutoff_selector is not None else None
        coef, lowpass, k = spectral.cutoff(coef, logits, self.k, self.tau, self.training)
        memory = x[:, :s] if s else None
        if memory is not None and self.detach_memory:
            memory = memory.detach()
        return spectral.idct(coef), coef, lowpass, k, memory

    # ---- the flow stage ------------------------------------------------------------------------
    def prepare(self, cond, memory=None, nfe: int | None = None) -> ExpertContext:
        """Per flow block, the keys/values of [state-token output, its VLM layer's tokens] and their mask;
        with `nfe`, also the adaLN modulation of each Euler grid time."""
        context = self.context_proj(cond.tokens)
        blocks = self.flow_blocks()
        kv, bias = [], None
        for block, (ctx, ctx_mask) in zip(blocks, per_block(context, cond.mask, cond.layers, len(blocks), "flow")):
            if memory is not None:
                ctx = torch.cat([memory.to(ctx.dtype), ctx], dim=1)
                ctx_mask = torch.cat([torch.ones(ctx_mask.shape[0], memory.shape[1], dtype=torch.bool,
                                                 device=ctx_mask.device), ctx_mask], dim=1)
            kv.append(block.cross_attn.kv(ctx))
            bias = key_bias(ctx_mask, context.dtype)  # the same for every block: runs of equal length
        ctx = ExpertContext(kv, bias, None)
        if nfe is not None:
            ctx.grid = self.grid_modulation(nfe, context.dtype, context.device)
        return ctx

    def forward(self, x_t, t, cond, memory=None):
        """x_t (B,T,D), t (B,) → the velocity (B,T,D)."""
        return self.step(x_t, t, self.prepare(cond, memory))
