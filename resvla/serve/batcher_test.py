"""The micro-batcher with a real (tiny) policy and no sockets: who shares a call, and who gets which rows."""

from __future__ import annotations

import asyncio

import numpy as np
import torch

from resvla.errors import UserError
from resvla.policy.batch import from_env
from resvla.serve.batcher import Batcher
from resvla.serve.keymaps import load_keymap
from resvla.serve.requests import BATCH, Request, prepare
from resvla.serve.server_test import observation, tiny_policy

KEYMAP = load_keymap("metaworld")


def run(policy, requests: list[Request], **kw) -> tuple[list, list[int]]:
    """Submit all requests at once; each one's Result (or exception) and the batch sizes of the policy calls."""
    batcher = Batcher(policy, **kw)

    async def main():
        return await asyncio.gather(*(batcher.submit(r) for r in requests), return_exceptions=True)

    try:
        return asyncio.run(main()), batcher.batch_sizes
    finally:
        batcher.close()


def test_concurrent_requests_share_calls_up_to_max_batch_and_get_their_own_rows():
    policy = tiny_policy("regression")  # deterministic: batched rows must equal the rows sampled alone
    rng = np.random.default_rng(0)
    singles = [observation(rng, task=f"task {i}") for i in range(6)]
    triple = [observation(rng, task=f"batch {i}") for i in range(3)]
    requests = [prepare(o, KEYMAP, policy.config) for o in singles] + [prepare({BATCH: triple}, KEYMAP, policy.config)]
    results, sizes = run(policy, requests, max_batch=4, window_ms=50)
    assert sum(sizes) == 9 and max(sizes) <= 4 and max(sizes) > 1
    for obs, res in zip(singles, results):
        assert res.actions.shape == (1, 16, 4) and res.rng_state is None
        np.testing.assert_allclose(res.actions[0], policy.sample(from_env(obs))[0].numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(results[-1].actions, policy.sample(from_env(triple)).numpy(), rtol=0, atol=1e-5)


def test_a_seeded_request_is_sampled_alone_and_max_batch_one_turns_batching_off():
    policy = tiny_policy()
    rng = np.random.default_rng(1)
    obs = [observation(rng) for _ in range(4)]
    seeded = prepare({**obs[0], "seed": 5}, KEYMAP, policy.config)
    requests = [prepare(o, KEYMAP, policy.config) for o in obs[1:]]
    results, sizes = run(policy, [requests[0], seeded, *requests[1:]], window_ms=50)
    assert sizes == [1, 1, 2]  # the unseeded one before it, the seeded one alone, then the two after it
    want = policy.sample(from_env(obs[0]), generator=torch.Generator().manual_seed(5)).numpy()
    np.testing.assert_array_equal(results[1].actions, want)
    assert run(policy, [prepare(o, KEYMAP, policy.config) for o in obs], max_batch=1)[1] == [1] * 4


def test_a_failing_call_answers_only_its_own_requests():
    policy = tiny_policy("regression")
    rng = np.random.default_rng(2)
    bad = prepare(observation(rng), KEYMAP, policy.config)
    bad.rows[0].state = torch.zeros(3)  # past prepare's checks: the policy itself fails on it
    bad.seed = 1  # sampled alone, so the failure cannot reach the good request
    good = prepare(observation(rng), KEYMAP, policy.config)
    results, sizes = run(policy, [bad, good])
    assert isinstance(results[0], UserError) and "state has 3 values" in str(results[0])
    assert sizes == [1]  # only the good request's call finished
    assert results[1].actions.shape == (1, 16, 4)


def test_out_of_range_settings_are_clamped():
    batcher = Batcher(tiny_policy(), max_batch=0, window_ms=-1.0)
    assert (batcher.max_batch, batcher.window) == (1, 0.0)
    batcher.close()
