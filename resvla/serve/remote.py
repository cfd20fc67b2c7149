"""`RemotePolicy`: a policy served by `resvla serve`, used as if it were in-process.

    policy = RemotePolicy("ws://127.0.0.1:8000", token=None)
    actions = policy.sample(batch, generator=g)   # (B, T, D) raw, like Policy.sample

It speaks openpi's protocol itself (`WebsocketClient`: what `openpi_client.WebsocketClientPolicy`
does — `Authorization: Api-Key` header, no compression, metadata first, a text frame is an error —
without openpi-client, which pins numpy<2; tested against it). `policy.config`
carries what the server's metadata says (image keys, image size, state and
action sizes, chunk size, n_action_steps, nfe). `sample` sends the whole batch in
one message (the server's `__batch__` extension) together with the generator's
state and takes the advanced state back, so with the same generator it returns
exactly what the in-process policy returns: `resvla eval --server` gets the same
episodes as `resvla eval --policy`.

A peer that misbehaves is a UserError naming it, in one line: a reply that is not an action chunk of
the shape the metadata promised (B, chunk_size, action_dim) or holds non-finite numbers, a connection
that drops, and no answer within `timeout_s` (default $RESVLA_SERVER_TIMEOUT_S, else 300 s). `resvla eval`
then records nothing for the episode it was in, and a rerun resumes there.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import websockets
import websockets.sync.client

from resvla.config import from_dict
from resvla.errors import UserError
from resvla.policy.batch import STATE, TASK, take_rows
from resvla.policy.broker import ActionChunkBroker
from resvla.serve import msgpack_numpy
from resvla.serve.keymaps import KeyMap
from resvla.serve.requests import BATCH, RNG_STATE

# Servers that speak the __batch__ and rng_state extensions: `resvla serve` and resvla/peers/lerobot_server.py.
SERVERS = ("resvla", "resvla-lerobot")
TIMEOUT_ENV, DEFAULT_TIMEOUT_S = "RESVLA_SERVER_TIMEOUT_S", 300.0


def default_timeout() -> float:
    """Seconds to wait for one reply: $RESVLA_SERVER_TIMEOUT_S, else 300 (a large policy on a CPU)."""
    raw = os.environ.get(TIMEOUT_ENV)
    if raw is None:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise UserError(f"${TIMEOUT_ENV} must be a positive number of seconds, got {raw!r}")
    return value


class WebsocketClient:
    """openpi's websocket client protocol: `infer(obs) -> dict`, `get_server_metadata()`, `reset()`."""

    def __init__(self, url: str, api_key: str | None = None, timeout_s: float | None = None):
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.timeout = timeout_s  # per reply; None: wait for ever (openpi's client)
        self._ws = websockets.sync.client.connect(url, compression=None, max_size=None, additional_headers=headers)
        self._packer = msgpack_numpy.Packer()
        self._metadata = msgpack_numpy.unpackb(self._ws.recv(timeout=self.timeout))

    def get_server_metadata(self) -> dict:
        return self._metadata

    def infer(self, obs: dict) -> dict:
        self._ws.send(self._packer.pack(obs))
        reply = self._ws.recv(timeout=self.timeout)
        if isinstance(reply, str):  # the server's error, as a text frame
            raise RuntimeError(f"Error in inference server:\n{reply}")
        return msgpack_numpy.unpackb(reply)

    def reset(self) -> None:
        pass

    def close(self) -> None:
        self._ws.close()


@dataclass(frozen=True)
class RemoteConfig:
    """The part of a PolicyConfig a client needs, read from the server's metadata."""

    variant: str
    image_keys: tuple[str, ...]
    image_size: tuple[int, int]
    state_dim: int
    action_dim: int
    chunk_size: int
    n_action_steps: int
    nfe: int


class RemotePolicy:
    def __init__(self, url: str, token: str | None = None, timeout_s: float | None = None):
        if not url.startswith(("ws://", "wss://")):
            raise UserError(f"server address {url!r} must look like ws://HOST:PORT")
        self.timeout = default_timeout() if timeout_s is None else float(timeout_s)
        try:
            self.client = WebsocketClient(url, api_key=token, timeout_s=self.timeout)
        except TimeoutError as e:
            raise UserError(f"policy server at {url} sent no metadata within {self.timeout:g} s") from e
        except OSError as e:
            raise UserError(f"cannot reach a policy server at {url}: {e}") from e
        except Exception as e:  # websockets' handshake errors (e.g. 401 for a wrong token)
            raise UserError(f"policy server at {url} refused the connection: {e}") from e
        self.url = url
        meta = self.metadata = self.client.get_server_metadata()
        if not isinstance(meta, dict) or meta.get("server") not in SERVERS:
            raise UserError(f"{url} is not a resvla server (metadata {meta!r}); RemotePolicy needs one")
        self.config = RemoteConfig(
            variant=meta["variant"], image_keys=tuple(meta["image_keys"]), image_size=tuple(meta["image_size"]),
            state_dim=meta["state_dim"], action_dim=meta["action_dim"], chunk_size=meta["chunk_size"],
            n_action_steps=meta["n_action_steps"], nfe=meta["nfe"],
        )
        self.keymap = from_dict(KeyMap, meta["keymap"])
        self._broker = ActionChunkBroker(self.config.n_action_steps)

    def _client_obs(self, batch: dict, i: int) -> dict:
        row: dict = {}
        for key in self.config.image_keys:
            # from_env made floats u/255 of uint8 frames; ×255 and rounding gives the frames back exactly.
            img = batch[key][i].detach().cpu().float().mul(255).round().clamp(0, 255).to(torch.uint8)
            row[key] = img.permute(1, 2, 0).numpy()
        if STATE in batch:
            row[STATE] = batch[STATE][i].detach().cpu().float().numpy()
        row[TASK] = batch[TASK][i] if TASK in batch else ""
        return self.keymap.to_client(row, self.config.image_keys)

    def infer(self, message: dict) -> dict:
        try:
            reply = self.client.infer(message)
        except RuntimeError as e:  # the server's text-frame error
            raise UserError(f"policy server: {str(e).splitlines()[-1]}") from e
        except TimeoutError as e:
            raise UserError(f"policy server at {self.url} did not answer within {self.timeout:g} s "
                            f"(${TIMEOUT_ENV} sets the wait)") from e
        except websockets.ConnectionClosed as e:
            raise UserError(f"policy server at {self.url} closed the connection ({e})") from e
        except OSError as e:
            raise UserError(f"policy server at {self.url}: connection lost ({e})") from e
        except Exception as e:  # a reply that is not msgpack-numpy
            raise UserError(f"policy server at {self.url} sent an unreadable reply ({type(e).__name__}: {e})") from e
        if not isinstance(reply, dict):
            raise UserError(f"policy server at {self.url} replied with a {type(reply).__name__}, not a map")
        return reply

    def _actions(self, reply: dict, n: int) -> torch.Tensor:
        """The reply's (n, chunk_size, action_dim) chunk, or a UserError saying what came instead."""
        actions, want = reply.get("actions"), (n, self.config.chunk_size, self.config.action_dim)
        if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "iuf" or actions.shape != want:
            got = f"{actions.dtype} {actions.shape}" if isinstance(actions, np.ndarray) else type(actions).__name__
            raise UserError(f"policy server at {self.url} sent actions {got}; its metadata promised shape {want} "
                            "(batch, chunk_size, action_dim)")
        actions = torch.from_numpy(np.array(actions, dtype=np.float32))
        if not torch.isfinite(actions).all():
            raise UserError(f"policy server at {self.url} sent non-finite actions")
        return actions

    def sample(self, batch: dict, nfe: int | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, T, D) raw actions for a batch in resvla's layout (resvla/policy/batch.py)."""
        if nfe is not None and int(nfe) != self.config.nfe:
            raise UserError(f"the server samples with nfe={self.config.nfe}; restart it with --nfe {nfe}")
        n = len(batch[TASK])
        message: dict = {BATCH: [self._client_obs(batch, i) for i in range(n)]}
        if generator is not None:
            if generator.device.type != "cpu":
                raise UserError("RemotePolicy needs a CPU torch.Generator (noise is drawn on the CPU)")
            message[RNG_STATE] = generator.get_state().numpy()
        reply = self.infer(message)
        actions = self._actions(reply, n)
        if generator is not None:
            state = reply.get(RNG_STATE)
            if not isinstance(state, np.ndarray) or state.dtype != np.uint8:
                raise UserError(f"policy server at {self.url} did not send the generator's {RNG_STATE} back")
            try:
                generator.set_state(torch.from_numpy(np.array(state)))
            except RuntimeError as e:
                raise UserError(f"policy server at {self.url} sent a bad {RNG_STATE}: {e}") from e
        return actions

    def select_action(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, D): the next action; re-plans a row's chunk every `n_action_steps` calls (as
        Policy.select_action: one queue per row, every empty row planned in one batched call)."""
        n = len(batch[TASK])
        actions = self._broker.act_batch(n, lambda need: self.sample(take_rows(batch, need), generator=generator))
        return torch.stack(actions)

    def reset(self) -> None:
        self._broker.reset()
        self.client.reset()

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
