"""The policy on a small synthetic language-conditioned problem: the observation
is identical for every sample, the instruction alone decides a smooth trajectory,
and every chunk carries random high-frequency detail on top."""

import math

import pytest
import torch

from resvla import spectral
from resvla.errors import UserError
from resvla.policy.config import make_config
from resvla.policy.policy import Policy

T, D = 16, 2
INSTRUCTIONS = ["move to the left", "move to the right", "go up then down"]


def make_batch(n: int, g: torch.Generator) -> dict:
    which = torch.randint(len(INSTRUCTIONS), (n,), generator=g)
    s = torch.linspace(0, 1, T)
    smooth = torch.stack([
        torch.stack([-s, 0.3 * s], -1),
        torch.stack([s, 0.3 * s], -1),
        torch.stack([0.2 * s, torch.sin(math.pi * s)], -1),
    ])[which]
    phase = torch.rand(n, 1, D, generator=g) * 2 * math.pi
    detail = 0.05 * torch.sin(2 * math.pi * 6 * s[None, :, None] + phase)  # above any small cutoff
    return {
        "observation.state": torch.zeros(n, 3),
        "task": [INSTRUCTIONS[i] for i in which],
        "action": smooth + detail,
        "action_is_pad": torch.zeros(n, T, dtype=torch.bool),
    }


def small_config(variant, preset=None, **kw):
    return make_config(
        variant, preset, action_dim=D, state_dim=3, chunk_size=T, n_action_steps=4, hidden=32, heads=2,
        expert_depth=2, anchor_depth=1, anchor_queries=4, backbone={"width": 32}, **kw,
    )


def stats_of(batch):
    return {
        k: {"mean": v.reshape(-1, v.shape[-1]).mean(0), "std": v.reshape(-1, v.shape[-1]).std(0) + 1e-3}
        for k, v in batch.items() if k in ("observation.state", "action")
    }


def train(policy, steps=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss, _ = policy.loss(make_batch(64, g))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


VARIANTS = [("resvla", "paper"), ("resvla", "release"), ("pi0", None), ("regression", None)]


def fresh(variant, preset=None):
    """An untrained policy with the problem's stats, for the tests of mechanics that learning does not change."""
    torch.manual_seed(0)
    return Policy(small_config(variant, preset), stats_of(make_batch(4096, torch.Generator().manual_seed(123))))


# The tests that read `trained` (its set-up trains every variant: most of this file's time) are marked
# `learns`: they run in the default suite, `make test-core` leaves them out (the marker is in pyproject.toml).
@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(123)
    stats = stats_of(make_batch(4096, g))
    out = {}
    for variant, preset in VARIANTS:
        policy = Policy(small_config(variant, preset), stats)
        out[(variant, preset)] = (policy, train(policy))
    return out


@pytest.mark.learns
@pytest.mark.parametrize("variant,preset", VARIANTS)
def test_every_variant_learns(trained, variant, preset):
    _, losses = trained[(variant, preset)]
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert last < 0.5 * first, (first, last)


@pytest.mark.learns
def test_resvla_source_is_closer_to_the_data_than_noise(trained):
    """Paper Prop. 2: the anchored source sits near the target, N(0, I) does not."""
    resvla, _ = trained[("resvla", "paper")]
    pi0, _ = trained[("pi0", None)]
    batch = make_batch(512, torch.Generator().manual_seed(7))
    x1 = resvla.normalizer.normalize("action", batch["action"])
    with torch.no_grad():
        d_res = (resvla.eval().source(batch) - x1).pow(2).sum((1, 2)).mean()
        d_pi0 = (pi0.eval().source(batch) - x1).pow(2).sum((1, 2)).mean()
        # the anchor itself lies in the low-frequency subspace and tracks x_S
        anchor = resvla.intent(*resvla.encode(batch)).anchor
    assert d_res < 0.25 * d_pi0, (d_res, d_pi0)
    k = resvla.config.cutoff_k
    assert torch.allclose(spectral.lowpass(anchor, k), anchor, atol=1e-5)
    x_s = spectral.lowpass(x1, k)
    assert (anchor - x_s).pow(2).mean() < 0.2 * x_s.pow(2).mean()


@pytest.mark.learns
@pytest.mark.parametrize("variant,preset", VARIANTS)
def test_instruction_decides_the_trajectory(trained, variant, preset):
    policy, _ = trained[(variant, preset)]
    policy.eval()
    n = len(INSTRUCTIONS)
    batch = {"observation.state": torch.zeros(n, 3), "task": list(INSTRUCTIONS)}
    chunk = policy.sample(batch, nfe=4, generator=torch.Generator().manual_seed(0))
    # final x of "left" is negative, of "right" positive
    assert chunk[0, -1, 0] < -0.4 and chunk[1, -1, 0] > 0.4, chunk[:, -1]


@pytest.mark.learns
def test_save_and_reload_give_identical_samples(trained, tmp_path):
    for variant, preset in VARIANTS:
        policy, _ = trained[(variant, preset)]
        policy.eval()
        policy.save_pretrained(tmp_path / variant / str(preset))
        loaded = Policy.from_pretrained(tmp_path / variant / str(preset))
        assert loaded.config == policy.config
        batch = make_batch(5, torch.Generator().manual_seed(3))
        a = policy.sample(batch, generator=torch.Generator().manual_seed(11))
        b = loaded.sample(batch, generator=torch.Generator().manual_seed(11))
        assert torch.equal(a, b)
        # the stats travel with the checkpoint
        assert torch.equal(loaded.normalizer.normalize("action", batch["action"]),
                           policy.normalizer.normalize("action", batch["action"]))
    assert not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.pkl"))


def test_select_action_executes_n_steps_then_replans():
    policy = fresh("resvla", "paper")
    policy.eval()
    batch = make_batch(2, torch.Generator().manual_seed(5))
    calls = []
    original = policy.sample
    policy.sample = lambda *a, **k: (calls.append(1), original(*a, **k))[1]
    try:
        policy.reset()
        chunk = original(batch, generator=torch.Generator().manual_seed(1))
        first = policy.select_action(batch, generator=torch.Generator().manual_seed(1))
        assert torch.equal(first, chunk[:, 0])
        for _ in range(policy.config.n_action_steps - 1):
            policy.select_action(batch)
        assert len(calls) == 1
        policy.select_action(batch)
        assert len(calls) == 2
        policy.reset()
        policy.select_action(batch)
        assert len(calls) == 3
    finally:
        del policy.sample


def test_padded_steps_do_not_count():
    policy = fresh("regression")
    batch = make_batch(8, torch.Generator().manual_seed(9))
    batch["action_is_pad"][:, 10:] = True
    torch.manual_seed(0)
    base, _ = policy.loss(batch)
    batch["action"][:, 10:] += 100.0  # garbage past the episode end
    torch.manual_seed(0)
    garbage, _ = policy.loss(batch)
    assert torch.allclose(base, garbage)


def test_bad_inputs_are_user_errors(tmp_path):
    policy = fresh("pi0")
    batch = make_batch(2, torch.Generator().manual_seed(0))
    with pytest.raises(UserError, match="observation.state"):
        policy.sample({"observation.state": torch.zeros(2, 5), "task": ["a", "b"]})
    with pytest.raises(UserError, match="action chunks"):
        policy.loss({**batch, "action": batch["action"][:, :5]})
    with pytest.raises(UserError, match="nfe"):
        policy.sample(batch, nfe=0)
    with pytest.raises(UserError, match="not a policy checkpoint"):
        Policy.from_pretrained(tmp_path / "nothing")


# ---- hardening: from_pretrained checks before it allocates or trusts ---------------------------------


def _saved(tmp_path, name="ckpt"):
    policy = Policy(small_config("pi0"))
    policy.save_pretrained(tmp_path / name)
    return policy, tmp_path / name


def _edit_config(path, **changes):
    import json

    cfg = json.loads((path / "config.json").read_text())
    for key, value in changes.items():
        target = cfg
        *parents, leaf = key.split(".")
        for p in parents:
            target = target[p]
        target[leaf] = value
    (path / "config.json").write_text(json.dumps(cfg))


def test_a_truncated_weights_file_is_reported_as_corrupt(tmp_path):
    _, path = _saved(tmp_path)
    weights = path / "model.safetensors"
    for size in (4, 100, weights.stat().st_size - 7):
        weights.write_bytes(open(_saved(tmp_path, "fresh")[1] / "model.safetensors", "rb").read()[:size])
        with pytest.raises(UserError, match="is corrupt"):
            Policy.from_pretrained(path)


def test_weights_of_another_config_are_refused_with_what_differs(tmp_path):
    _, path = _saved(tmp_path)
    _edit_config(path, expert_depth=3)
    with pytest.raises(UserError, match=r"does not match its config.*missing \(expert\.blocks\.2"):
        Policy.from_pretrained(path)
    _edit_config(path, expert_depth=2, hidden=64)
    with pytest.raises(UserError, match=r"does not match its config.*of another shape"):
        Policy.from_pretrained(path)


@pytest.mark.parametrize("changes,message", [
    (dict(hidden=16384, expert_depth=64), "hidden must be an integer in"),
    (dict(hidden=0), "hidden must be an integer in"),
    (dict(hidden=-32), "hidden must be an integer in"),
    (dict(heads=0), "heads must be an integer in"),
    (dict(hidden=8192, expert_depth=128), "parameters in the heads"),
    (dict(chunk_size=10**9), "chunk_size must be an integer in"),
    ({"backbone.tiny.conv_channels": [10**6]}, "conv_channels"),
])
def test_a_hostile_config_fails_fast_before_anything_is_built(tmp_path, changes, message):
    import time

    _, path = _saved(tmp_path)
    _edit_config(path, **changes)
    t0 = time.perf_counter()
    with pytest.raises(UserError, match=message):
        Policy.from_pretrained(path)
    assert time.perf_counter() - t0 < 5


def test_a_large_config_is_compared_on_the_meta_device_before_allocating(tmp_path):
    """hidden 4096 × 8 blocks passes the bounds (~1.6e9 parameters, 6.4 GB): the mismatch must be found
    from shapes alone, without building it for real."""
    import resource

    _, path = _saved(tmp_path)
    _edit_config(path, hidden=4096, heads=8, expert_depth=4, anchor_depth=4)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(UserError, match="does not match its config"):
        Policy.from_pretrained(path)
    grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grew_mb < 1000, f"peak memory grew {grew_mb:.0f} MB"


def test_a_checkpoint_cannot_make_us_load_a_backbone_model_it_names(tmp_path, monkeypatch):
    _, path = _saved(tmp_path)
    _edit_config(path, **{"backbone.name": "qwen-vl", "backbone.qwen.model": str(tmp_path / "elsewhere")})
    monkeypatch.delenv("RESVLA_ALLOW_BACKBONE", raising=False)
    with pytest.raises(UserError, match=r"asks to load the backbone model .*elsewhere.*RESVLA_ALLOW_BACKBONE"):
        Policy.from_pretrained(path)
    monkeypatch.setenv("RESVLA_ALLOW_BACKBONE", "some/other-model")
    with pytest.raises(UserError, match="asks to load the backbone model"):
        Policy.from_pretrained(path)


def test_the_same_weights_save_to_the_same_bytes(tmp_path):
    policy, path = _saved(tmp_path)
    first = (path / "model.safetensors").read_bytes()
    for i in range(6):  # the library's writer ordered the metadata differently from save to save
        policy.save_pretrained(tmp_path / f"again{i}")
        assert (tmp_path / f"again{i}" / "model.safetensors").read_bytes() == first
    loaded = Policy.from_pretrained(path)
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


@pytest.mark.skipif(torch.cuda.device_count() > 7, reason="a machine with 8 GPUs has cuda:7")
@pytest.mark.parametrize("device,message", [("cuda:7", "CUDA GPU"), ("gpu0", "not a torch device")])
def test_a_device_this_machine_lacks_is_a_user_error(tmp_path, device, message):
    _, path = _saved(tmp_path)
    with pytest.raises(UserError, match=message):
        Policy.from_pretrained(path, map_location=device)
