"""Behaviour fingerprint: the same seed must give bit-identical training losses and
samples across refactors. Prints one sha256 per (variant, preset) over 5 training
losses (float64 repr) and NFE-1/NFE-4 samples (raw bytes), plus the values' first digits.

    python scripts/fingerprint.py > before.txt   # on the old tree
    python scripts/fingerprint.py | diff before.txt -   # on the new one
"""

from __future__ import annotations

import hashlib
import math

import torch

try:  # the layout after the architecture change
    from resvla.policy import Policy, make_config
except ImportError:  # the flat layout before it
    from resvla.policy_config import make_config

    from resvla.policy import Policy

T, D, S = 16, 2, 3
INSTRUCTIONS = ["move to the left", "move to the right", "go up then down"]


def batch(n: int, g: torch.Generator) -> dict:
    which = torch.randint(len(INSTRUCTIONS), (n,), generator=g)
    s = torch.linspace(0, 1, T)
    smooth = torch.stack([torch.stack([-s, 0.3 * s], -1), torch.stack([s, 0.3 * s], -1),
                          torch.stack([0.2 * s, torch.sin(math.pi * s)], -1)])[which]
    pad = torch.zeros(n, T, dtype=torch.bool)
    pad[0, -3:] = True
    return {"observation.state": torch.randn(n, S, generator=g), "task": [INSTRUCTIONS[i] for i in which],
            "action": smooth + 0.05 * torch.randn(n, T, D, generator=g), "action_is_pad": pad}


CASES = [("resvla", "paper"), ("resvla", "release"), ("pi0", None), ("regression", None)]


def main() -> None:
    # One thread, always: matmul reductions split across threads round differently, so the digests
    # printed at the default thread count depended on the machine (2 vs 1 threads gave other digests
    # for the same code). Every resvla command also trains on one thread.
    torch.set_num_threads(1)
    for variant, preset in CASES:
        torch.manual_seed(0)
        cfg = make_config(variant, preset, action_dim=D, state_dim=S, chunk_size=T, n_action_steps=4, hidden=32,
                          heads=2, expert_depth=2, anchor_depth=1, anchor_queries=4, backbone={"width": 32})
        policy = Policy(cfg)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(1)
        h = hashlib.sha256()
        losses = []
        for _ in range(5):
            loss, metrics = policy.loss(batch(32, g))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            h.update(repr(sorted(metrics.items())).encode())
        policy.eval()
        obs = batch(4, g)
        for nfe in (1, 4):
            out = policy.sample(obs, nfe=nfe, generator=torch.Generator().manual_seed(2))
            h.update(out.numpy().tobytes())
        print(f"{variant:<10} {preset or '-':<8} {h.hexdigest()[:16]} losses {[f'{x:.6f}' for x in losses]}")


if __name__ == "__main__":
    main()
