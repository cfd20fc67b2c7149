"""One worker's episodes: `envs_per_worker` environments stepped in lock-step, a controller acting for
all of them at once, and each finished episode reported as its record (a line of episodes.jsonl).

Frames are rendered only where they are read: an env step whose observation no policy call and no
video will see is taken with `render=False` (`resvla.envs.protocol.step_env`; the broker says when
the next observation is read, at the end of each queued chunk), which leaves the episodes as they
are and makes an image policy's evaluation 2–3× faster (MT10, docs/speed.md). The env variable
RESVLA_RENDER_EVERY_STEP=1 renders every step again (a check that it changes nothing)."""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import imageio.v2 as imageio

from resvla.envs import EnvSettings, make_env
from resvla.envs.protocol import IMAGE_PREFIX, step_env
from resvla.eval.controllers import ChunkController, ExpertController, Slot, load_policy
from resvla.eval.plan import Episode

RENDER_EVERY_STEP = "RESVLA_RENDER_EVERY_STEP"  # "1": render every step's frames (debugging; same episodes)


def _render_every_step() -> bool:
    return os.environ.get(RENDER_EVERY_STEP, "").strip() not in ("", "0")


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker needs (picklable: workers are spawned)."""

    policy_dir: str | None  # None: the scripted expert (or a server)
    policy_id: str
    nfe: int | None
    env: EnvSettings  # what the envs render and return (no camera: state only)
    policy_camera: str | None  # the camera the policy looks through (None: it sees no image)
    envs_per_worker: int
    video_dir: str | None
    videos: int  # record episodes with index < videos
    device: str
    server: str | None = None  # ws://HOST:PORT of a `resvla serve` policy
    token: str | None = None
    noise_seed: int = 0  # mixed into every episode's flow-noise seed (the same in every worker)
    allow_backbone: bool = False  # Policy.from_pretrained's allow_backbone
    compile: str | None = None  # a Policy.compile_inference backend for every loaded copy (docs/speed.md)
    served_config: Any = None  # policy_in="main": the PolicyConfig of the policy the main process runs
    instructions_digest: str | None = None  # of env.perturb_instructions' content (a setting of every record)


def episode_settings(spec: WorkerSpec) -> dict:
    """The SETTING_KEYS (resvla.eval.plan) of the episodes `spec` runs (what a resume compares)."""
    return {"policy": spec.policy_id, "nfe": spec.nfe, "camera": spec.policy_camera,
            "paraphrase": spec.env.paraphrase, "max_steps": spec.env.max_episode_steps,
            "perturb": spec.env.perturb or None, "instructions": spec.instructions_digest,
            "render": spec.env.render}


def spec_policy(spec: WorkerSpec):
    """The checkpoint's Policy as `spec` loads it."""
    return load_policy(spec.policy_dir, device=spec.device, allow_backbone=spec.allow_backbone, compile=spec.compile)


def _make_controller(spec: WorkerSpec, policy=None):
    if spec.policy_dir is None and spec.server is None and policy is None:
        return ExpertController()
    if policy is None and spec.server is not None:
        from resvla.serve.remote import RemotePolicy

        policy = RemotePolicy(spec.server, token=spec.token)
    elif policy is None:
        policy = spec_policy(spec)
    # noise: a CPU generator per episode (controllers.flow_noise_seed)
    return ChunkController(policy, nfe=spec.nfe, device=spec.device, noise_seed=spec.noise_seed)


class _EnvPool:
    """Reuses environments across episodes; keeps at most `capacity` idle ones."""

    def __init__(self, spec: WorkerSpec):
        self.spec = spec
        self.idle: collections.OrderedDict = collections.OrderedDict()  # id → (task, env)

    def acquire(self, task: str):
        for key, (t, env) in self.idle.items():
            if t == task:
                del self.idle[key]
                return env
        return make_env(task, self.spec.env)

    def release(self, task: str, env) -> None:
        self.idle[id(env)] = (task, env)
        while len(self.idle) > self.spec.envs_per_worker:
            _, (_, old) = self.idle.popitem(last=False)
            old.close()

    def close(self) -> None:
        for _, env in self.idle.values():
            env.close()
        self.idle.clear()


def _frame(obs: dict):
    """The video frame of an observation: its first camera's image (the env renders the video camera first)."""
    return next(v for k, v in obs.items() if k.startswith(IMAGE_PREFIX))


def _write_video(path: Path, frames: list, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part.mp4")
    with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=16) as writer:
        for frame in frames:
            writer.append_data(frame)
    tmp.replace(path)  # a half-written video never carries the final name


def _record(spec: WorkerSpec, s: Slot) -> dict:
    """One line of episodes.jsonl: the episode, its outcome, and the settings it ran under."""
    ep = s.episode
    return {
        "task": ep.task, "episode": ep.index, "seed": ep.seed, "success": s.success, "steps": s.steps,
        "return": round(s.ret, 6), "instruction": s.obs.get("task"), **episode_settings(spec),
        "wall_s": round(time.perf_counter() - s.start, 4), "policy_calls": s.calls,
        "policy_s": round(s.policy_s, 6), "policy_s_amortized": round(s.policy_s_amortized, 6),
    }


def run_episodes(spec: WorkerSpec, next_episode: Callable[[], Episode | None], report: Callable[[dict], None],
                 policy=None, should_stop: Callable[[], bool] = lambda: False) -> None:
    """Run episodes until `next_episode` returns None, `envs_per_worker` at a time in
    lock-step, and `report` each one's record as it finishes."""
    controller = _make_controller(spec, policy)
    every_frame = _render_every_step()
    pool = _EnvPool(spec)
    slots: list[Slot | None] = [None] * spec.envs_per_worker
    exhausted = False
    try:
        while True:
            for i in range(len(slots)):
                if slots[i] is None and not exhausted:
                    ep = next_episode()
                    if ep is None:
                        exhausted = True
                        continue
                    env = pool.acquire(ep.task)
                    obs, _ = env.reset(seed=ep.seed)
                    slots[i] = Slot(i, ep, env, obs)
                    controller.start(i)
                    if spec.video_dir and ep.index < spec.videos:
                        slots[i].frames = [_frame(obs)]
            active = [s for s in slots if s is not None]
            if not active or should_stop():
                return
            for s, action in zip(active, controller.act(active)):
                # Render only the frames a policy call or a video reads (the reset frame always is).
                render = every_frame or s.frames is not None or controller.reads_next(s)
                s.obs, reward, terminated, truncated, info = step_env(s.env, action, render)
                s.steps += 1
                s.ret += float(reward)
                s.success = s.success or bool(info.get("success", False))
                if s.frames is not None:
                    s.frames.append(_frame(s.obs))
                if s.success or terminated or truncated or s.steps >= s.env.max_episode_steps:
                    ep = s.episode
                    if s.frames is not None:
                        _write_video(Path(spec.video_dir) / f"{ep.task}_ep{ep.index:03d}.mp4", s.frames, s.env.fps)
                    report(_record(spec, s))
                    pool.release(ep.task, s.env)
                    slots[s.row] = None
    finally:
        for s in slots:
            if s is not None:
                s.env.close()
        pool.close()
        controller.close()
