"""Controllers: the observations of the environments that act → their actions. The scripted expert
reads each simulator's state; a policy plans a chunk for every environment whose action queue ran out
and executes `n_action_steps` of it (an `ActionChunkBroker`, one queue per slot, as episodes end at
different times), each episode drawing its flow noise from its own seed.

Torch is imported only where a learned policy acts (`ChunkController`, `load_policy`): the scripted
expert's spawned workers never import it (1.5 s each, `python -X importtime`)."""

from __future__ import annotations

import time

from resvla.envs.protocol import IMAGE_PREFIX
from resvla.errors import UserError

_LOADS = [0]  # Policy.from_pretrained calls made by evaluations in this process (workers report theirs)


def policy_loads() -> int:
    """How many policy copies evaluations have loaded so far, this process's and its workers' together."""
    return _LOADS[0]


def count_loads(n: int) -> None:
    """Add the copies a worker process reports it loaded."""
    _LOADS[0] += n


def load_policy(policy_dir: str, *, device: str, allow_backbone: bool = False, compile: str | None = None):
    """A checkpoint's Policy on `device`, compiled with the `compile` backend if one is given."""
    from resvla.policy.policy import Policy

    _LOADS[0] += 1
    policy = Policy.from_pretrained(policy_dir, map_location=device, allow_backbone=allow_backbone or None)
    return policy.compile_inference(backend=compile) if compile else policy


def flow_noise_seed(episode_seed: int, offset: int = 0) -> int:
    """The seed of an episode's flow noise: derived from the episode's seed (not the env's own stream)."""
    return (episode_seed * 0x9E3779B97F4A7C15 + 0x5EED + offset) % (1 << 63)


class Slot:
    """One environment running one episode inside a worker, in slot `row`."""

    def __init__(self, row: int, episode, env, obs):
        self.row, self.episode, self.env, self.obs = row, episode, env, obs
        self.steps, self.success, self.ret = 0, False, 0.0
        self.start = time.perf_counter()
        self.calls, self.policy_s, self.policy_s_amortized = 0, 0.0, 0.0
        self.frames: list | None = None


class ExpertController:
    def start(self, row: int) -> None:
        pass

    def reads_next(self, s: Slot) -> bool:
        return False  # the expert reads the simulator's state, never a frame

    def act(self, slots: list[Slot]):
        actions = []
        for s in slots:
            t0 = time.perf_counter()
            actions.append(s.env.expert_action())
            dt = time.perf_counter() - t0
            s.calls, s.policy_s, s.policy_s_amortized = s.calls + 1, s.policy_s + dt, s.policy_s_amortized + dt
        return actions

    def close(self) -> None:
        pass


class ChunkController:
    """Plans a chunk for every slot whose queue is empty, all in one batched call, and
    executes `n_action_steps` of it before re-planning that slot (an ActionChunkBroker,
    one queue per slot)."""

    def __init__(self, policy, *, nfe: int | None, device: str, noise_seed: int = 0):
        # torch (through resvla.policy) only here: the expert's workers never build this.
        import numpy as np
        import torch

        from resvla.policy.batch import from_env, take_rows
        from resvla.policy.broker import ActionChunkBroker

        self.torch, self.np, self.from_env, self.take_rows = torch, np, from_env, take_rows
        self.policy, self.nfe, self.device, self.noise_seed = policy, nfe, device, noise_seed
        self.generators: dict[int, object] = {}  # slot row → its episode's flow-noise generator
        cfg = policy.config
        self.n_steps = cfg.n_action_steps
        self.broker = ActionChunkBroker(cfg.n_action_steps)
        self.policy_image_keys = list(cfg.image_keys)

    def _policy_obs(self, obs: dict) -> dict:
        out = {k: v for k, v in obs.items() if not k.startswith(IMAGE_PREFIX)}
        images = {k: v for k, v in obs.items() if k.startswith(IMAGE_PREFIX)}
        keys = self.policy_image_keys
        if all(k in images for k in keys):
            out.update((k, images[k]) for k in keys)
        elif len(keys) == 1 and len(images) == 1:
            # The env renders another camera than the policy's own (a viewpoint test, --camera).
            out[keys[0]] = next(iter(images.values()))
        else:
            raise UserError(f"the policy reads {keys}; the env gives {sorted(images)}")
        return out

    def reads_next(self, s: Slot) -> bool:
        """Whether the policy reads the observation `s`'s env returns next (its chunk ran out)."""
        return self.broker.reads_next_observation(s.row)

    def start(self, row: int) -> None:
        self.broker.reset(row)  # a new episode in this slot: nothing queued from the last one
        self.generators.pop(row, None)

    def _generator(self, s: Slot):
        """The flow noise of an episode comes from its own seed: the same episode draws the same noise
        whichever worker runs it, in whichever slot, beside whichever other episodes."""
        g = self.generators.get(s.row)
        if g is None:
            g = self.generators[s.row] = self.torch.Generator().manual_seed(flow_noise_seed(s.episode.seed,
                                                                                         self.noise_seed))
        return g

    def act(self, slots: list[Slot]):
        by_row = {s.row: s for s in slots}

        def plan(rows: list[int]):
            need = [by_row[r] for r in rows]
            batch = self.from_env([self._policy_obs(s.obs) for s in need], device=self.device)
            # One call per episode, each with its episode's generator: a batched call would share one
            # noise stream, and batched matmuls round differently from single rows, so the episodes
            # would depend on which others ran beside them (worker count, slot schedule).
            t0 = time.perf_counter()
            chunks, own = [], []
            with self.torch.inference_mode():
                for j, s in enumerate(need):
                    t1 = time.perf_counter()
                    chunk = self.policy.sample(self.take_rows(batch, [j]), nfe=self.nfe, generator=self._generator(s))
                    chunks.append(chunk[:, : self.n_steps].float().cpu().numpy())
                    own.append(time.perf_counter() - t1)
            dt = time.perf_counter() - t0
            for s, mine in zip(need, own):  # latency: each slot waited dt; its own call took `mine`
                s.calls += 1
                s.policy_s += dt
                s.policy_s_amortized += mine
            return self.np.concatenate(chunks)

        return self.broker.act([s.row for s in slots], plan)

    def close(self) -> None:
        if hasattr(self.policy, "close"):  # a RemotePolicy's connection
            self.policy.close()
