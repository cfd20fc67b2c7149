"""The backbone interface: (images, instruction text, state) → condition tokens.

Every backbone (`tiny` trains from scratch on a CPU; `frozen` and `qwen-vl` wrap
pretrained encoders) returns a `Condition`. The released ResVLA reads different
VLM layers for the anchor (earlier) and the flow expert (later), so a backbone may
give the anchor its own tokens; when it does not, both read the same ones.

Backbones with a frozen part may let it be computed once per dataset: `precompute`
returns those features (a feature cache stores them under batch keys
`features.<name>`), and `forward(..., features=...)` then skips the frozen encoders.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

FEATURE_PREFIX = "features."


@dataclass
class Condition:
    tokens: torch.Tensor  # (B, N, width): what the flow expert cross-attends to
    mask: torch.Tensor  # (B, N) bool, True where a token is valid
    anchor_tokens: torch.Tensor | None = None  # (B, M, width): what the intent anchor reads
    anchor_mask: torch.Tensor | None = None
    # How many VLM layers `tokens` (and `anchor_tokens`) concatenate, each as an equal run of tokens
    # along dim 1 (Qwen-VL's LayerTokens); 1 for a backbone with one token set. The single-stack head
    # (nn/single_stack.py) gives each of its blocks one layer when a stage has as many blocks as layers.
    layers: int = 1
    anchor_layers: int = 1

    def for_anchor(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.anchor_tokens is None:
            return self.tokens, self.mask
        mask = self.anchor_mask
        if mask is None:
            mask = torch.ones(self.anchor_tokens.shape[:2], dtype=torch.bool, device=self.anchor_tokens.device)
        return self.anchor_tokens, mask

    def anchor_layer_count(self) -> int:
        """The `layers` of what `for_anchor` returns."""
        return self.layers if self.anchor_tokens is None else self.anchor_layers


class Backbone(nn.Module):
    """Base class. Subclasses set `width` (token size) and implement `forward`."""

    width: int

    def forward(
        self,
        images: dict[str, torch.Tensor],
        text: list[str],
        state: torch.Tensor | None,
        features: dict[str, torch.Tensor] | None = None,
    ) -> Condition:
        """images: {camera key: (B, 3, H, W) float in [0, 1]}; text: B instructions;
        state: (B, S) normalized proprio or None; features: precomputed frozen
        features (names without the `features.` prefix) or None."""
        raise NotImplementedError

    def pretrained_parameters(self):
        """Parameters that came pretrained (a VLM, LoRA adapters on it): training gives them
        `optim.lr_backbone`. Everything trained from scratch, backbone projections included,
        gets the heads' rate. A from-scratch backbone has none."""
        return []

    @torch.no_grad()
    def precompute(self, images: dict[str, torch.Tensor], text: list[str]) -> dict[str, torch.Tensor] | None:
        """Frozen features worth caching per frame, or None when there are none."""
        return None
