"""gym-aloha's bimanual ViperX scenes (TransferCube, Insertion) behind the gymnasium API resvla speaks.

  observation.images.<camera>  uint8 (S, S, 3), rendered at the asked size S only when a camera is asked for
  observation.state            float32 (14,): joint positions in LeRobot's ALOHA layout
                               [left waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper,
                                right ... gripper], grippers normalized (0 closed, 1 open): gym-aloha's
                               `agent_pos`, LeRobot's `observation.state`
  task                         the instruction text
  action                       float32 (14,): joint-position targets, same layout (gym-aloha's action)

One episode is a function of one seed: `reset(seed=s)` places the objects as gym-aloha's `reset(seed=s)` does
(for s < 2**32). Success is reward 4 (gym-aloha's max): `terminated` on the first such step, `truncated` at the
step cap (300 by default, gym-aloha's). 50 Hz control (2 ms physics, 10 substeps).

`expert_action()` is the scripted expert (`resvla.envs.aloha.expert`): on the first call of an episode it plans
the episode (~0.4 s; transfer cube in the mocap env, insertion closed loop in a second joint env, see
`expert.PLANNER`) and then replays that joint trajectory, one action per step.
"""

from __future__ import annotations

import string

import gymnasium as gym
import mujoco  # headless: resvla/__init__.py chose MUJOCO_GL before this import
import numpy as np
from gymnasium import spaces

from resvla.envs.aloha import expert, sim, tasks
from resvla.envs.aloha.simulator import CAMERAS, FPS, MAX_EPISODE_STEPS
from resvla.envs.protocol import IMAGE_PREFIX, STATE, EnvSettings
from resvla.envs.renderer import close_renderer, fast_rendering, open_renderer
from resvla.errors import UserError

STATE_DIM = ACTION_DIM = 14


def check_settings(settings: EnvSettings) -> None:
    """UserError unless the ALOHA env can produce `settings`."""
    unknown = [c for c in settings.cameras if c not in CAMERAS]
    if unknown:
        raise UserError(f"unknown ALOHA camera {unknown[0]!r}; choose from {', '.join(CAMERAS)} (or none)")
    if settings.state != "proprio":
        raise UserError(f"the ALOHA env has no {settings.state!r} state; it gives 'proprio' (14 joint positions)")


class AlohaEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}
    skips_render = True  # step(action, render=False): no images this step (resvla.envs.protocol.step_env)
    simulator = "aloha"  # its row in resvla.envs (a perturbation wrapper finds its adapter there)

    def __init__(self, task: str, settings: EnvSettings | None = None):
        if not tasks.owns(task):
            raise UserError(f"unknown ALOHA task {task!r}; {tasks.hint(task)}")
        settings = EnvSettings(cameras=("top",)) if settings is None else settings
        check_settings(settings)
        self.task, self.settings = task, settings
        self.kind = tasks.scene_of(task)
        self.cameras = settings.cameras
        self.image_size = settings.image_size
        self.max_episode_steps = settings.max_episode_steps or MAX_EPISODE_STEPS
        self.fps = FPS
        self._env = sim.make_control_env(self.kind, "joint")
        self.expert_planner = expert.PLANNER[self.kind]  # "mocap" or "joint": where expert_action() plans
        self._planner = None  # the planner's env, built on the first expert_action()
        self._planner_mode = None
        self._plan: expert.Plan | None = None
        self._renderer: mujoco.Renderer | None = None
        self._seed: int | None = None
        self._qpos: np.ndarray | None = None
        self._instruction = ""
        self._t = 0
        obs_spaces: dict[str, spaces.Space] = {
            STATE: spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
            "task": spaces.Text(max_length=256, charset=string.printable),
        }
        for cam in self.cameras:
            obs_spaces[IMAGE_PREFIX + cam] = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-np.pi, np.pi, (ACTION_DIM,), np.float32)
        self.render_mode = "rgb_array"

    # --- gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**62))
        self._seed = int(seed)
        self._env.task.object_pose = sim.sample_object_pose(self.kind, self._seed)
        ts = self._env.reset()
        self._qpos = ts.observation["qpos"]
        text_rng = np.random.default_rng([self._seed, 2]) if self.settings.paraphrase else None
        self._instruction = tasks.instruction(self.task, text_rng)
        self._plan = None
        self._t = 0
        return self._observation(), {"seed": self._seed, "success": False}

    def step(self, action, render: bool = True):
        """Gymnasium's step; `render=False` leaves the cameras' images out of the observation."""
        if self._qpos is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        try:
            ts = self._env.step(action)
        except Exception as err:  # dm_control's PhysicsError: a diverged simulation ends the episode
            self._t += 1
            return self._observation(render), 0.0, False, True, {"success": False, "physics_error": str(err)}
        self._qpos = ts.observation["qpos"]
        self._t += 1
        reward = float(ts.reward)
        success = reward >= sim.MAX_REWARD
        truncated = self._t >= self.max_episode_steps and not success
        return self._observation(render), reward, success, truncated, {"success": success}

    def render(self) -> np.ndarray:
        return self._render(self.cameras[0] if self.cameras else "top")

    def close(self):
        if self._renderer is not None:
            close_renderer(self._renderer)
            self._renderer = None

    # --- resvla extras ---------------------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """The scripted expert's next action: its joint trajectory for this episode's seed (planned in the
        planner's env on the first call of an episode), one step per call; the last action once it has run out."""
        if self._seed is None:
            raise RuntimeError("call reset() before expert_action()")
        if self._plan is None:
            if self._planner is None or self._planner_mode != self.expert_planner:
                self._planner = sim.make_control_env(self.kind, self.expert_planner)
                self._planner_mode = self.expert_planner
            self._plan = expert.plan(self.kind, self._seed, self._planner, planner=self.expert_planner)
        joints = self._plan.joints
        return joints[min(self._t + 1, len(joints) - 1)].astype(np.float32)

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def physics(self):
        """The dm_control physics of the joint env (for measurements and tests)."""
        return self._env.physics

    # --- internals -------------------------------------------------------------------
    def _render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            model = self._env.physics.model.ptr
            fast_rendering(model)  # frames lose gym-aloha's shadows
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.image_size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.image_size)
            self._renderer = open_renderer(model, self.image_size, self.image_size)
        self._renderer.update_scene(self._env.physics.data.ptr, camera=camera)
        return self._renderer.render().copy()

    def _observation(self, render: bool = True) -> dict:
        obs = {STATE: np.asarray(self._qpos, dtype=np.float32), "task": self._instruction}
        for cam in self.cameras if render else ():
            obs[IMAGE_PREFIX + cam] = self._render(cam)
        return obs
