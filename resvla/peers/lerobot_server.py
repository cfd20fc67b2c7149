"""Serve a LeRobot policy checkpoint over openpi's websocket protocol, so that
`resvla eval --policy ws://HOST:PORT` and `resvla compare` evaluate it like one of our checkpoints.

It runs INSIDE a LeRobot 0.6.1 virtual environment (scripts/setup-lerobot.sh, docs/peers.md). Of resvla
it imports only `resvla.serve.msgpack_numpy` (openpi's wire codec; it imports numpy and msgpack, nothing
else, so it is imported rather than copied: one strict decoder, not two) and `resvla.errors` (no imports),
so the checkout only has to be on the path:

    PYTHONPATH=/path/to/resvla /path/to/lerobot-venv/bin/python -m resvla.peers.lerobot_server \\
        --policy outputs/train/act/checkpoints/last/pretrained_model
    resvla eval --policy ws://127.0.0.1:8000 --suite mt10

Three layers, so the wire format is tested without LeRobot (lerobot_server_test.py):
  * `start(policy_fn, metadata, host, port)` / `serve(...)`: the protocol resvla serve speaks
    (docs/serving.md). On connect the metadata map; then each binary msgpack-numpy frame (one
    observation, or our extension `{"__batch__": [obs, ...]}`, with an optional `rng_state`) is answered
    with `{"actions": (T, D) or (B, T, D) float32, "policy_timing", "server_timing"}` (+ the advanced
    `rng_state`); a client's mistake with one text frame `bad request: …` and a failure of the policy
    with `server error: …`, the connection staying open. `GET /healthz` answers 200.
  * `LeRobotChunks(policy, preprocessor, postprocessor)`: observation rows → the chunk LeRobot executes.
  * `load(path)`: the checkpoint and its processors, as `lerobot-eval` loads them.

Which chunk. In 0.6.1 a policy's `select_action` keeps an action queue and, when it is empty, refills it
with `predict_action_chunk(batch)[:, :n_action_steps]` (ACT: the first n_action_steps of its chunk_size
predictions, 100 of 100 by default; Diffusion: `predict_action_chunk` already returns the n_action_steps
actions from the current observation on, out of its horizon). We call `predict_action_chunk` and keep
the same first n_action_steps: the queue select_action would execute, one action per step, before it
plans again. The postprocessor (un-normalisation, to CPU) runs on the whole chunk; it works elementwise
per action dimension, so the numbers are those of post-processing one action at a time (checked against
`select_action` by the LeRobot test). The metadata's `chunk_size` and `n_action_steps` are both that
length, so `resvla eval` executes the whole queue and then re-plans, as lerobot-eval does.

Refused, with one line, at load:
  * ACT's temporal ensembling (`temporal_ensemble_coeff`): it re-plans every step and averages the
    overlapping chunks, state the server would have to keep per episode; the protocol is stateless.
  * Several past observations (`observation_delta_indices` longer than 1; Diffusion's default
    n_obs_steps=2): a client sends only the observation at which it re-plans, so the history is not
    there. `--repeat-obs` serves such a policy anyway with the current observation repeated n_obs_steps
    times (what LeRobot itself does at an episode's first step) and marks the policy id `+repeat-obs`,
    so those results never pair with a faithful evaluation (a policy that reads one observation is
    served as without the flag, under its plain id).
  * Input features other than camera images (`observation.images.<camera>`), `observation.state` and
    `observation.environment_state` (`resvla eval` sends nothing else), and an action that is not one
    flat vector.

Environment state. ACT and Diffusion train without a camera only on an `observation.environment_state`;
`split_state.py` makes such a dataset from a state-only one by cutting its flat state after the robot's
values. `resvla eval` sends that flat state as `observation.state`; a policy that reads both is served
with the first `observation.state` values as its robot state and the rest as its environment state, the
same cut, so it reads what it trained on (`state_dim` in the metadata is their sum).

Noise. LeRobot draws its sampling noise (Diffusion's prior and DDPM steps) from torch's global RNG. A
request with an `rng_state` (RemotePolicy sends its episode generator's) or an integer `seed` has one
63-bit seed drawn from that generator, and the global RNG is seeded with it before the call (calls run
one at a time on one thread); the advanced state goes back. So the same request gives the same chunk.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import hmac
import http
import logging
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import websockets
from websockets.asyncio.server import Server, ServerConnection
from websockets.asyncio.server import serve as ws_serve

from resvla.errors import UserError
from resvla.serve import msgpack_numpy

log = logging.getLogger("resvla.peers.lerobot_server")

SERVER = "resvla-lerobot"  # RemotePolicy accepts servers that speak the __batch__ and rng_state extensions
BATCH, RNG_STATE, SEED = "__batch__", "rng_state", "seed"  # as in resvla/serve/requests.py
STATE, ENV, TASK, IMAGE_PREFIX = "observation.state", "observation.environment_state", "task", "observation.images."
MAX_ROWS = 256
# The key map RemotePolicy reads: clients send the policy's own feature names (resvla's Meta-World names).
KEYMAP = {"name": "lerobot", "images": None, "state": [STATE], "prompt": TASK}

PolicyFn = Callable[[list[dict], "torch.Generator | None"], np.ndarray]  # rows, generator → (B, T, D)


class BadRequest(ValueError):
    """A client's mistake: answered with one text frame, never fatal."""


# ---- the protocol ------------------------------------------------------------------------
def decode(message: bytes | str) -> tuple[list[dict], bool, torch.Generator | None, bool]:
    """One frame → (observation rows, whether it was one openpi observation, its generator or None,
    whether the reply carries the generator's state back: it came as an `rng_state`)."""
    if isinstance(message, str):
        raise BadRequest("expected a binary msgpack frame, got text")
    try:
        obs = msgpack_numpy.unpackb(message)
    except Exception as e:  # msgpack raises several types for garbage; the codec ValueError for bad arrays
        raise BadRequest(f"not a msgpack-numpy message ({type(e).__name__}: {e})") from None
    if not isinstance(obs, dict):
        raise BadRequest(f"an observation must be a map, got {type(obs).__name__}")
    single = BATCH not in obs
    rows = [obs] if single else obs[BATCH]
    if not isinstance(rows, list) or not 1 <= len(rows) <= MAX_ROWS or not all(isinstance(r, dict) for r in rows):
        raise BadRequest(f"{BATCH} must be a list of 1 to {MAX_ROWS} observation maps")
    generator = None
    seed = obs.get(SEED) if single else None
    if seed is not None:
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
            raise BadRequest(f"seed must be an integer in [0, 2**63), got {seed!r}")
        generator = torch.Generator().manual_seed(int(seed))
    state = obs.get(RNG_STATE)
    if state is not None:
        if not isinstance(state, np.ndarray) or state.dtype != np.uint8 or state.ndim != 1:
            raise BadRequest(f"{RNG_STATE} must be a 1-d uint8 array (torch.Generator.get_state())")
        generator = torch.Generator()
        try:
            generator.set_state(torch.from_numpy(state.copy()))
        except RuntimeError as e:
            raise BadRequest(f"{RNG_STATE} is not a torch CPU generator state: {e}") from None
    return rows, single, generator, state is not None


class _Handler:
    def __init__(self, policy_fn: PolicyFn, metadata: dict, token: str | None):
        self.policy_fn, self.metadata, self.token = policy_fn, metadata, token
        self.shape = (int(metadata["chunk_size"]), int(metadata["action_dim"]))
        self._infer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lerobot-infer")  # one call at a time

    def process_request(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.token is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.token}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong api key\n")
        return None

    def answer(self, message) -> dict:
        """One frame → the reply map (BadRequest: the client's mistake; anything else: the policy's)."""
        start = time.monotonic()
        rows, single, generator, echo_state = decode(message)
        actions = np.asarray(self.policy_fn(rows, generator), dtype=np.float32)
        if actions.shape != (len(rows), *self.shape):
            raise RuntimeError(f"the policy gave actions of shape {actions.shape}, not {(len(rows), *self.shape)}")
        ms = (time.monotonic() - start) * 1000
        reply = {"actions": actions[0] if single else actions,
                 "policy_timing": {"infer_ms": ms, "batch_size": len(rows)}, "server_timing": {"infer_ms": ms}}
        if echo_state:
            reply[RNG_STATE] = generator.get_state().numpy()
        return reply

    async def __call__(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        packer = msgpack_numpy.Packer()
        log.info("client %s connected", ws.remote_address)
        try:
            await ws.send(packer.pack(self.metadata))
            async for message in ws:
                try:
                    reply = await loop.run_in_executor(self._infer, self.answer, message)
                except (BadRequest, UserError) as e:
                    await ws.send(f"bad request: {e}")
                    continue
                except Exception as e:
                    log.exception("request from %s failed", ws.remote_address)
                    await ws.send(f"server error: {type(e).__name__}: {e}")
                    continue
                await ws.send(packer.pack(reply))
        except websockets.ConnectionClosed as e:
            log.info("client %s closed: %s", ws.remote_address, e)


async def start(policy_fn: PolicyFn, metadata: dict, host: str = "127.0.0.1", port: int = 8000, *,
                token: str | None = None, max_message_mb: float = 16) -> Server:
    """A running server (port 0: any free port, `server.sockets[0].getsockname()[1]`)."""
    handler = _Handler(policy_fn, metadata, token)
    return await ws_serve(handler, host, port, compression=None, max_size=int(max_message_mb * 2**20),
                          process_request=handler.process_request)


def serve(policy_fn: PolicyFn, metadata: dict, host: str = "127.0.0.1", port: int = 8000, *,
          token: str | None = None, max_message_mb: float = 16) -> None:
    """Serve until interrupted."""
    async def forever():
        server = await start(policy_fn, metadata, host, port, token=token, max_message_mb=max_message_mb)
        await server.serve_forever()

    try:
        asyncio.run(forever())
    except OSError as e:
        raise UserError(f"cannot serve on {host}:{port}: {e.strerror or e}") from e


# ---- a LeRobot policy as a policy_fn -----------------------------------------------------------
def _features(cfg) -> tuple[dict[str, tuple[int, ...]], dict[str, int], int]:
    """The policy's camera shapes (C, H, W), its flat state parts in the order a client's state is cut
    ({observation.state: n, observation.environment_state: m}) and its action size; UserError for what we
    cannot feed."""
    images, parts = {}, {}
    for key, ft in (cfg.input_features or {}).items():
        kind, shape = ft.type.name, tuple(int(n) for n in ft.shape)
        if kind == "VISUAL" and key.startswith(IMAGE_PREFIX) and len(shape) == 3:
            images[key] = shape
        elif (kind, key) in (("STATE", STATE), ("ENV", ENV)) and len(shape) == 1:
            parts[key] = shape[0]
        else:
            raise UserError(f"the policy reads input feature {key!r} ({kind}, shape {list(shape)}); resvla eval "
                            f"sends only camera images ({IMAGE_PREFIX}<camera>, C×H×W) and a flat {STATE} "
                            f"(cut into {STATE} + {ENV} for a policy that reads both)")
    action = (cfg.output_features or {}).get("action")
    if action is None or len(action.shape) != 1:
        raise UserError(f"the policy's action must be one flat vector, got {action}")
    return images, {k: parts[k] for k in (STATE, ENV) if k in parts}, int(action.shape[0])


def history_length(cfg, repeat_obs: bool) -> int | None:
    """How many observations the policy reads (None: no time axis, as ACT); UserError if it needs a past."""
    deltas = getattr(cfg, "observation_delta_indices", None)
    if deltas is None:
        return None
    if len(deltas) > 1 and not repeat_obs:
        raise UserError(f"the {cfg.type} policy reads {len(deltas)} past observations (n_obs_steps); a client sends "
                        "only the current one. --repeat-obs serves it with that one repeated (as at an episode's "
                        "first step), marked in its policy id")
    return len(deltas)


class LeRobotChunks:
    """A LeRobot policy + its processors as a `policy_fn(rows, generator) -> (B, T, D)`.

    What it calls on `policy`: `.config` (`type`, `input_features`, `output_features`, `n_action_steps`,
    `observation_delta_indices`, ACT's `temporal_ensemble_coeff`), `.eval()`, `.reset()` and
    `.predict_action_chunk(batch)`; `preprocessor(batch) -> batch` and `postprocessor(actions) -> actions`
    are LeRobot's processor pipelines."""

    def __init__(self, policy, preprocessor, postprocessor, *, repeat_obs: bool = False):
        cfg = policy.config
        if getattr(cfg, "temporal_ensemble_coeff", None) is not None:
            raise UserError("ACT with temporal ensembling re-plans every step and averages chunks, which needs "
                            "per-episode state on the server; set temporal_ensemble_coeff to null")
        self.images, self.state_parts, self.action_dim = _features(cfg)
        self.state_dim = sum(self.state_parts.values())
        if not self.images and not self.state_dim:
            raise UserError("the policy reads neither a camera nor a state")
        self.history = history_length(cfg, repeat_obs)
        # Whether the observation is really repeated: --repeat-obs changes nothing for a policy that reads one
        # (ACT), whose results then still pair with a faithful evaluation's.
        self.repeats = bool(self.history and self.history > 1)
        self.n_steps = int(cfg.n_action_steps)
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        policy.eval()
        policy.reset()  # empty queues: predict_action_chunk reads the batch given, not a cached history

    def metadata(self, policy_id: str, version: str, nfe: int) -> dict:
        sizes = {shape[1:] for shape in self.images.values()}
        if len(sizes) > 1:
            raise UserError(f"the policy's cameras differ in size ({sorted(sizes)}); resvla eval renders one size")
        return {
            "server": SERVER, "version": version, "policy_id": policy_id,
            "variant": f"lerobot-{self.policy.config.type}", "image_keys": list(self.images),
            "client_image_keys": list(self.images), "image_size": list(next(iter(sizes), (0, 0))),
            "state_dim": self.state_dim, "action_dim": self.action_dim,
            "chunk_size": self.n_steps, "n_action_steps": self.n_steps, "nfe": nfe, "keymap": dict(KEYMAP),
        }

    def batch(self, rows: list[dict]) -> dict:
        """Client rows → LeRobot's observation batch, as lerobot-eval's preprocess_observation builds it."""
        batch: dict = {}
        for key, shape in self.images.items():
            batch[key] = torch.stack([_image(row.get(key), key, shape) for row in rows])
        if self.state_dim:  # the client's flat state, cut as split_state.py cut the dataset's
            flat = torch.stack([_state(row.get(STATE), self.state_dim) for row in rows])
            batch.update(zip(self.state_parts, flat.split(list(self.state_parts.values()), dim=1), strict=True))
        tasks = [row.get(TASK, "") for row in rows]
        tasks = [t.decode("utf-8", "replace") if isinstance(t, bytes) else t for t in tasks]
        if not all(isinstance(t, str) for t in tasks):
            raise BadRequest(f"{TASK!r} must be a string")
        batch[TASK] = tasks
        return batch

    def __call__(self, rows: list[dict], generator: torch.Generator | None = None) -> np.ndarray:
        batch = self.preprocessor(self.batch(rows))
        if self.history is not None:  # (B, ...) → (B, n_obs_steps, ...), the current observation repeated
            for key in (*self.images, *self.state_parts):
                batch[key] = batch[key].unsqueeze(1).expand(-1, self.history, *batch[key].shape[1:])
        if generator is not None:
            torch.manual_seed(int(torch.randint(0, 2**63 - 1, (1,), generator=generator)))
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(batch)[:, : self.n_steps]
            chunk = self.postprocessor(chunk)
        return chunk.detach().to("cpu", torch.float32).numpy()


def _image(value, key: str, shape: tuple[int, ...]) -> torch.Tensor:
    """uint8 H×W×C / C×H×W, or float in [0, 1] → float32 C×H×W in [0, 1] (LeRobot does not resize)."""
    c, h, w = shape
    if not isinstance(value, np.ndarray):
        raise BadRequest(f"image {key!r} is missing or not an array")
    if value.shape == (h, w, c):
        value = value.transpose(2, 0, 1)
    elif value.shape != (c, h, w):
        raise BadRequest(f"image {key!r} has shape {value.shape}; the policy reads {h}×{w}×{c}")
    if value.dtype == np.uint8:
        return torch.from_numpy(np.ascontiguousarray(value)).float().div_(255.0)
    if value.dtype.kind != "f":
        raise BadRequest(f"image {key!r} must be uint8 or float, got {value.dtype}")
    t = torch.from_numpy(np.array(value, dtype=np.float32))
    if not torch.isfinite(t).all() or t.min() < 0 or t.max() > 1:
        raise BadRequest(f"float image {key!r} must lie in [0, 1]")
    return t


def _state(value, dim: int) -> torch.Tensor:
    arr = np.asarray(value) if isinstance(value, (np.ndarray, list, tuple)) else None
    if arr is None or arr.dtype.kind not in "biuf" or arr.size != dim:
        raise BadRequest(f"{STATE} must be {dim} numbers, got {getattr(arr, 'shape', type(value).__name__)}")
    t = torch.from_numpy(arr.astype(np.float32).reshape(-1))
    if not torch.isfinite(t).all():
        raise BadRequest(f"{STATE} has non-finite values")
    return t


# ---- loading a checkpoint, as lerobot-eval does ----------------------------------------------------
def checkpoint_id(path: Path, repeat_obs: bool = False) -> str:
    """`<name>@<12 hex>`, as resvla eval records policies: the digest covers the weights, config.json and
    the processors' files (in 0.6.1 the normalisation statistics live in the processors, not the weights)."""
    h = hashlib.sha256()
    for f in sorted(p for p in path.iterdir() if p.suffix in (".json", ".safetensors") and p.name != "train_config.json"):
        h.update(f.name.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    name = path.parent.name if path.name == "pretrained_model" else path.name  # checkpoints/000500/pretrained_model
    return f"lerobot:{name}@{h.hexdigest()[:12]}" + ("+repeat-obs" if repeat_obs else "")


def sampling_steps(cfg) -> int:
    """Denoising steps per chunk, recorded as resvla's `nfe`: Diffusion's num_inference_steps (default: its
    training steps), a flow policy's num_steps, else 1 (one forward pass, as ACT)."""
    for name in ("num_inference_steps", "num_train_timesteps", "num_steps"):
        value = getattr(cfg, name, None)
        if value:
            return int(value)
    return 1


def load(path: str | Path, device: str | None = None, *, repeat_obs: bool = False) -> tuple[LeRobotChunks, dict]:
    """A LeRobot checkpoint directory (config.json, model.safetensors, policy_{pre,post}processor*.json) →
    (policy_fn, metadata). As lerobot-eval 0.6.1: the config from the directory, `<PolicyClass>.from_pretrained`
    on it, `make_pre_post_processors(cfg, pretrained_path=…)` with the device override."""
    import lerobot
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(path)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise UserError(f"--policy {path}: not a LeRobot checkpoint (config.json + model.safetensors); a training "
                        "run keeps it in checkpoints/<step>/pretrained_model")
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    if device is not None:
        cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    overrides = {"device_processor": {"device": str(cfg.device)}}
    preprocessor, postprocessor = make_pre_post_processors(cfg, pretrained_path=str(path),
                                                           preprocessor_overrides=overrides)
    chunks = LeRobotChunks(policy, preprocessor, postprocessor, repeat_obs=repeat_obs)
    meta = chunks.metadata(checkpoint_id(path, chunks.repeats), f"lerobot {lerobot.__version__}", sampling_steps(cfg))
    return chunks, meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m resvla.peers.lerobot_server", description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="LeRobot checkpoint directory (…/pretrained_model)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000, openpi's)")
    parser.add_argument("--token", default=os.environ.get("RESVLA_TOKEN"),
                        help="shared secret clients send as `Authorization: Api-Key T` (default $RESVLA_TOKEN)")
    parser.add_argument("--device", default=None, help="torch device (default: the checkpoint's, or what exists)")
    parser.add_argument("--repeat-obs", action="store_true",
                        help="serve a policy that reads n_obs_steps > 1 observations with the current one repeated")
    parser.add_argument("--max-message-mb", type=float, default=16, help="largest frame accepted (default 16 MiB)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        if not 0 <= args.port <= 65535:
            raise UserError(f"--port must be in [0, 65535], got {args.port}")
        policy_fn, meta = load(args.policy, args.device, repeat_obs=args.repeat_obs)
        print(f"lerobot_server: {meta['variant']} {meta['policy_id']} (chunk {meta['chunk_size']}, images "
              f"{meta['image_keys']} {meta['image_size']}, state {meta['state_dim']}, action {meta['action_dim']}) "
              f"on ws://{args.host}:{args.port}", flush=True)
        serve(policy_fn, meta, args.host, args.port, token=args.token, max_message_mb=args.max_message_mb)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
