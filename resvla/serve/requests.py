"""One request of `resvla serve`, from the client's bytes to tensors the policy can stack.

Everything a client sends is checked here, before it reaches the batcher or the policy: a
malformed frame, a dangerous dtype, a wrong key, shape or seed becomes a `BadRequest` (answered
as a text frame by resvla/serve/server.py, which owns the protocol). Kept apart from the socket
code so decoding can be read, and tested, without a server.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack
import numpy as np
import torch

from resvla.common.images import resize_like_policy
from resvla.policy.batch import STATE, TASK
from resvla.serve import msgpack_numpy
from resvla.serve.keymaps import BadRequest, KeyMap

RNG_STATE = "rng_state"
BATCH = "__batch__"  # our extension: several observations in one message, sampled in one call
MAX_ROWS = 256


# ---- decoding ------------------------------------------------------------------------
def _decode_ndarray(obj: dict):
    """msgpack object hook: openpi's ndarray/np.generic encoding, restricted to plain numeric dtypes."""
    try:
        return msgpack_numpy.unpack_array(obj)
    except ValueError as e:
        raise BadRequest(str(e)) from None


def decode(message: bytes | str) -> dict:
    """One client frame → an observation map, or BadRequest."""
    if isinstance(message, str):
        raise BadRequest("expected a binary msgpack frame, got text")
    try:
        obs = msgpack.unpackb(message, object_hook=_decode_ndarray)
    except BadRequest:
        raise
    except Exception as e:  # msgpack raises several types for garbage input
        raise BadRequest(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(obs, dict):
        raise BadRequest(f"an observation must be a map, got {type(obs).__name__}")
    return obs


# ---- one observation → tensors ---------------------------------------------------------
def image_tensor(img, size: tuple[int, int], name: str) -> torch.Tensor:
    """uint8 (H,W,3)/(3,H,W) or float [0,1] in either layout → float32 (3, H, W) at `size`."""
    if not isinstance(img, np.ndarray) or img.ndim != 3:
        raise BadRequest(f"image {name!r} must be a 3-d array (H×W×3 or 3×H×W), got {_describe(img)}")
    if img.shape[-1] == 3:
        img = img.transpose(2, 0, 1)
    elif img.shape[0] != 3:
        raise BadRequest(f"image {name!r} must have 3 channels first or last, got shape {img.shape}")
    if min(img.shape[1:]) < 1:
        raise BadRequest(f"image {name!r} is empty: shape {img.shape}")
    # np.array copies: decoded arrays are read-only views of the message.
    if img.dtype == np.uint8:
        t = torch.from_numpy(np.array(img, order="C")).float().div_(255.0)
    elif img.dtype.kind == "f":
        t = torch.from_numpy(np.array(img, dtype=np.float32, order="C"))
        if not torch.isfinite(t).all():
            raise BadRequest(f"image {name!r} has non-finite values")
        if t.numel() and (t.min() < -0.01 or t.max() > 1.01):  # a 0–255 float image is a client bug
            raise BadRequest(f"float image {name!r} must lie in [0, 1] (send uint8 for 0–255 values)")
    else:
        raise BadRequest(f"image {name!r} must be uint8 or float, got {img.dtype}")
    if tuple(t.shape[-2:]) != tuple(size):
        # The same resize the policy applies itself, done here so requests of any size stack.
        t = resize_like_policy(t, size)
    return t


def _describe(x) -> str:
    return f"{x.dtype} array of shape {x.shape}" if isinstance(x, np.ndarray) else type(x).__name__


@dataclass
class Row:
    images: dict[str, torch.Tensor]  # policy camera key → (3, H, W)
    state: torch.Tensor  # (S,)
    task: str


@dataclass
class Request:
    rows: list[Row]
    single: bool  # an openpi request (one observation); False: our `__batch__` extension
    seed: int | None = None
    rng_state: torch.Tensor | None = None

    @property
    def batchable(self) -> bool:
        """Unseeded requests may share a `policy.sample` call with others."""
        return self.seed is None and self.rng_state is None


def prepare_row(obs: dict, keymap: KeyMap, cfg) -> tuple[Row, object]:
    """Rename (key map), check and convert one decoded observation; also returns its raw seed."""
    mapped = keymap.to_policy(obs, cfg.image_keys)
    images = {k: image_tensor(mapped[k], cfg.image_size, k) for k in cfg.image_keys}
    state = torch.zeros(0)
    if cfg.state_dim:
        parts = []
        for key, part in zip(keymap.state, mapped[STATE]):
            try:  # a ragged list ([[1, 2], [3]]) cannot be an array: the client's mistake, not ours
                arr = np.asarray(part) if isinstance(part, (np.ndarray, np.generic, list, tuple, int, float)) else None
            except (ValueError, TypeError):
                raise BadRequest(f"state {key!r} must be a numeric array, got a ragged {type(part).__name__}") from None
            if arr is None or arr.dtype.kind not in "biuf":
                raise BadRequest(f"state {key!r} must be a numeric array, got {_describe(part)}")
            parts.append(arr.astype(np.float32).reshape(-1))
        state = torch.from_numpy(np.concatenate(parts))
        if state.numel() != cfg.state_dim:
            raise BadRequest(f"state has {state.numel()} values ({keymap.state}); the policy expects {cfg.state_dim}")
        if not torch.isfinite(state).all():
            raise BadRequest("state has non-finite values")
    task = mapped[TASK]
    if isinstance(task, bytes):
        task = task.decode("utf-8", "replace")
    if not isinstance(task, str):
        raise BadRequest(f"prompt {keymap.prompt!r} must be a string, got {_describe(task)}")
    return Row(images, state, task), mapped["seed"]


def _check_seed(seed) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise BadRequest(f"seed must be an integer in [0, 2**63), got {seed!r}")
    return int(seed)


def _check_rng_state(raw) -> torch.Tensor | None:
    if raw is None:
        return None
    if not isinstance(raw, np.ndarray) or raw.dtype != np.uint8 or raw.ndim != 1:
        raise BadRequest(f"{RNG_STATE} must be a 1-d uint8 array (torch.Generator.get_state())")
    state = torch.from_numpy(raw.copy())
    try:
        torch.Generator().set_state(state)
    except RuntimeError as e:
        raise BadRequest(f"{RNG_STATE} is not a torch CPU generator state: {e}") from None
    return state


def prepare(obs: dict, keymap: KeyMap, cfg) -> Request:
    """A decoded message → a Request: one observation (openpi), or `{"__batch__": [obs, ...]}`."""
    if BATCH not in obs:
        row, seed = prepare_row(obs, keymap, cfg)
        return Request([row], True, _check_seed(seed), _check_rng_state(obs.get(RNG_STATE)))
    observations = obs[BATCH]
    if not isinstance(observations, list) or not 1 <= len(observations) <= MAX_ROWS:
        raise BadRequest(f"{BATCH} must be a list of 1 to {MAX_ROWS} observations")
    rows = []
    for i, o in enumerate(observations):
        try:
            rows.append(prepare_row(o, keymap, cfg)[0])
        except BadRequest as e:
            raise BadRequest(f"{BATCH}[{i}]: {e}") from None
    return Request(rows, False, _check_seed(obs.get(keymap.seed)), _check_rng_state(obs.get(RNG_STATE)))


def stack(rows: list[Row], cfg) -> dict:
    batch: dict = {k: torch.stack([r.images[k] for r in rows]) for k in cfg.image_keys}
    batch[STATE] = torch.stack([r.state for r in rows])
    batch[TASK] = [r.task for r in rows]
    return batch

