"""LIBERO as a row of the simulator table: suites, the seed rule, what a policy needs."""

import numpy as np
import pytest

pytest.importorskip("libero")

from resvla.envs import EnvSettings, episode_seed, get_suite, make_env, simulator_for  # noqa: E402
from resvla.errors import UserError  # noqa: E402
from resvla.policy.config import make_config  # noqa: E402

TASK = "libero_spatial/0"


def test_suites_resolve_through_the_table():
    tasks = get_suite("libero_spatial")
    assert len(tasks) == 10 and all(t.startswith("libero_spatial/pick_up_the_black_bowl") for t in tasks)
    assert get_suite(TASK) == tasks[:1]
    with pytest.raises(UserError, match="unknown suite or task 'libero_spacial'"):
        get_suite("libero_spacial")


def test_evaluation_seeds_are_the_official_init_states_and_training_seeds_are_not():
    env = make_env(TASK, EnvSettings(state="privileged"))
    try:
        official, info = env.reset(seed=episode_seed(TASK, "eval", 3))
        assert info["init_state"] == 3
        again, _ = env.unwrapped.reset(options={"init_state": 3})  # the same official state, directly
        np.testing.assert_allclose(official["observation.state"], again["observation.state"], atol=1e-6)
        sampled, info = env.reset(seed=episode_seed(TASK, "train", 3))
        assert info["init_state"] is None
        assert np.abs(sampled["observation.state"][8:] - official["observation.state"][8:]).max() > 1e-3
        with pytest.raises(UserError, match="official initial states"):
            env.reset(seed=episode_seed(TASK, "eval", 50))
    finally:
        env.close()


def test_settings_for_policies():
    sim = simulator_for(TASK)
    both = make_config("resvla", action_dim=7, state_dim=8,
                       image_keys=("observation.images.image", "observation.images.image2"))
    s = sim.settings_for(both)
    assert s.cameras == ("agent", "wrist") and s.image_size == 256 and s.state == "proprio"
    old = make_config("resvla", action_dim=7, state_dim=8,  # a checkpoint from before LeRobot's names
                      image_keys=("observation.images.image", "observation.images.wrist_image"))
    assert sim.settings_for(old).cameras == ("agent", "wrist_image")
    assert sim.settings_for(make_config("resvla", action_dim=7, state_dim=50)).state == "privileged"
    with pytest.raises(UserError, match="LIBERO renders"):
        sim.settings_for(make_config("resvla", action_dim=7, image_keys=("observation.images.corner2",)))
    assert [sim.image_key(c) for c in sim.cameras] == ["observation.images.image", "observation.images.image2"]


def test_an_old_checkpoints_wrist_key_gets_the_wrist_camera():
    """A policy trained on `observation.images.wrist_image` sees the wrist camera under that name."""
    sim = simulator_for(TASK)
    new, old = (make_env(TASK, EnvSettings(cameras=cams, image_size=32)) for cams in (("wrist",), ("wrist_image",)))
    try:
        a, _ = new.reset(seed=episode_seed(TASK, "eval", 0))
        b, _ = old.reset(seed=episode_seed(TASK, "eval", 0))
        assert "observation.images.image2" in a and "observation.images.wrist_image" not in a
        np.testing.assert_array_equal(b["observation.images.wrist_image"], a["observation.images.image2"])
        b2, *_ = old.step(np.zeros(7))
        assert set(b2) == {"observation.images.wrist_image", "observation.state", "task"}
    finally:
        new.close()
        old.close()
    with pytest.raises(UserError, match="twice"):
        make_env(TASK, EnvSettings(cameras=("wrist", "wrist_image")))
    assert sim.image_key("wrist_image") == "observation.images.wrist_image"


def test_pro_suites_evaluate_by_name_under_their_base_protocol(tmp_path):
    import json

    from resvla.eval.evaluate import evaluate
    from resvla.eval.options import EnvOptions, RunOptions

    tasks = get_suite("libero_object_temp_x0.3")
    assert len(tasks) == 10 and tasks[0] == "libero_object_temp_x0.3/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    assert simulator_for("libero_spatial_swap").default_max_episode_steps("libero_spatial_lan/0") == 220  # the base's
    summary = evaluate("expert", "libero_spatial_lan/1", 1, env=EnvOptions(max_episode_steps=3, seed_offset=1),
                       run=RunOptions(workers=1, progress=False, out_dir=tmp_path))  # the PRO suite's own init state 1
    assert summary["tasks"] == [get_suite("libero_spatial_lan")[1]] and summary["overall"]["n"] == 1
    (record,) = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert record["instruction"] == "take black bowl next to ramekin and place on plate" and record["steps"] == 3


def test_unknown_pro_suite_is_one_line_listing_them():
    with pytest.raises(UserError) as e:
        get_suite("libero_goal_with_banana")
    assert "\n" not in str(e.value) and "unknown LIBERO-PRO suite 'libero_goal_with_banana'" in str(e.value)
    assert "libero_goal_{lan,object,swap,task,with_blue_stick" in str(e.value)
