import json

import pytest

from resvla.config import ConfigError, to_dict
from resvla.policy.config import PRESETS
from resvla.train import config as tc


def test_presets_resolve_into_explicit_policy_values():
    paper = tc.build_config(None, [], variant="resvla", preset="paper").policy
    release = tc.build_config(None, [], variant="resvla", preset="release").policy
    for preset, policy in (("paper", paper), ("release", release)):
        for key, value in PRESETS[("resvla", preset)].items():
            assert getattr(policy, key) == value, (preset, key)
    pi0 = tc.build_config(None, [], variant="pi0").policy
    assert (pi0.variant, pi0.preset, pi0.nfe, pi0.time_sampler) == ("pi0", "default", 10, "beta")


def test_file_then_flags_then_overrides(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({
        "steps": 123, "batch_size": 32, "optim": {"lr_heads": 1e-3},
        "policy": {"variant": "resvla", "preset": "release", "hidden": 64, "backbone": {"width": 96}},
    }))
    cfg = tc.build_config(path, ["batch_size=16", "policy.nfe=2", "ema.enabled=true"], steps=7, dataset="d")
    assert (cfg.steps, cfg.batch_size, cfg.dataset) == (7, 16, "d")  # flags beat the file, overrides beat both
    assert cfg.optim.lr_heads == 1e-3 and cfg.optim.lr_backbone == tc.OptimConfig().lr_backbone
    p = cfg.policy
    assert (p.preset, p.source_sigma, p.hidden, p.backbone.width, p.nfe) == ("release", 1.0, 64, 96, 2)
    assert cfg.ema.enabled
    # the written config reads back into the same config
    tc.save(cfg, tmp_path / "out.json")
    assert to_dict(tc.load(tmp_path / "out.json")) == to_dict(cfg)


def test_policy_variant_override_picks_the_preset():
    cfg = tc.build_config(None, ["policy.variant=pi0", "policy.nfe=3"])
    assert cfg.policy.variant == "pi0" and cfg.policy.time_sampler == "beta" and cfg.policy.nfe == 3


def test_resumed_config_keeps_its_values_and_refuses_a_new_preset():
    base = tc.build_config(None, ["policy.hidden=64", "steps=100"])
    cfg = tc.build_config(None, ["steps=200"], base=base)
    assert cfg.steps == 200 and cfg.policy.hidden == 64
    with pytest.raises(ConfigError, match="keeps its config"):
        tc.build_config(None, [], base=base, preset="release")


def test_config_mistakes_are_config_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    for make, match in [
        (lambda: tc.build_config(tmp_path / "missing.json"), "not found"),
        (lambda: tc.build_config(bad), "not valid JSON"),
        (lambda: tc.build_config(None, ["log.evry=3"]), "log.evry"),
        (lambda: tc.build_config(None, ["batch_size=many"]), "batch_size"),
        (lambda: tc.build_config(None, ["optim.betas=[0.9, 1.5]"]), "betas"),
        (lambda: tc.build_config(None, ["ema.decay=1"]), "ema.decay"),
        (lambda: tc.build_config(None, ["image_keys=[\"cam\"]"]), "observation.images"),
        (lambda: tc.build_config(None, ["steps"]), "key=value"),
    ]:
        with pytest.raises(ConfigError, match=match):
            make()


def test_every_key_has_a_type_a_default_and_a_meaning():
    keys = {k.key: k for k in tc.config_keys()}
    assert all(k.type and k.default and k.meaning for k in keys.values())
    assert keys["steps"].type == "int" and keys["steps"].default == "10000"
    assert keys["optim.betas"].type == "[float, float]" and keys["optim.betas"].default == "[0.9, 0.95]"
    assert keys["eval.nfe"].type == "int | null"
    # the meaning is the field's own comment in the dataclass source
    assert keys["policy.hidden"].meaning == "width of the anchor and the expert"
    assert keys["image_keys"].meaning.startswith("Cameras the policy sees")
    assert "Features" not in keys["policy.action_dim"].meaning  # a section heading is nobody's meaning
    text = tc.format_keys(list(keys.values()))
    assert all(line.split()[0] in keys for line in text.splitlines()[1:])


def test_override_syntax_and_the_short_policy_names():
    assert tc.is_override("policy.backbone.width=3") and tc.is_override("x=") and tc.is_override("a=b=c")
    assert not any(map(tc.is_override, ["--steps=3", "steps", "=3", "policy..hidden=3", "1a=2"]))
    with pytest.raises(ConfigError, match="the policy's settings are policy.nfe="):
        tc.build_config(None, ["nfe=2"])
    # image_keys is a training key too (the cameras): not taken for a policy key
    assert tc.build_config(None, ["image_keys=[]"]).image_keys == ()


def test_dotted_overrides_read_old_names_with_a_note(capsys):
    got = tc.dotted_overrides(["hidden=64", "policy.heads=2", "seed=1"], "bench")
    assert got == ["policy.hidden=64", "policy.heads=2", "seed=1"]
    assert capsys.readouterr().err.strip() == ("resvla bench: note: hidden= is deprecated, write policy.hidden= "
                                               "(the name resvla train uses)")
    with pytest.raises(ConfigError, match="use --steps"):
        tc.dotted_overrides(["steps=3"], "x", reserved={"steps": "use --steps"})
    with pytest.raises(ConfigError, match="divisible"):  # checked on top of the command's own base
        tc.dotted_overrides(["policy.heads=3"], "x", base=["policy.hidden=64"])
