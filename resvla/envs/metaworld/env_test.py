"""The Meta-World env layer on the real simulator (small images, few episodes)."""

import numpy as np
import pytest

from resvla.envs import make_env
from resvla.envs.metaworld.env import UPSIDE_DOWN


def project(env, camera: str, point, size: int) -> tuple[float, float]:
    """(row, col) of world `point` in MuJoCo's raw render of `camera` (pinhole camera model)."""
    model, data = env.unwrapped_metaworld.model, env.unwrapped_metaworld.data
    c = model.camera(camera).id
    x, y, z = data.cam_xmat[c].reshape(3, 3).T @ (np.asarray(point) - data.cam_xpos[c])
    f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[c]) / 2)  # camera looks along -z, y up
    return size / 2 - f * y / -z, size / 2 + f * x / -z


def delivered(env, camera: str, point, size: int) -> tuple[float, float]:
    """Where `point` lands in the image the env returns (after its 180° turn, if any)."""
    r, c = project(env, camera, point, size)
    return (size - r, size - c) if camera in UPSIDE_DOWN else (r, c)


def run_expert(env, seed):
    obs, _ = env.reset(seed=seed)
    for t in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(env.expert_action())
        if terminated or truncated:
            return t + 1, info["success"], obs
    raise AssertionError("episode did not end")


def test_reset_is_reproducible_and_seeds_differ():
    a, b = (
        make_env("push-v3", image_size=32, full_state=True),
        make_env("push-v3", image_size=32, full_state=True),
    )
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    np.testing.assert_array_equal(oa["observation.state"], ob["observation.state"])
    np.testing.assert_array_equal(oa["observation.images.corner2"], ob["observation.images.corner2"])
    oc, _ = b.reset(seed=12)
    assert np.abs(oc["observation.state"][4:7] - oa["observation.state"][4:7]).max() > 1e-3  # puck moved
    # Unseeded resets continue a reproducible stream of fresh configurations.
    s1, s2 = a.reset()[1]["seed"], a.reset()[1]["seed"]
    b.reset(seed=11)
    assert (b.reset()[1]["seed"], b.reset()[1]["seed"]) == (s1, s2) and s1 != s2
    a.close(), b.close()


def test_observation_shapes_and_dtypes():
    env = make_env("reach-v3", image_size=48)
    obs, _ = env.reset(seed=0)
    assert obs["observation.images.corner2"].shape == (48, 48, 3)
    assert obs["observation.images.corner2"].dtype == np.uint8
    assert obs["observation.state"].shape == (4,) and obs["observation.state"].dtype == np.float32
    assert obs["task"] == "reach the goal"
    assert env.observation_space.contains(obs)
    env.close()
    full = make_env("reach-v3", camera=None, full_state=True)
    obs, _ = full.reset(seed=0)
    assert set(obs) == {"observation.state", "task"} and obs["observation.state"].shape == (39,)
    goal = obs["observation.state"][-3:]
    assert np.abs(goal).max() > 0.05  # the goal is in the state...
    hidden = make_env("reach-v3", camera=None, full_state=True, goal_in_state=False)
    assert not hidden.reset(seed=0)[0]["observation.state"][-3:].any()  # ...unless asked not to be
    assert full.expert_action().shape == (4,) and hidden.expert_action().dtype == np.float32


@pytest.mark.parametrize("camera", ["corner2", "corner"])
def test_images_are_upright_and_show_the_goal(camera):
    env = make_env("reach-v3", camera=camera, image_size=96)
    obs, _ = env.reset(seed=3)
    mw = env.unwrapped_metaworld
    # World "up" must point up in the image we return.
    low, high = delivered(env, camera, [0, 0.7, 0.0], 96), delivered(env, camera, [0, 0.7, 0.3], 96)
    assert high[0] < low[0] - 5
    # And the image must be the one that mapping describes: the red goal sphere sits where it says.
    img = obs[f"observation.images.{camera}"].astype(int)
    red = (img[..., 0] > 150) & (img[..., 1] < 60) & (img[..., 2] < 60)
    r, c = delivered(env, camera, mw._target_pos, 96)
    window = red[max(0, int(r) - 3) : int(r) + 4, max(0, int(c) - 3) : int(c) + 4]
    assert window.any(), "goal marker not found where the camera model puts it"
    env.close()


def test_expert_succeeds_on_reach_and_success_terminates():
    env = make_env("reach-v3", camera=None)
    for seed in range(3):
        steps, success, _ = run_expert(env, seed)
        assert success and steps < 150
    short = make_env("reach-v3", camera=None, max_episode_steps=5)
    short.reset(seed=0)
    ends = [short.step(np.zeros(4, np.float32))[2:4] for _ in range(5)]
    assert ends[-1] == (False, True) and not any(t or tr for t, tr in ends[:-1])


@pytest.mark.parametrize("task", ["drawer-open-v3", "window-close-v3"])
def test_reset_observation_is_not_stale(task):
    env = make_env(task, camera=None, full_state=True)
    mw = env.unwrapped_metaworld
    mw.seed(4)
    raw, _ = mw.reset()  # Meta-World's own reset observation
    obs, _ = env.reset(seed=4)
    after, *_ = env.step(np.zeros(4, np.float32))  # holding still: the object stays put
    obj, raw_obj, next_obj = obs["observation.state"][4:7], raw[4:7], after["observation.state"][4:7]
    assert np.abs(raw_obj - next_obj).max() > 0.05  # the bug is there in Meta-World...
    np.testing.assert_allclose(obj, next_obj, atol=2e-3)  # ...and fixed here
    np.testing.assert_allclose(
        obs["observation.state"][18:21], obs["observation.state"][:3]
    )  # prev = current


def test_paraphrases_come_from_the_seed():
    env = make_env("push-v3", camera=None, paraphrase=True)
    texts = [env.reset(seed=s)[0]["task"] for s in range(12)]
    assert texts == [env.reset(seed=s)[0]["task"] for s in range(12)]
    assert len(set(texts)) >= 3
    canonical = make_env("push-v3", camera=None)
    assert {canonical.reset(seed=s)[0]["task"] for s in range(4)} == {"push the puck to the goal"}


def test_unrendered_steps_leave_the_episode_unchanged():
    """step(render=False) leaves the image out and nothing else: the same states, rewards and success, and
    the frames that are rendered are those of rendering every step."""
    from resvla.envs.metaworld.env import frames_rendered
    from resvla.envs.protocol import skips_render, step_env

    def episode(every: bool):
        env = make_env("reach-v3", image_size=32)
        assert skips_render(env)
        obs, _ = env.reset(seed=5)
        frames, outcomes, before = [obs["observation.images.corner2"]], [], frames_rendered()
        for t in range(env.max_episode_steps):
            render = every or t % 5 == 4
            obs, reward, terminated, truncated, info = step_env(env, env.expert_action(), render)
            outcomes.append((obs["observation.state"].tobytes(), reward, terminated, info["success"]))
            assert ("observation.images.corner2" in obs) == render
            if t % 5 == 4:
                frames.append(obs["observation.images.corner2"])
            if terminated or truncated:
                break
        env.close()
        return frames, outcomes, frames_rendered() - before

    frames, outcomes, renders = episode(every=False)
    frames_all, outcomes_all, renders_all = episode(every=True)
    assert outcomes == outcomes_all and outcomes[-1][3]  # the expert succeeds, at the same step
    assert len(frames) > 3 and all((a == b).all() for a, b in zip(frames, frames_all, strict=True))
    assert renders_all == len(outcomes) and renders == len(outcomes) // 5
