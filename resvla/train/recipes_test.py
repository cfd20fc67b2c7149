"""Named recipes: every override a valid key (through the real config loader), users win over them."""

import json

import pytest

from resvla.cli import main as cli_main
from resvla.config import ConfigError
from resvla.train import config as tc
from resvla.train import recipes


@pytest.mark.parametrize("name", list(recipes.RECIPES))
def test_every_recipe_resolves_through_the_config_loader(name):
    r = recipes.RECIPES[name]
    assert r.description and "\n" not in r.description and r.overrides
    tc.check_override_syntax(r.overrides)
    cfg = tc.build_config(None, [], recipe=recipes.recipe_overrides(name))
    # each override lands where it says (the loader refuses unknown keys; this checks the values took)
    assert tc.build_config(None, list(r.overrides)) == cfg
    keys = [o.split("=", 1)[0] for o in r.overrides]
    assert len(keys) == len(set(keys))
    assert not {"policy.variant", "policy.preset"} & set(keys)  # --variant / --preset stay the user's
    for variant in ("resvla", "pi0"):
        tc.build_config(None, [], variant=variant, recipe=list(r.overrides))


def test_the_libero_recipes_hold_the_papers_settings():
    cfg = tc.build_config(None, [], recipe=recipes.recipe_overrides("libero"))
    p = cfg.policy
    assert (p.chunk_size, p.n_action_steps, p.nfe) == (8, 5, 4)
    assert cfg.image_keys == ("observation.images.image", "observation.images.image2")
    assert (cfg.optim.lr_heads, cfg.optim.lr_backbone, cfg.optim.weight_decay, cfg.optim.warmup_steps) == \
        (1e-4, 1e-5, 1e-8, 5000)
    cpu = tc.build_config(None, [], recipe=recipes.recipe_overrides("libero-privileged-cpu"))
    assert cpu.image_keys == () and (cpu.policy.hidden, cpu.policy.backbone.width, cpu.policy.chunk_size) == (128, 64, 8)
    pix = tc.build_config(None, [], recipe=recipes.recipe_overrides("libero-frozen-cpu"))
    assert (pix.policy.backbone.name, pix.policy.backbone.frozen.image_resolution, pix.image_keys) == \
        ("frozen", 128, cfg.image_keys)  # both cameras, read at the resolution they are collected at
    assert (pix.policy.chunk_size, pix.policy.n_action_steps, pix.policy.hidden, pix.steps) == (8, 5, 128, 3000)
    gpu = tc.build_config(None, [], recipe=recipes.recipe_overrides("libero-qwen-gpu"))
    assert gpu.policy.backbone.name == "qwen-vl" and gpu.precision == "bf16" and gpu.policy.chunk_size == 8
    assert not recipes.RECIPES["libero-qwen-gpu"].runs_here


def test_flags_and_user_overrides_win_over_the_recipe(capsys):
    cfg = tc.build_config(None, ["policy.nfe=2"], recipe=recipes.recipe_overrides("libero"), steps=7)
    assert (cfg.steps, cfg.policy.nfe, cfg.policy.chunk_size) == (7, 2, 8)
    assert cli_main(["train", "--recipe", "aloha", "--steps", "9", "policy.chunk_size=10", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert (printed["steps"], printed["policy"]["chunk_size"], printed["policy"]["nfe"]) == (9, 10, 4)


def test_an_unknown_recipe_is_one_line_listing_the_known_ones(capsys):
    with pytest.raises(ConfigError, match="unknown recipe 'nope'; choose libero, libero-privileged-cpu"):
        recipes.recipe_overrides("nope")
    assert cli_main(["train", "--recipe", "nope", "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and all(name in err for name in recipes.RECIPES)


def test_help_lists_the_recipes(capsys):
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    out = capsys.readouterr().out
    assert all(f"  {name} " in out for name in recipes.RECIPES)


def test_a_recipes_pi0_arm_is_matched_to_resvla_by_default(tmp_path, capsys):
    """`resvla train --recipe R --variant pi0` sizes the expert to ResVLA (paper)'s parameters (policy/match.py),
    printing both counts; --match-params none keeps the recipe's network; a ResVLA run is not changed."""
    from resvla.config import from_dict
    from resvla.policy.config import PolicyConfig
    from resvla.policy.match import trainable_parameters

    def printed(*extra):
        assert cli_main(["train", "--recipe", "libero-privileged-cpu", "--print-config", *extra]) == 0
        out = capsys.readouterr()
        return from_dict(PolicyConfig, json.loads(out.out)["policy"]), out.err

    resvla, err = printed()
    assert "match:" not in err
    pi0, err = printed("--variant", "pi0")
    n, target = trainable_parameters(pi0), trainable_parameters(resvla)
    assert abs(n - target) <= 0.02 * target and (pi0.expert_depth, pi0.hidden) != (3, 128)
    assert f"{n:,} trainable parameters vs resvla/paper {target:,}" in err and "3 × 128 →" in err
    plain, err = printed("--variant", "pi0", "--match-params", "none")
    assert (plain.expert_depth, plain.hidden) == (3, 128) and "match:" not in err
    release, _ = printed("--variant", "pi0", "--match-params", "resvla:release")
    assert abs(trainable_parameters(release) - trainable_parameters(printed("--preset", "release")[0])) <= \
        0.02 * trainable_parameters(release)
    assert cli_main(["train", "--variant", "pi0", "--match-params", "nope", "--print-config"]) == 2
    assert "unknown variant 'nope'" in capsys.readouterr().err
    # without a recipe nothing is matched unless asked
    assert cli_main(["train", "--variant", "pi0", "--print-config"]) == 0
    assert "match:" not in capsys.readouterr().err


def test_the_aloha_cpu_recipe_is_the_measured_setting():
    cfg = tc.build_config(None, [], recipe=recipes.recipe_overrides("aloha-frozen-cpu"))
    p = cfg.policy
    assert (p.backbone.name, p.chunk_size, p.n_action_steps, cfg.steps) == ("frozen", 50, 25, 8000)
    assert cfg.image_keys == ("observation.images.top", "observation.images.left_wrist",
                              "observation.images.right_wrist")
    assert (cfg.optim.lr_heads, cfg.optim.warmup_steps) == (1e-3, 300)
