"""The compiled inference path (policy/compiled.py) gives the eager path's chunks, falls back cleanly,
and is off by default."""

import warnings

import pytest
import torch

from resvla.policy import Policy, make_config

torch.set_num_threads(1)
TASKS = ["move to the left", "push the puck to the goal now", "go"]
CASES = [("resvla", "paper", {}), ("resvla", "release", {}), ("pi0", None, {}), ("regression", None, {}),
         ("resvla", "release", {"architecture": "single_stack", "anchor_fraction": 0.5}),
         ("resvla", "paper", {"architecture": "single_stack", "anchor_fraction": 0.5})]


def make(variant, preset, extra, state_dim=5):
    torch.manual_seed(0)
    cfg = make_config(variant, preset, action_dim=3, state_dim=state_dim, chunk_size=8, n_action_steps=4, hidden=32,
                      heads=2, expert_depth=2 if not extra else 4, anchor_depth=1, anchor_queries=4,
                      backbone={"width": 32}, **extra)
    policy = Policy(cfg).eval()
    with torch.no_grad():  # adaLN and the anchor's heads start at zero: make every path matter
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    return policy


def batch(n, state_dim=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {"task": [TASKS[(i + seed) % len(TASKS)] for i in range(n)]}
    if state_dim:
        out["observation.state"] = torch.randn(n, state_dim, generator=g)
    return out


def both(policy, b, nfe, **kw):
    eager = policy.sample(b, nfe=nfe, generator=torch.Generator().manual_seed(7), **kw)
    policy.compile_inference()
    try:
        compiled = policy.sample(b, nfe=nfe, generator=torch.Generator().manual_seed(7), **kw)
    finally:
        policy.compile_inference(False)
    return eager, compiled


@pytest.mark.parametrize("variant,preset,extra", CASES, ids=lambda c: str(c))
def test_compiled_chunks_equal_eager_ones(variant, preset, extra):
    policy = make(variant, preset, extra)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback: the compiled path really ran
        for n, nfe in [(1, 1), (1, 4), (3, 2), (3, 10)]:
            with torch.inference_mode():
                (a, pa), (c, pc) = both(policy, batch(n, seed=n), nfe, return_path=True)
            assert c.shape == a.shape and pc.shape == pa.shape
            torch.testing.assert_close(c, a, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(pc, pa, atol=1e-5, rtol=1e-5)


def test_graphs_are_cached_by_shape_and_retraced_when_the_weights_change():
    policy = make("resvla", "paper", {}).compile_inference()
    compiled = policy._compiled
    with torch.no_grad():
        policy.sample(batch(1), nfe=4)
        n = len(compiled._graphs)
        assert n == 2  # the integration and the anchor
        policy.sample(batch(1), nfe=4)
        assert len(compiled._graphs) == n  # reused
        policy.sample(batch(2), nfe=4)  # another batch size: its own graphs
        policy.sample(batch(1), nfe=2)  # another NFE: another integration
        assert len(compiled._graphs) == n + 3
        before = policy.sample(batch(1), nfe=4, generator=torch.Generator().manual_seed(0))
        for p in policy.expert.parameters():
            p.mul_(1.5)  # an in-place change (an optimizer step): the frozen graph must not be reused
        after = policy.sample(batch(1), nfe=4, generator=torch.Generator().manual_seed(0))
        policy.compile_inference(False)
        eager = policy.sample(batch(1), nfe=4, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, eager, atol=1e-5, rtol=1e-5)


def test_off_by_default_and_training_mode_or_autograd_fall_back_to_eager():
    policy = make("pi0", None, {})
    assert not policy.inference_compiled and policy._compiled is None
    policy.compile_inference()
    assert policy.inference_compiled
    policy.train()  # dropout would be traced in: eager, with one warning
    with pytest.warns(RuntimeWarning, match="training mode"):
        with torch.no_grad():
            policy.sample(batch(1), nfe=2)
    policy.eval()
    ctx = policy.expert.prepare(torch.randn(1, 4, 32), None, torch.randn(1, 5), nfe=2)
    with torch.enable_grad(), pytest.warns(RuntimeWarning, match="autograd"):
        assert policy._compiled.integrate(torch.randn(1, 8, 3), ctx, 2) is None


def test_a_trace_that_fails_falls_back_to_eager_with_one_warning(monkeypatch):
    policy = make("pi0", None, {}).compile_inference()
    with torch.no_grad():
        want = policy.sample(batch(1), nfe=2, generator=torch.Generator().manual_seed(0))

        def broken(*a, **k):
            raise RuntimeError("the tracer gave up")

        monkeypatch.setattr(torch.jit, "trace", broken)
        policy.compile_inference()  # a fresh cache
        with pytest.warns(RuntimeWarning, match="cannot compile integrate with trace.*the tracer gave up"):
            got = policy.sample(batch(1), nfe=2, generator=torch.Generator().manual_seed(0))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the same reason warns once
            again = policy.sample(batch(1), nfe=2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(again, want)


def test_a_policy_built_under_inference_mode_samples_eagerly_with_one_warning():
    """Inference tensors keep no version counter: no cache may key on them, so nothing is compiled or
    cached, and the chunks are those of the same policy built normally."""
    want = make("resvla", "paper", {}).sample(batch(2), nfe=4, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        policy = make("resvla", "paper", {}).compile_inference()
        assert all(p.is_inference() for p in policy.parameters())
        with pytest.warns(RuntimeWarning, match="inference tensors"):
            got = policy.sample(batch(2), nfe=4, generator=torch.Generator().manual_seed(0))
        again = policy.sample(batch(2), nfe=4, generator=torch.Generator().manual_seed(0))
    assert not policy._compiled._graphs and not policy.expert._grid_cache
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(again, want)


def test_without_state():
    policy = make("resvla", "paper", {}, state_dim=0)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error")
        a, c = both(policy, batch(2, state_dim=0), 3)
    torch.testing.assert_close(c, a, atol=1e-5, rtol=1e-5)


def test_inductor_backend_gives_the_eager_chunks_and_rebuilds_when_the_weights_change():
    """AOTInductor (a C++ build per graph: the slowest test here): the integration and the anchor
    compiled, outputs as eager's; weights changed in place rebuild the graphs."""
    policy = make("resvla", "release", {})
    b = batch(2, seed=2)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback: the compiled path really ran
        eager = policy.sample(b, nfe=1, generator=torch.Generator().manual_seed(7))
        policy.compile_inference(backend="inductor")
        got = policy.sample(b, nfe=1, generator=torch.Generator().manual_seed(7))
        assert {k[0] for k in policy._compiled._graphs} == {"integrate", "anchor"}
        torch.testing.assert_close(got, eager, atol=1e-5, rtol=1e-5)
        for p in policy.expert.parameters():
            p.mul_(1.5)
        after = policy.sample(b, nfe=1, generator=torch.Generator().manual_seed(7))
        policy.compile_inference(False)
        want = policy.sample(b, nfe=1, generator=torch.Generator().manual_seed(7))
    assert not torch.allclose(after, got)
    torch.testing.assert_close(after, want, atol=1e-5, rtol=1e-5)


def test_unknown_backend_or_option_is_refused():
    policy = make("pi0", None, {})
    with pytest.raises(ValueError, match="trace, inductor"):
        policy.compile_inference(backend="tensorrt")
    with pytest.raises(ValueError, match="trace"):
        policy.compile_inference(backend="inductor", optimize=True)
