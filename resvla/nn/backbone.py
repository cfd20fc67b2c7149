"""The backbone interface: (images, instruction text, state) → condition tokens.

Every backbone (`tiny` trains from scratch on a CPU; `frozen` and `qwen-vl` wrap
pretrained encoders) returns a `Condition`. The released ResVLA reads different
VLM layers for the anchor (earlier) and the flow expert (later), so a backbone may
give the anchor its own tokens; when it does not, both read the same ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Condition:
    tokens: torch.Tensor  # (B, N, width): what the flow expert cross-attends to
    mask: torch.Tensor  # (B, N) bool, True where a token is valid
    anchor_tokens: torch.Tensor | None = None  # (B, M, width): what the intent anchor reads
    anchor_mask: torch.Tensor | None = None

    def for_anchor(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.anchor_tokens is None:
            return self.tokens, self.mask
        mask = self.anchor_mask
        if mask is None:
            mask = torch.ones(self.anchor_tokens.shape[:2], dtype=torch.bool, device=self.anchor_tokens.device)
        return self.anchor_tokens, mask


class Backbone(nn.Module):
    """Base class. Subclasses set `width` (token size) and implement `forward`."""

    width: int

    def forward(
        self, images: dict[str, torch.Tensor], text: list[str], state: torch.Tensor | None
    ) -> Condition:
        """images: {camera key: (B, 3, H, W) float in [0, 1]}; text: B instructions;
        state: (B, S) normalized proprio or None."""
        raise NotImplementedError
