"""The leak check's blind arm: `policy.instruction` replaces every instruction the policy reads."""

import pytest
import torch

from resvla.nn.backbone import FEATURE_PREFIX
from resvla.policy.config import make_config
from resvla.policy.policy import Policy


def _chunks(policy, texts):
    out = []
    for text in texts:  # one at a time, each from the same noise
        batch = {"observation.state": torch.zeros(1, 3), "task": [text]}
        with torch.no_grad():
            out.append(policy.sample(batch, generator=torch.Generator().manual_seed(0)))
    return out


@pytest.mark.parametrize("instruction", [None, "do the task"])
def test_blind_policy_reads_one_fixed_string(instruction):
    torch.manual_seed(0)
    cfg = make_config("resvla", "paper", action_dim=2, state_dim=3, chunk_size=8, n_action_steps=4, hidden=32,
                      heads=2, expert_depth=1, anchor_depth=1, anchor_queries=4, backbone={"width": 32},
                      instruction=instruction)
    a, b = _chunks(Policy(cfg).eval(), ["move to the left", "move to the right"])
    # Identical observations: only the instruction can tell the two apart, and the blind arm never reads it.
    assert torch.equal(a, b) == (instruction is not None)


def test_blind_arm_with_cached_frozen_features_reads_no_instruction():
    # The feature cache (train/features.py) stores what `precompute` returns: image features only. A blind arm
    # trained from it must still read its fixed string, and the real instruction must not reach it.
    torch.manual_seed(0)
    cams = ("observation.images.image", "observation.images.image2")
    cfg = make_config("resvla", "paper", action_dim=2, state_dim=3, chunk_size=8, n_action_steps=4, hidden=32,
                      heads=2, expert_depth=1, anchor_depth=1, anchor_queries=4, image_keys=cams, image_size=(64, 64),
                      backbone={"name": "frozen", "width": 32, "frozen": {"image_resolution": 64}}, instruction="x")
    assert cfg.backbone.frozen.feature_cache
    policy = Policy(cfg).eval()
    images = {k: torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(i)) for i, k in enumerate(cams)}
    cached = policy.backbone.precompute(images, ["move to the left"])
    assert set(cached) == {"image", "image2"}  # no text feature in the cache

    def chunk(obs, text):
        batch = {"observation.state": torch.zeros(1, 3), "task": [text], **obs}
        with torch.no_grad():
            return policy.sample(batch, generator=torch.Generator().manual_seed(0))

    from_cache = {FEATURE_PREFIX + k: v for k, v in cached.items()}
    a, b = chunk(from_cache, "move to the left"), chunk(from_cache, "move to the right")
    assert torch.equal(a, b)
    assert torch.equal(a, chunk(images, "pick up the bowl"))  # the cached path is the image path
