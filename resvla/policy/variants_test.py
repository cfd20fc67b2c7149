"""The variant table: a row's source is what both training and sampling draw, and the rows added for
docs/mechanisms.md (anchor-only, resvla-fullband, mip) follow their definitions, on closed-form cases and
on the synthetic instruction-decides-the-trajectory problem of policy_test.py."""

import dataclasses

import pytest
import torch

from resvla import spectral
from resvla.config import ConfigError
from resvla.policy import variants
from resvla.policy.config import PRESETS, make_config
from resvla.policy.policy import Policy
from resvla.policy.policy_test import INSTRUCTIONS, T, make_batch, small_config, stats_of, train

NEW = ["anchor-only", "resvla-fullband", "mip"]


FULL_BAND = {"resvla-fullband": {"cutoff_k": T}}  # its check asks for k = T with this chunk size


def config_of(variant, **kw):
    return small_config(variant, **FULL_BAND.get(variant, {}), **kw)


def normalized_sample(policy, batch, nfe=None, generator=None):
    """(x1, path) in normalized units, from Policy.sample's path of states."""
    _, path = policy.sample(batch, nfe=nfe, generator=generator, return_path=True)
    return path[-1], path


# `learns` (as in policy_test.py): the tests that read `trained` are in the default suite, not in make test-core.
@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    stats = stats_of(make_batch(4096, torch.Generator().manual_seed(123)))
    out = {}
    for variant in NEW:
        torch.manual_seed(0)
        policy = Policy(config_of(variant), stats)
        out[variant] = (policy, train(policy, steps=80))
    return out


# ---- the table ------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", list(variants.VARIANTS))
def test_a_rows_source_is_what_training_and_sampling_draw(variant):
    torch.manual_seed(0)
    policy = Policy(config_of(variant))
    real = policy.variant.source
    calls = []

    def shifted(policy_, cond, state, generator=None, training=False):
        x0, reused = real(policy_, cond, state, generator, training)
        calls.append((training, x0 + 0.5))
        return calls[-1][1], reused

    policy.variant = dataclasses.replace(policy.variant, source=shifted)  # the one line a reader changes
    batch = make_batch(4, torch.Generator().manual_seed(1))
    policy.loss(batch)
    policy.eval()
    _, path = normalized_sample(policy, batch, nfe=2, generator=torch.Generator().manual_seed(2))
    assert [training for training, _ in calls] == [True, False]
    assert torch.equal(path[0], calls[-1][1])  # sampling starts from the replaced source's draw


def test_every_row_has_its_presets_and_no_variant_name_is_branched_on():
    for variant, row in variants.VARIANTS.items():
        cfg = make_config(variant)
        assert cfg.variant == variant and cfg.preset == row.preset and (variant, row.preset) in PRESETS
    assert make_config("resvla").preset == "paper"
    assert make_config("resvla-fullband").cutoff_k == make_config("resvla-fullband").chunk_size
    assert [v for v, row in variants.VARIANTS.items() if row.flow] == ["resvla", "pi0", "resvla-fullband"]
    assert [v for v, row in variants.VARIANTS.items() if row.regresses_mean] == ["regression"]


def test_cocos_is_an_old_name_of_resvla_fullband():
    assert "cocos" not in list(variants.VARIANTS)
    with pytest.warns(FutureWarning, match="resvla-fullband"):
        cfg = make_config("cocos")
    assert cfg == make_config("resvla-fullband") and cfg.variant == "resvla-fullband"
    with pytest.warns(FutureWarning):
        assert variants.VARIANTS["cocos"] is variants.VARIANTS["resvla-fullband"]


def test_fullband_needs_the_full_band():
    with pytest.raises(ConfigError, match="full band"):
        make_config("resvla-fullband", cutoff_k=3)
    with pytest.raises(ConfigError, match="full band"):
        make_config("resvla-fullband", chunk_size=8)  # cutoff_k 16 no longer equals the chunk
    assert make_config("resvla-fullband", chunk_size=8, n_action_steps=4, cutoff_k=8).cutoff_k == 8


def test_sigma_is_read_once_training_sigma_in_the_loss_inference_sigma_when_sampling():
    cfg = make_config("resvla", source_sigma=0.2, inference_sigma=0.05)
    assert variants.source_sigma(cfg, training=True) == 0.2
    assert variants.source_sigma(cfg, training=False) == 0.05
    assert variants.source_sigma(make_config("resvla", source_sigma=0.2), training=False) == 0.2
    for bad in ({"source_sigma": -1.0}, {"inference_sigma": -1.0}):
        with pytest.raises(ConfigError, match="sigma"):
            make_config("resvla-fullband", **bad)


# ---- resvla-fullband: closed form -------------------------------------------------------------------


def test_the_fullband_anchor_equal_to_the_chunk_has_zero_loss_where_the_low_pass_one_does_not():
    x1 = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(spectral.lowpass(x1, 16), x1, atol=1e-5)  # k = T: the projection is identity
    def loss_of_the_chunk_as_anchor(variant, k):
        mask = (torch.arange(16) < k).float()[None, :, None]
        intent = variants.Intent(x1, spectral.dct(x1) * mask, mask, torch.full((3,), k))
        return variants.anchor_loss(make_config(variant), intent, x1, pad=None).item()

    assert loss_of_the_chunk_as_anchor("resvla-fullband", 16) < 1e-10  # μ = x1 is the optimum: every mode kept
    assert loss_of_the_chunk_as_anchor("resvla", 3) > 1e-3  # the low-pass target x_S differs from x1


# ---- mip: the reference's two passes, written out ---------------------------------------------------


def test_mip_samples_two_passes_from_zero_at_t0_then_at_t_star():
    torch.manual_seed(0)
    policy = Policy(config_of("mip")).eval()
    assert policy.config.mip_t_star == 0.9
    with torch.no_grad():  # away from the adaLN-zero start, where the output would not depend on t
        for p in policy.expert.parameters():
            p.add_(0.2 * torch.randn_like(p))
    batch = make_batch(5, torch.Generator().manual_seed(3))
    x1, path = normalized_sample(policy, batch)
    with torch.no_grad():
        cond, state = policy.encode(batch)
        zero = torch.zeros(5, T, 2)
        first = policy.velocity(zero, torch.zeros(5), cond, state)
        second = policy.velocity(first, torch.full((5,), 0.9), cond, state)
        at_zero = policy.velocity(first, torch.zeros(5), cond, state)
    assert path.shape[0] == 3 and torch.equal(path[0], zero)
    torch.testing.assert_close(path[1], first)
    torch.testing.assert_close(x1, second)
    assert not torch.allclose(second, at_zero, atol=1e-4)  # the second pass's time is t*, not 0
    assert torch.equal(x1, normalized_sample(policy, batch)[0])  # no noise at inference


def test_mip_loss_is_the_references_weighted_sum_on_the_noised_ground_truth():
    torch.manual_seed(0)
    policy = Policy(config_of("mip"))
    batch = make_batch(6, torch.Generator().manual_seed(4))
    torch.manual_seed(7)
    loss, metrics = policy.loss(batch)
    x1 = policy.normalizer.normalize("action", batch["action"])
    cond, state = policy.encode(batch)
    torch.manual_seed(7)
    eps = torch.randn(x1.shape)
    first = policy.velocity(torch.zeros_like(x1), torch.zeros(6), cond, state)
    second = policy.velocity(x1 + 0.1 * eps, torch.full((6,), 0.9), cond, state)
    # mip/losses.py: get_norm((pred − act) / t*) sums the squares over the action dimension, then a mean
    want = (((first - x1) / 0.9).pow(2).sum(-1).mean() + ((second - x1) / 0.1).pow(2).sum(-1).mean())
    torch.testing.assert_close(loss, want, rtol=1e-5, atol=1e-6)
    assert metrics["mse"] == pytest.approx((second - x1).pow(2).mean().item(), rel=1e-5)


def test_mip_t_star_is_mips_alone_and_an_old_mip_config_is_refused():
    with pytest.raises(ConfigError, match="mip_t_star applies to mip only"):
        make_config("pi0", mip_t_star=0.9)
    with pytest.raises(ConfigError, match="earlier"):
        make_config("mip", mip_t_star=None)  # what a config.json of the old rule resolves to
    with pytest.raises(ConfigError, match=r"\(0, 1\)"):
        make_config("mip", mip_t_star=1.0)


# ---- trained on the synthetic problem ----------------------------------------------------------------


@pytest.mark.learns
@pytest.mark.parametrize("variant", NEW)
def test_new_variant_learns_and_follows_the_instruction(trained, variant):
    policy, losses = trained[variant]
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert last < 0.5 * first, (first, last)
    policy.eval()
    n = len(INSTRUCTIONS)
    batch = {"observation.state": torch.zeros(n, 3), "task": list(INSTRUCTIONS)}
    x1, path = normalized_sample(policy, batch, nfe=4, generator=torch.Generator().manual_seed(0))
    chunk = policy.normalizer.unnormalize("action", x1)
    assert chunk.shape == (n, T, 2) and torch.isfinite(chunk).all()
    assert chunk[0, -1, 0] < -0.4 and chunk[1, -1, 0] > 0.4, chunk[:, -1]
    row = variants.VARIANTS[variant]
    assert path.shape[0] == (5 if row.flow else 1 + len(row.passes(policy.config)))
    assert torch.equal(path[-1], x1)


def test_anchor_only_executes_the_low_pass_anchor():
    torch.manual_seed(0)
    policy = Policy(config_of("anchor-only"), stats_of(make_batch(4096, torch.Generator().manual_seed(123))))
    policy.eval()
    batch = make_batch(6, torch.Generator().manual_seed(2))
    x1, _ = normalized_sample(policy, batch)
    with torch.no_grad():
        anchor = policy.intent(*policy.encode(batch)).anchor
    assert torch.equal(x1, anchor)
    assert torch.allclose(spectral.lowpass(x1, policy.config.cutoff_k), x1, atol=1e-5)


@pytest.mark.learns
def test_fullband_source_is_condition_dependent_and_full_band(trained):
    policy, _ = trained["resvla-fullband"]
    policy.eval()
    batch = make_batch(256, torch.Generator().manual_seed(4))
    x1 = policy.normalizer.normalize("action", batch["action"])
    with torch.no_grad():
        intent = policy.intent(*policy.encode(batch))
        x0 = policy.source(batch, generator=torch.Generator().manual_seed(1))
    assert bool(intent.mask.bool().all())  # no mode is cut
    # the source sits σ-close to its mean, and the mean near the data (far closer than N(0, I))
    assert (x0 - intent.anchor).pow(2).mean().sqrt() == pytest.approx(policy.config.source_sigma, rel=0.1)
    assert (intent.anchor - x1).pow(2).mean() < 0.25 * (x1.pow(2).mean() + 1.0)


@pytest.mark.learns
def test_save_and_reload(trained, tmp_path):
    for variant in NEW:
        policy, _ = trained[variant]
        policy.eval()
        policy.save_pretrained(tmp_path / variant)
        loaded = Policy.from_pretrained(tmp_path / variant)
        assert loaded.config == policy.config
        batch = make_batch(3, torch.Generator().manual_seed(3))
        a = normalized_sample(policy, batch, generator=torch.Generator().manual_seed(1))[0]
        b = normalized_sample(loaded, batch, generator=torch.Generator().manual_seed(1))[0]
        assert torch.equal(a, b)
