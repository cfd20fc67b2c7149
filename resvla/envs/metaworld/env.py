"""Meta-World 3.1.1 behind the gymnasium API the rest of resvla speaks.

One episode is a function of one integer seed: `reset(seed=s)` seeds Meta-World's
own RNG (which its `reset(seed=)` ignores), so configurations are unlimited and
reproducible. Observations are numpy (see `resvla.policy.batch`):

  observation.images.<camera>  uint8 (H, W, 3), upright (absent without a camera)
  observation.state            float32 (4,): hand xyz + gripper opening (state "proprio"),
                               or the full 39-d Meta-World state (state "full")
  task                         the instruction text

`step(action, render=False)` leaves the image out of that step's observation (`skips_render`, see
`resvla.envs.protocol.step_env`): a frame costs ~11 ms at 96 px, the physics step 0.5 ms, and an
evaluated policy reads one frame per chunk. `frames_rendered()` counts this process's frames.

`terminated` is True on the first successful step (evaluation counts a success and
stops; demonstrations end there too); `truncated` after `max_episode_steps`.
"""

from __future__ import annotations

import string
import warnings
from typing import Any

import gymnasium as gym
import mujoco  # headless: resvla/__init__.py has chosen MUJOCO_GL before this import
import numpy as np
from gymnasium import spaces
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP

from resvla.envs.metaworld.instructions import instruction_for
from resvla.envs.protocol import IMAGE_PREFIX, STATE, EnvSettings
from resvla.envs.renderer import close_renderer, fast_rendering, open_renderer
from resvla.errors import UserError

CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
# These cameras' frames come out upside-down (measured: docs/metaworld.md); rotate them 180°.
UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})
# Scripted experts mostly need 30–200 steps (MT50, docs/metaworld.md); 300 leaves a learned
# policy room to be slower without making failed evaluation episodes very long.
MAX_EPISODE_STEPS = 300
FPS = 80  # Meta-World's control rate: timestep 2.5 ms × frame_skip 5
STATE_DIM = {"proprio": 4, "full": 39}  # by EnvSettings.state


_FRAMES = [0]  # frames rendered in this process (every env together)


def frames_rendered() -> int:
    """Camera frames the Meta-World envs of this process have rendered so far (measurements, tests)."""
    return _FRAMES[0]


def _with_model_edit(cls: type, edit) -> type:
    """A subclass of Meta-World env `cls` whose MuJoCo model is edited (`edit(spec)`) before compiling."""

    class Edited(cls):
        def _initialize_simulation(self):
            spec = mujoco.MjSpec.from_file(self.fullpath)
            edit(spec)
            model = spec.compile()
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
            return model, mujoco.MjData(model)

    Edited.__name__ = Edited.__qualname__ = cls.__name__ + "Edited"
    return Edited


class Scene:
    """Hook for scenes built on a Meta-World task (see `resvla.envs.metaworld.lang`): edit the model,
    re-place things after Meta-World's reset, and say the instruction."""

    base_task: str

    def edit_model(self, spec: mujoco.MjSpec) -> None:
        pass

    def setup(self, env: Any) -> None:
        """Once, after the Meta-World env is built (before its observation space is computed)."""

    def after_reset(self, env: Any, rng: np.random.Generator) -> None:
        pass

    def instruction(self, paraphrase_rng: np.random.Generator | None) -> str:
        raise NotImplementedError

    def wrap_expert(self, expert):
        """The scripted expert of this scene, given Meta-World's own for the base task (default: that one)."""
        return expert

    def exported_state(self, env: Any, raw: np.ndarray) -> np.ndarray:
        """The 39-d state as the policy sees it (the expert always gets Meta-World's own)."""
        return raw

    # The 39-d state ends with the goal; a scene where language names the goal must hide it.
    hides_goal: bool = False


def check_settings(settings: EnvSettings) -> None:
    """UserError unless Meta-World can produce `settings` (one camera at most, a 4-d or 39-d state)."""
    if len(settings.cameras) > 1:
        raise UserError(f"the Meta-World env renders one camera, not {len(settings.cameras)} "
                        f"({', '.join(settings.cameras)})")
    camera = settings.camera
    if camera is not None and camera not in CAMERAS:
        raise UserError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)} (or none)")
    if settings.state not in STATE_DIM:
        raise UserError(f"Meta-World has no {settings.state!r} state; it gives 'proprio' (4-d) or 'full' (39-d)")


class MetaWorldEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}
    skips_render = True  # step(action, render=False): no image this step (resvla.envs.protocol.step_env)
    simulator = "metaworld"  # its row in resvla.envs (a perturbation wrapper finds its adapter there)

    def __init__(self, task: str, settings: EnvSettings | None = None, scene: Scene | None = None):
        settings = EnvSettings(cameras=("corner2",)) if settings is None else settings
        base = scene.base_task if scene is not None else task
        if base not in ALL_V3_ENVIRONMENTS:
            raise UserError(f"unknown Meta-World task {task!r}; see `resvla.envs.get_suite('mt50')`")
        check_settings(settings)
        camera = settings.camera
        self.settings = settings
        self.task = task
        self.camera = camera
        self.image_size = settings.image_size
        self.full_state = settings.full_state
        self.paraphrase = settings.paraphrase
        self.scene = scene
        self.goal_in_state = settings.goal_in_state and not (scene is not None and scene.hides_goal)
        self.max_episode_steps = settings.max_episode_steps or MAX_EPISODE_STEPS
        self.fps = FPS

        cls = ALL_V3_ENVIRONMENTS[base]
        if scene is not None:
            cls = _with_model_edit(cls, scene.edit_model)
        env = cls()
        # Unlimited seeded configurations instead of Meta-World's 50 fixed benchmark tasks.
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # The expert always sees the goal; the goal is hidden (if asked) only in what we return.
        env._partially_observable = False
        if scene is not None:
            scene.setup(env)
        del env.sawyer_observation_space  # cached with a zero goal box: recompute it
        env.max_path_length = self.max_episode_steps
        fast_rendering(env.model)
        self._env = env
        expert = ENV_POLICY_MAP[base]()
        self._expert = scene.wrap_expert(expert) if scene is not None else expert
        self._renderer: mujoco.Renderer | None = None
        self._raw_obs: np.ndarray | None = None
        self._instruction = ""
        self._t = 0

        obs_spaces: dict[str, spaces.Space] = {
            STATE: spaces.Box(-np.inf, np.inf, (STATE_DIM[settings.state],), np.float32),
            "task": spaces.Text(max_length=256, charset=string.printable),
        }
        if camera is not None:
            obs_spaces[IMAGE_PREFIX + camera] = spaces.Box(
                0, 255, (self.image_size, self.image_size, 3), np.uint8
            )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.render_mode = "rgb_array"

    # --- gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # continue the stream: draw this episode's seed from the last one
            seed = int(self.np_random.integers(2**62))
        env = self._env
        env.seed(int(seed))
        env.reset()
        if self.scene is not None:
            self.scene.after_reset(env, np.random.default_rng([int(seed), 1]))
        self._raw_obs = self._fresh_obs()
        text_rng = np.random.default_rng([int(seed), 2]) if self.paraphrase else None
        if self.scene is not None:
            self._instruction = self.scene.instruction(text_rng)
        else:
            self._instruction = instruction_for(self.task, text_rng)
        self._t = 0
        return self._observation(), {"seed": int(seed), "success": False}

    def step(self, action, render: bool = True):
        """Gymnasium's step; `render=False` leaves the camera's image out of the observation."""
        if self._raw_obs is None:
            raise RuntimeError("call reset() before step()")
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(4), -1.0, 1.0)
        raw, reward, _, _, info = self._env.step(action)
        self._raw_obs = np.asarray(raw, dtype=np.float64)
        self._t += 1
        info = dict(info)
        info["success"] = bool(info["success"])
        terminated = info["success"]
        truncated = self._t >= self.max_episode_steps and not terminated
        return self._observation(render), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray:
        return self._render(self.camera or "corner2")

    def close(self):
        if self._renderer is not None:
            close_renderer(self._renderer)
            self._renderer = None
        self._env.close()

    # --- resvla extras ---------------------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current state (it reads the true goal)."""
        if self._raw_obs is None:
            raise RuntimeError("call reset() before expert_action()")
        with warnings.catch_warnings():  # experts warn on every clipped step
            warnings.simplefilter("ignore")
            a = self._expert.get_action(self._raw_obs)
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)

    @property
    def instruction(self) -> str:
        return self._instruction

    def refresh_observation(self) -> dict:
        """The observation of the simulator's current state, after something (a robustness
        perturbation) moved it outside `reset`/`step`."""
        self._raw_obs = self._fresh_obs()
        return self._observation()

    @property
    def render_context(self):
        """MuJoCo's render context once the env has rendered (None before): textures edited in the
        model must be re-uploaded to it (`mujoco.mjr_uploadTexture`)."""
        return None if self._renderer is None else self._renderer._mjr_context

    @property
    def unwrapped_metaworld(self):
        """The underlying Meta-World env (for measurements and tests)."""
        return self._env

    # --- internals -------------------------------------------------------------------
    def _fresh_obs(self) -> np.ndarray:
        """Meta-World's reset observation is computed before positions are propagated for
        six tasks (stale object position); recompute it from a forwarded state."""
        env = self._env
        mujoco.mj_forward(env.model, env.data)
        cur = env._get_curr_obs_combined_no_goal()
        env._prev_obs = cur
        obs = np.hstack([cur, cur, env._get_pos_goal()])
        space = env.sawyer_observation_space  # step() clips the same way
        return np.clip(obs, space.low, space.high).astype(np.float64)

    def _state(self) -> np.ndarray:
        raw = self._raw_obs
        if not self.full_state:
            return raw[:4].astype(np.float32)
        if self.scene is not None:
            raw = self.scene.exported_state(self._env, raw.copy())
        state = raw.astype(np.float32)
        if not self.goal_in_state:
            state[-3:] = 0.0
        return state

    def _render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = open_renderer(self._env.model, self.image_size, self.image_size)
        self._renderer.update_scene(self._env.data, camera=camera)
        _FRAMES[0] += 1
        img = self._renderer.render()
        if camera in UPSIDE_DOWN:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def _observation(self, render: bool = True) -> dict:
        obs = {STATE: self._state(), "task": self._instruction}
        if render and self.camera is not None:
            obs[IMAGE_PREFIX + self.camera] = self._render(self.camera)
        return obs
