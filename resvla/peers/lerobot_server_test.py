"""The LeRobot adapter's wire format, end to end over a real websocket, without LeRobot: a stand-in
policy object with the few methods the adapter calls (`LeRobotChunks`' docstring), served by the
adapter, talked to by RemotePolicy and by `resvla eval --policy ws://…` in Meta-World."""

from __future__ import annotations

import asyncio
import contextlib
import enum
import json
import re
import threading
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch

from resvla.errors import UserError
from resvla.peers import lerobot_server as ls
from resvla.policy.batch import from_env
from resvla.serve.remote import RemotePolicy, WebsocketClient

CAM = "observation.images.corner2"
FeatureType = enum.Enum("FeatureType", "STATE VISUAL ENV ACTION")  # LeRobot's names (ft.type.name)


@dataclass
class Feature:
    type: FeatureType
    shape: tuple


@dataclass
class StandInConfig:
    type: str = "act"
    input_features: dict = field(default_factory=lambda: {CAM: Feature(FeatureType.VISUAL, (3, 32, 32)),
                                                           ls.STATE: Feature(FeatureType.STATE, (4,))})
    output_features: dict = field(default_factory=lambda: {"action": Feature(FeatureType.ACTION, (4,))})
    chunk_size: int = 10
    n_action_steps: int = 6
    observation_delta_indices: list | None = None
    temporal_ensemble_coeff: float | None = None


class StandInPolicy:
    """Like a LeRobot policy: a (B, chunk_size, D) chunk from a normalised batch; noise from torch's global
    RNG (as Diffusion draws it), so seeding is exercised."""

    def __init__(self, cfg: StandInConfig | None = None):
        self.config = cfg or StandInConfig()
        self.batches: list[dict] = []  # what predict_action_chunk was given

    def eval(self):
        return self

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        self.batches.append(batch)
        state = batch[ls.STATE]
        if self.config.observation_delta_indices is not None:  # (B, n_obs_steps, S): the newest
            state = state[:, -1]
        b, steps = state.shape[0], torch.arange(1, self.config.chunk_size + 1, dtype=torch.float32)
        image_term = batch[CAM].flatten(1).mean(1) if CAM in batch else torch.zeros(b)
        chunk = state[:, None, :] * steps[None, :, None] + image_term[:, None, None]
        return chunk + 0.01 * torch.randn(chunk.shape)


MEAN, STD = torch.tensor([0.1, -0.2, 0.3, 0.0]), torch.tensor([2.0, 0.5, 1.0, 4.0])


def preprocess(batch: dict) -> dict:  # stands in for the normaliser pipeline
    return {**batch, ls.STATE: (batch[ls.STATE] - MEAN) / STD}


def postprocess(actions: torch.Tensor) -> torch.Tensor:  # and the un-normaliser
    return actions * 3.0 - 1.0


def metadata(chunks: ls.LeRobotChunks, policy_id: str = "lerobot:stand-in@0123456789ab") -> dict:
    return chunks.metadata(policy_id, "stand-in", nfe=1)


@contextlib.contextmanager
def running(policy_fn, meta: dict, token: str | None = None):
    """The adapter's server on its own event loop in a thread; yields its ws:// address."""
    loop = asyncio.new_event_loop()
    server = loop.run_until_complete(ls.start(policy_fn, meta, "127.0.0.1", 0, token=token))
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield f"ws://127.0.0.1:{server.sockets[0].getsockname()[1]}"
    finally:
        async def close():
            server.close()
            await server.wait_closed()

        asyncio.run_coroutine_threadsafe(close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


def observation(rng, size: int = 32) -> dict:
    return {CAM: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            ls.STATE: rng.standard_normal(4).astype(np.float32), "task": "reach the goal"}


def expected(policy: StandInPolicy, batch: dict, generator: torch.Generator) -> torch.Tensor:
    """What the adapter must return, computed here: a seed drawn from the generator, the global RNG seeded,
    the chunk of the pre-processed batch cut to n_action_steps, post-processed."""
    torch.manual_seed(int(torch.randint(0, 2**63 - 1, (1,), generator=generator)))
    return postprocess(policy.predict_action_chunk(preprocess(batch))[:, : policy.config.n_action_steps])


def test_remote_policy_gets_the_chunk_lerobot_would_execute():
    policy = StandInPolicy()
    chunks = ls.LeRobotChunks(policy, preprocess, postprocess)
    rng = np.random.default_rng(0)
    with running(chunks, metadata(chunks), token="s3cret") as url, RemotePolicy(url, token="s3cret") as remote:
        cfg = remote.config
        assert (cfg.variant, cfg.image_keys, cfg.image_size, cfg.state_dim, cfg.action_dim) == (
            "lerobot-act", (CAM,), (32, 32), 4, 4)
        assert (cfg.chunk_size, cfg.n_action_steps, cfg.nfe) == (6, 6, 1)  # the queue, not the model's 10
        assert remote.metadata["policy_id"] == "lerobot:stand-in@0123456789ab"
        g_remote, g_local = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        for n in (2, 1):
            batch = from_env([observation(rng) for _ in range(n)])
            got = remote.sample(batch, generator=g_remote)
            want = expected(StandInPolicy(), batch, g_local)
            assert got.shape == (n, 6, 4)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
        assert torch.equal(g_remote.get_state(), g_local.get_state())  # the generator came back advanced
        # RemotePolicy's action queue: 6 actions from one chunk, then a new plan.
        remote.reset()
        batch = from_env([observation(rng)])
        calls = len(policy.batches)
        for _ in range(7):
            remote.select_action(batch)
        assert len(policy.batches) == calls + 2


def test_openpi_requests_and_mistakes():
    """A plain openpi observation gets a (T, D) chunk; a mistake is one `bad request` line and the connection
    stays usable; the same seed gives the same chunk."""
    chunks = ls.LeRobotChunks(StandInPolicy(), preprocess, postprocess)
    rng = np.random.default_rng(1)
    with running(chunks, metadata(chunks)) as url:
        client = WebsocketClient(url, timeout_s=30)
        assert client.get_server_metadata()["server"] == ls.SERVER
        obs = observation(rng)
        a = client.infer({**obs, "seed": 7})["actions"]
        assert a.shape == (6, 4) and a.dtype == np.float32
        np.testing.assert_array_equal(client.infer({**obs, "seed": 7})["actions"], a)
        for bad, says in [({**obs, CAM: obs[CAM][:16]}, "has shape (16, 32, 3)"),
                          ({**obs, ls.STATE: np.zeros(3)}, "must be 4 numbers"),
                          ({k: v for k, v in obs.items() if k != CAM}, "missing"),
                          ({**obs, "seed": -1}, "seed must be"),
                          ({"__batch__": []}, "__batch__ must be")]:
            with pytest.raises(RuntimeError, match=re.escape(says)) as e:
                client.infer(bad)
            assert str(e.value).splitlines()[-1].startswith("bad request: ")
        client._ws.send("not msgpack")
        assert client._ws.recv(timeout=30).startswith("bad request: expected a binary")
        assert client.infer(obs)["actions"].shape == (6, 4)  # still served
        client.close()


def test_what_cannot_be_served_is_refused_at_load():
    with pytest.raises(UserError, match="temporal ensembling"):
        ls.LeRobotChunks(StandInPolicy(StandInConfig(temporal_ensemble_coeff=0.01)), preprocess, postprocess)
    other_state = StandInConfig()
    other_state.input_features["observation.velocity"] = Feature(FeatureType.STATE, (7,))
    with pytest.raises(UserError, match="observation.velocity"):
        ls.LeRobotChunks(StandInPolicy(other_state), preprocess, postprocess)
    two_obs = StandInConfig(type="diffusion", observation_delta_indices=[-1, 0])
    with pytest.raises(UserError, match="--repeat-obs"):
        ls.LeRobotChunks(StandInPolicy(two_obs), preprocess, postprocess)


def test_environment_state_is_the_flat_state_cut_after_the_robot_values():
    """A state-only ACT/Diffusion (split_state.py's dataset: observation.state = the robot's first values,
    observation.environment_state = the rest) gets the client's flat state cut at the same place."""
    cfg = StandInConfig(input_features={ls.ENV: Feature(FeatureType.ENV, (3,)), ls.STATE: Feature(FeatureType.STATE, (2,))})
    policy = StandInPolicy(cfg)
    chunks = ls.LeRobotChunks(policy, lambda b: b, lambda a: a)
    assert (chunks.images, chunks.state_dim) == ({}, 5)
    assert metadata(chunks)["state_dim"] == 5
    flat = np.arange(5, dtype=np.float32)
    chunks([{ls.STATE: flat, "task": "t"}])
    seen = policy.batches[-1]
    assert torch.equal(seen[ls.STATE], torch.tensor([[0.0, 1.0]]))
    assert torch.equal(seen[ls.ENV], torch.tensor([[2.0, 3.0, 4.0]]))
    with pytest.raises(ls.BadRequest, match="must be 5 numbers"):
        chunks([{ls.STATE: flat[:2], "task": "t"}])


def test_repeat_obs_stacks_the_current_observation():
    policy = StandInPolicy(StandInConfig(type="diffusion", observation_delta_indices=[-1, 0]))
    chunks = ls.LeRobotChunks(policy, preprocess, postprocess, repeat_obs=True)
    rows = [observation(np.random.default_rng(2))]
    assert chunks(rows).shape == (1, 6, 4)
    seen = policy.batches[-1]
    assert seen[CAM].shape == (1, 2, 3, 32, 32) and seen[ls.STATE].shape == (1, 2, 4)
    assert torch.equal(seen[ls.STATE][:, 0], seen[ls.STATE][:, 1])
    assert chunks.repeats  # load() marks its policy id +repeat-obs


@pytest.mark.parametrize("deltas", [None, [0]])
def test_repeat_obs_on_a_one_observation_policy_repeats_nothing(deltas):
    """ACT (no time axis) or n_obs_steps=1 under --repeat-obs: served as without it, under the plain id."""
    cfg = StandInConfig(type="diffusion" if deltas else "act", observation_delta_indices=deltas)
    rows = [observation(np.random.default_rng(2))]
    plain, flagged = StandInPolicy(cfg), StandInPolicy(cfg)
    ls.LeRobotChunks(plain, preprocess, postprocess)(rows)
    chunks = ls.LeRobotChunks(flagged, preprocess, postprocess, repeat_obs=True)
    chunks(rows)
    assert not chunks.repeats
    assert all(torch.equal(plain.batches[-1][k], flagged.batches[-1][k]) for k in (CAM, ls.STATE))


def test_checkpoint_id_follows_weights_config_and_processors(tmp_path):
    ckpt = tmp_path / "000500" / "pretrained_model"
    ckpt.mkdir(parents=True)
    for name, text in [("config.json", "{}"), ("model.safetensors", "w"), ("train_config.json", "{}"),
                       ("policy_preprocessor.json", "{}"), ("policy_preprocessor_step_3_normalizer.safetensors", "a")]:
        (ckpt / name).write_text(text)
    first = ls.checkpoint_id(ckpt)
    assert first.startswith("lerobot:000500@") and len(first.rpartition("@")[2]) == 12
    (ckpt / "train_config.json").write_text(json.dumps({"output_dir": "elsewhere"}))  # not the policy
    assert ls.checkpoint_id(ckpt) == first
    (ckpt / "policy_preprocessor_step_3_normalizer.safetensors").write_text("other stats")
    assert ls.checkpoint_id(ckpt) != first
    assert ls.checkpoint_id(ckpt, repeat_obs=True).endswith("+repeat-obs")


def test_resvla_eval_through_the_adapter(tmp_path):
    """`resvla eval --policy ws://…` (its Python API, one worker) runs Meta-World episodes on the served
    stand-in and records the adapter's policy id."""
    from resvla.common.jsonl import read_jsonl
    from resvla.eval.evaluate import evaluate
    from resvla.eval.options import EnvOptions, RunOptions

    chunks = ls.LeRobotChunks(StandInPolicy(), preprocess, lambda a: torch.tanh(postprocess(a)))
    with running(chunks, metadata(chunks)) as url:
        summary = evaluate(url, "reach-v3", 2, env=EnvOptions(max_episode_steps=8),
                           run=RunOptions(workers=1, out_dir=tmp_path, progress=False))
    records = read_jsonl(tmp_path / "episodes.jsonl")
    assert [(r["episode"], r["steps"], r["policy_calls"]) for r in records] == [(0, 8, 2), (1, 8, 2)]
    assert {r["policy"] for r in records} == {"lerobot:stand-in@0123456789ab"}
    assert summary["per_task"]["reach-v3"]["n"] == 2
