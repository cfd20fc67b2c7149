"""The ALOHA env and its expert on the real simulator (skipped without the `aloha` extra)."""

import numpy as np
import pytest

pytest.importorskip("gym_aloha")
pytest.importorskip("dm_control")

from resvla.envs.aloha import SIMULATOR, expert, sim  # noqa: E402
from resvla.envs.aloha.env import AlohaEnv  # noqa: E402
from resvla.envs.protocol import EnvSettings, Simulator  # noqa: E402
from resvla.errors import UserError  # noqa: E402

# Fixed seeds for the expert (measured, docs/aloha.md: both tasks succeed on all of seeds 0–29; insertion's
# seeds 0–4 all failed with the old mocap-planned insertion expert, 5/30).
GOOD = {"aloha-transfer-cube": (0, 1), "aloha-insertion": (0, 1, 2, 3)}


def run_expert(env, seed):
    env.reset(seed=seed)
    actions = []
    for _ in range(env.max_episode_steps):
        a = env.expert_action()
        actions.append(a)
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return info["success"], np.asarray(actions)
    return False, np.asarray(actions)


@pytest.mark.parametrize("task", sorted(GOOD))
def test_expert_succeeds_and_replay_reproduces_it(task):
    env = AlohaEnv(task, EnvSettings())
    for seed in GOOD[task]:
        success, actions = run_expert(env, seed)
        assert success, (task, seed)
        assert len(actions) < 300
        # the recorded actions, replayed open loop in a fresh env, give the same success at the same step
        fresh = AlohaEnv(task, EnvSettings())
        fresh.reset(seed=seed)
        ends = [fresh.step(a)[2] for a in actions]  # terminated, step by step
        assert ends[-1] and not any(ends[:-1])


def test_insertion_plan_is_closed_loop_in_the_joint_env():
    # The insertion is planned in a joint env: the env's replay of the plan is the planned rollout itself, to the
    # bit, and the peg reaches the pin with both objects held (reward 4).
    env = AlohaEnv("aloha-insertion", EnvSettings())
    assert env.expert_planner == "joint"
    env.reset(seed=5)
    seen = []
    plan = expert.plan("insertion", 5, log=lambda t, ph, r: seen.append(ph.data.qpos.copy()))
    assert plan.planned_success and plan.planner == "joint"
    for qpos in seen:
        _, _, terminated, _, _ = env.step(env.expert_action())
        np.testing.assert_array_equal(env.physics.data.qpos, qpos)
    assert terminated
    d = env.physics.named.data
    assert d.xpos["peg"][2] > 0.05 and d.xpos["socket"][2] > 0.05  # held in the air


def test_observation_keys_and_shapes():
    env = AlohaEnv("aloha-transfer-cube", EnvSettings(cameras=("top", "left_wrist"), image_size=64))
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation.images.top", "observation.images.left_wrist", "observation.state", "task"}
    for cam in ("top", "left_wrist"):
        img = obs[f"observation.images.{cam}"]
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 1
    assert obs["observation.state"].shape == (14,) and obs["observation.state"].dtype == np.float32
    assert obs["task"] == "pick up the cube and hand it over to the other arm"
    assert env.observation_space.contains(obs)
    obs, *_ = env.step(env.expert_action())
    assert obs["observation.images.top"].shape == (64, 64, 3)
    np.testing.assert_allclose(obs["observation.state"][[6, 13]], 0.1, atol=0.05)  # grippers as gym-aloha's start
    state_only = AlohaEnv("aloha-insertion", EnvSettings())
    obs, _ = state_only.reset(seed=0)
    assert set(obs) == {"observation.state", "task"}


def test_seeding_is_deterministic_and_matches_gym_aloha():
    from gym_aloha.utils import sample_box_pose

    env = AlohaEnv("aloha-transfer-cube", EnvSettings(cameras=("top",), image_size=32))
    a, _ = env.reset(seed=5)
    box5 = env.physics.data.qpos[16:19].copy()
    b, _ = env.reset(seed=6)
    c, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a["observation.images.top"], c["observation.images.top"])
    np.testing.assert_array_equal(box5, env.physics.data.qpos[16:19])
    assert not np.array_equal(a["observation.images.top"], b["observation.images.top"])
    np.testing.assert_allclose(sim.sample_object_pose("transfer_cube", 5), sample_box_pose(5))
    big = 2**62 + 7  # resvla's 63-bit episode seeds
    np.testing.assert_array_equal(sim.sample_object_pose("insertion", big), sim.sample_object_pose("insertion", big))


def test_simulator_protocol_and_errors():
    assert isinstance(SIMULATOR, Simulator)
    assert SIMULATOR.tasks("aloha-insertion,aloha-transfer-cube") == ["aloha-insertion", "aloha-transfer-cube"]
    assert len(SIMULATOR.action_names) == 14 and SIMULATOR.state_names(EnvSettings()) == list(SIMULATOR.action_names)
    with pytest.raises(UserError, match="did you mean 'aloha-insertion'") as err:
        SIMULATOR.tasks("aloha-insertio")
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="unknown ALOHA camera"):
        SIMULATOR.make_env("aloha-insertion", EnvSettings(cameras=("corner2",)))
    with pytest.raises(UserError, match="no 'full' state"):
        SIMULATOR.make_env("aloha-insertion", EnvSettings(state="full"))
    with pytest.raises(UserError):
        AlohaEnv("aloha-nope")


def test_unrendered_steps_leave_the_images_out_and_the_episode_unchanged():
    from resvla.envs.protocol import skips_render, step_env

    def episode(every: bool):
        env = AlohaEnv("aloha-transfer-cube", EnvSettings(cameras=("top",), image_size=32))
        assert skips_render(env)
        env.reset(seed=1)
        states = []
        for t in range(6):
            obs, reward, terminated, _, _ = step_env(env, env.expert_action(), every or t % 3 == 2)
            states.append((obs["observation.state"].tobytes(), reward, terminated))
            assert ("observation.images.top" in obs) == (every or t % 3 == 2)
        env.close()
        return states, obs["observation.images.top"]

    states, frame = episode(every=False)
    states_all, frame_all = episode(every=True)
    assert states == states_all
    np.testing.assert_array_equal(frame, frame_all)
