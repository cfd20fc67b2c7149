"""The optimizer side of training: AdamW over the policy's parameter groups (two learning rates,
decayed or not), the learning-rate schedule (warm-up, then cosine or constant), and the EMA of the
weights.

Kept apart from the loop so that the benchmarks (resvla/bench) build the same optimizer the trainer does.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from resvla.errors import UserError
from resvla.train import config as tc


class WarmupCosine:
    """lr multiplier: linear warm-up over `warmup` steps, then cosine from 1 to `min_ratio` at `total`.

    A class, not a closure, so that `LambdaLR.state_dict()` records its settings."""

    def __init__(self, warmup: int, total: int, min_ratio: float, cosine: bool = True):
        self.warmup, self.total, self.min_ratio, self.cosine = warmup, total, min_ratio, cosine

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / self.warmup
        if not self.cosine:
            return 1.0
        progress = min(1.0, (step - self.warmup) / max(1, self.total - self.warmup))
        return self.min_ratio + (1 - self.min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def param_groups(policy: nn.Module, optim: tc.OptimConfig) -> list[dict]:
    """Pretrained backbone weights vs everything trained from scratch (two learning rates, as the
    paper's VLM vs action-model rates) × decayed (matrices, kernels) vs not (biases, norms)."""
    backbone_ids = {id(p) for p in policy.backbone.pretrained_parameters()}
    groups: dict[tuple[str, bool], list] = {}
    for _, p in policy.named_parameters():
        if not p.requires_grad:
            continue
        part = "backbone" if id(p) in backbone_ids else "heads"
        groups.setdefault((part, p.ndim >= 2), []).append(p)
    out = []
    for (part, decay), params in sorted(groups.items()):
        lr = optim.lr_backbone if part == "backbone" else optim.lr_heads
        out.append({"params": params, "lr": lr, "weight_decay": optim.weight_decay if decay else 0.0,
                    "name": f"{part}{'' if decay else '_no_decay'}"})
    if not out:
        raise UserError("the policy has no trainable parameters")
    return out


def make_adamw(groups: list[dict], **kwargs) -> torch.optim.AdamW:
    """AdamW with the fused kernel where this torch has one for the parameters' device (CPU and CUDA
    in torch ≥ 2.4: one kernel per step instead of a dozen foreach ops per group), else the default."""
    devices = {p.device.type for g in groups for p in g["params"]}
    if devices <= {"cpu", "cuda"} and all(p.is_floating_point() for g in groups for p in g["params"]):
        try:
            return torch.optim.AdamW(groups, fused=True, **kwargs)
        except (RuntimeError, TypeError, ValueError):  # an older torch, or a dtype it cannot fuse
            pass
    return torch.optim.AdamW(groups, **kwargs)


def make_optimizer(policy: nn.Module, cfg: tc.TrainConfig):
    """The run's AdamW over `param_groups` and its LambdaLR schedule to `cfg.steps`."""
    optimizer = make_adamw(param_groups(policy, cfg.optim), betas=tuple(cfg.optim.betas), eps=cfg.optim.eps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(
        cfg.optim.warmup_steps, cfg.steps, cfg.optim.min_lr_ratio, cfg.optim.schedule == "cosine"))
    return optimizer, scheduler


class EMA:
    """Moving average of the weights in a second copy of the policy (buffers copied as they are)."""

    def __init__(self, policy: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(policy).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, policy: nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        ema = dict(self.model.named_parameters())
        pairs = [(ema[n], p) for n, p in policy.named_parameters() if p.requires_grad]
        torch._foreach_lerp_([e for e, _ in pairs], [p.detach() for _, p in pairs], 1 - d)
        for (_, b_ema), (_, b) in zip(self.model.named_buffers(), policy.named_buffers()):
            b_ema.copy_(b)
