"""`resvla serve`: a policy server speaking openpi's websocket protocol.

The protocol is openpi's (`openpi_client.WebsocketClientPolicy` works unchanged):
on connect the server sends a metadata map; then every binary frame from the
client is one msgpack-numpy observation map, answered by one action map
`{"actions": (T, D) float32 raw, "policy_timing": {...},
"server_timing": {"infer_ms", "prev_total_ms"}}`. A text frame from the server
means an error (the client raises it). `GET /healthz` answers 200 "OK".
The client's `reset()` sends nothing, so the server keeps no per-client state:
each request returns a whole chunk, and the client executes as much as it likes.

Where we differ from openpi's server, on purpose:
  * a bad request (not msgpack, object arrays, wrong keys or shapes) gets a
    text-frame error and the connection stays open; openpi closes it;
  * binds 127.0.0.1 unless told otherwise; optional shared token, checked
    against the `Authorization: Api-Key <token>` header the client sends;
  * a maximum message size (a larger frame closes that connection, code 1009);
  * concurrent requests are micro-batched into one `policy.sample` call;
  * an optional integer `seed` in the observation makes sampling deterministic:
    a seeded request is sampled alone with `torch.Generator().manual_seed(seed)`,
    so it returns what `policy.sample(batch_of_one, generator=...)` returns
    in-process. An optional `rng_state` (uint8, a torch CPU generator's state)
    does the same with an arbitrary generator; the reply carries the advanced
    state back as `rng_state`;
  * `{"__batch__": [obs, ...], "rng_state": ...}` asks for several observations
    in one `policy.sample` call; the reply's arrays gain a leading batch axis.
    With these two, resvla/serve/remote.py reproduces in-process evaluation exactly.

This module is the websocket side (handshake, limits, replies, the CLI); a request is decoded
and checked in resvla/serve/requests.py and micro-batched in resvla/serve/batcher.py.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import http
import ipaddress
import logging
import os
import threading
import time
from dataclasses import dataclass

import torch
import websockets
from websockets.asyncio.server import Server, ServerConnection, serve

import resvla
from resvla.common.digest import weights_id
from resvla.errors import UserError
from resvla.policy import COMPILE_BACKENDS
from resvla.policy.hub import local_path
from resvla.policy.policy import WEIGHTS_FILE, Policy
from resvla.serve import msgpack_numpy
from resvla.serve.batcher import Batcher
from resvla.serve.keymaps import BadRequest, KeyMap, builtin_names, load_keymap
from resvla.serve.requests import RNG_STATE, decode, prepare

log = logging.getLogger("resvla.serve.server")

MAX_QUEUE = 2  # frames buffered per connection beyond the one being served


# ---- the server ------------------------------------------------------------------------
def metadata(policy, keymap: KeyMap, nfe: int | None, policy_id: str | None = None) -> dict:
    """What a client learns on connect (openpi sends the policy's metadata dict here)."""
    cfg = policy.config
    return {
        "server": "resvla",
        "version": resvla.__version__,
        "policy_id": policy_id or "unnamed",  # `resvla eval` records it; changes with the weights
        "variant": cfg.variant,
        "image_keys": list(cfg.image_keys),
        "client_image_keys": keymap.client_image_keys(cfg.image_keys),
        "image_size": list(cfg.image_size),
        "state_dim": cfg.state_dim,
        "action_dim": cfg.action_dim,
        "chunk_size": cfg.chunk_size,
        "n_action_steps": cfg.n_action_steps,
        "nfe": cfg.nfe if nfe is None else nfe,
        "keymap": keymap.to_json(),
    }


def default_per_address(max_clients: int) -> int:
    """Three quarters of the places: one host (a simulator farm: 32 clients on one machine) fits with room to
    spare, and can still never take the last quarter from the others (the limit was 16: half of them got 503)."""
    return max(1, (3 * int(max_clients)) // 4)


@dataclass
class _Client:
    address: str
    last_active: float  # monotonic time of the last message or reply
    busy: bool = False  # a request of this client is being answered
    evicted: bool = False  # closed to make room; no longer counted


class PolicyServer:
    """Limits (what a hostile or careless client can hold):
      * `max_clients` connections in all, `max_per_address` from one IP address (default: ¾ of max_clients,
    `default_per_address`);
      * a connection that sent nothing for `idle_timeout_s` is closed (0: never), and when the server
        (or that address) is full, a newcomer takes the place of the longest-idle connection idle for at
        least `evict_idle_s`; only when none is, it is refused (HTTP 503 with the reason and Retry-After);
      * the opening handshake must finish within `handshake_timeout_s`;
      * at most `max_pending` observations wait for inference; beyond that a request is answered
        "server busy" (a text frame, the connection stays open)."""

    def __init__(self, policy, keymap: KeyMap | None = None, *, token: str | None = None,
                 max_message_mb: float = 16, nfe: int | None = None, max_batch: int = 16,
                 window_ms: float = 2.0, max_clients: int = 64, policy_id: str | None = None,
                 max_per_address: int | None = None, idle_timeout_s: float = 600.0, handshake_timeout_s: float = 10.0,
                 evict_idle_s: float = 5.0, max_pending: int = 1024):
        self.policy = policy.eval() if hasattr(policy, "eval") else policy
        self.keymap = keymap or load_keymap("metaworld")
        self.token, self.max_clients = token, max_clients
        self.max_size = int(max_message_mb * 2**20)
        self.metadata = metadata(policy, self.keymap, nfe, policy_id)  # also checks the key map fits the policy
        self.nfe, self.max_batch, self.window_ms = nfe, max_batch, window_ms
        self.batcher: Batcher | None = None
        if max_per_address is None:
            max_per_address = default_per_address(max_clients)
        for name, value in (("max_clients", max_clients), ("max_per_address", max_per_address),
                            ("max_pending", max_pending)):
            if int(value) < 1:
                raise UserError(f"{name} must be ≥ 1, got {value}")
        for name, value in (("idle_timeout_s", idle_timeout_s), ("handshake_timeout_s", handshake_timeout_s),
                            ("evict_idle_s", evict_idle_s)):
            if not value >= 0:
                raise UserError(f"{name} must be ≥ 0, got {value}")
        self.max_per_address, self.max_pending = int(max_per_address), int(max_pending)
        self.idle_timeout = float(idle_timeout_s) or None
        self.handshake_timeout = float(handshake_timeout_s) or None
        self.evict_idle = float(evict_idle_s)
        self._clients: dict[ServerConnection, _Client] = {}
        self._pending = 0  # observations submitted and not yet answered
        self.refused: dict[str, int] = {}  # reason → count (tests, logs)

    @property
    def clients(self) -> int:
        return sum(not c.evicted for c in self._clients.values())

    def _count(self, address: str | None = None) -> int:
        return sum(not c.evicted and (address is None or c.address == address) for c in self._clients.values())

    def _make_room(self, address: str | None) -> bool:
        """Close the longest-idle connection (of `address`, or any) idle ≥ evict_idle_s; False if none is."""
        now = time.monotonic()
        idle = [(c.last_active, ws) for ws, c in self._clients.items()
                if not c.evicted and not c.busy and (address is None or c.address == address)
                and now - c.last_active >= self.evict_idle]
        if not idle:
            return False
        _, victim = min(idle, key=lambda item: item[0])
        info = self._clients[victim]
        info.evicted = True
        log.info("evicting %s (idle %.0f s) to make room", victim.remote_address, now - info.last_active)
        asyncio.ensure_future(victim.close(1013, f"evicted: the server is full and this connection was idle "
                                                 f"{now - info.last_active:.0f} s; reconnect"))
        return True

    def _room_for(self, address: str) -> tuple[str, str] | None:
        """None if a new connection from `address` fits (making room if needed), else (kind, why not)."""
        if self._count(address) >= self.max_per_address and not self._make_room(address):
            return "per-address", (f"too many connections from {address} ({self.max_per_address}, none idle for "
                                   f"{self.evict_idle:g} s); close one or retry later")
        if self._count() >= self.max_clients and not self._make_room(None):
            return "full", (f"server full: {self.max_clients} clients connected, none idle for "
                            f"{self.evict_idle:g} s; retry later")
        return None

    def _refuse(self, connection: ServerConnection, status: http.HTTPStatus, kind: str, reason: str):
        self.refused[kind] = self.refused.get(kind, 0) + 1
        log.warning("refused %s: %s", connection.remote_address, reason)
        response = connection.respond(status, reason + "\n")
        if status == http.HTTPStatus.SERVICE_UNAVAILABLE:
            response.headers["Retry-After"] = str(max(1, round(self.evict_idle)))
        return response

    def _process_request(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.token is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.token}".encode()):
                log.warning("rejected %s: missing or wrong api key", connection.remote_address)
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong api key\n")
        refusal = self._room_for(_address(connection))
        if refusal is not None:
            return self._refuse(connection, http.HTTPStatus.SERVICE_UNAVAILABLE, *refusal)
        return None

    async def _recv(self, ws: ServerConnection, info: _Client):
        """The next message, or None when the client stayed silent for the idle timeout (then closed)."""
        if self.idle_timeout is None:
            return await ws.recv()
        try:
            return await asyncio.wait_for(ws.recv(), self.idle_timeout)  # cancelling recv() loses nothing
        except TimeoutError:
            log.info("closing %s: idle for %.0f s", ws.remote_address, self.idle_timeout)
            await ws.close(1001, f"idle for {self.idle_timeout:g} s")
            return None

    async def _handler(self, ws: ServerConnection) -> None:
        address = _address(ws)
        # Checked again now that the handshake is done: connections opened at the same moment all passed
        # _process_request before any of them was counted.
        over = self._count(address) >= self.max_per_address or self._count() >= self.max_clients
        info = self._clients[ws] = _Client(address, time.monotonic())
        if over:
            info.evicted = True
            self._clients.pop(ws, None)
            await ws.close(1013, "server full; retry later")
            return
        log.info("client %s connected", ws.remote_address)
        loop = asyncio.get_running_loop()
        packer = msgpack_numpy.Packer()  # openpi's wire format (tested against openpi-client)
        cfg = self.policy.config
        prev_total_ms = None
        try:
            await ws.send(packer.pack(self.metadata))
            info.last_active = time.monotonic()
            while (message := await self._recv(ws, info)) is not None:
                start = time.monotonic()
                info.busy, info.last_active = True, start
                try:
                    if self._pending >= self.max_pending:
                        await ws.send(f"server busy: {self._pending} observations are waiting for inference "
                                      f"(limit {self.max_pending}); retry later")
                        continue
                    # Decoding and resizing run off the event loop, like inference.
                    request = await loop.run_in_executor(None, lambda m=message: prepare(decode(m), self.keymap, cfg))
                    self._pending += len(request.rows)
                    try:
                        result = await self.batcher.submit(request)
                    finally:
                        self._pending -= len(request.rows)
                except (BadRequest, UserError) as e:
                    await ws.send(f"bad request: {e}")
                    continue
                except Exception as e:
                    log.exception("request from %s failed", ws.remote_address)
                    await ws.send(f"server error: {type(e).__name__}: {e}")
                    continue
                finally:
                    info.busy, info.last_active = False, time.monotonic()
                # Only actions and timings, as openpi's output transforms leave it: its
                # ActionChunkBroker slices every array in the reply along the chunk axis.
                reply = {
                    "actions": result.actions[0] if request.single else result.actions,
                    "policy_timing": result.policy_timing,
                    "server_timing": {"infer_ms": (time.monotonic() - start) * 1000},
                }
                if prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                if result.rng_state is not None:
                    reply[RNG_STATE] = result.rng_state
                await ws.send(packer.pack(reply))
                prev_total_ms = (time.monotonic() - start) * 1000
        except websockets.ConnectionClosed as e:
            log.info("client %s closed: %s", ws.remote_address, e)
        finally:
            self._clients.pop(ws, None)

    async def start(self, host: str = "127.0.0.1", port: int = 8000) -> Server:
        self.batcher = Batcher(self.policy, self.nfe, self.max_batch, self.window_ms)
        # max_queue: frames buffered per connection beyond the one being served. Memory is
        # bounded by about max_clients × (MAX_QUEUE + 1) × max_size.
        return await serve(
            self._handler, host, port, compression=None, max_size=self.max_size, max_queue=MAX_QUEUE,
            process_request=self._process_request, open_timeout=self.handshake_timeout,
        )

    async def serve_forever(self, host: str = "127.0.0.1", port: int = 8000) -> None:
        server = await self.start(host, port)
        try:
            await server.serve_forever()
        finally:
            self.batcher.close()


class ServerThread:
    """A PolicyServer on its own event loop in a background thread (tests, benchmarks):
    `with ServerThread(server) as s: WebsocketClientPolicy(s.url)`."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self.port = server, host, port
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="resvla-serve", daemon=True)
        self._ws_server: Server | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._ws_server = self._loop.run_until_complete(self.server.start(self.host, self.port))
            self.port = self._ws_server.sockets[0].getsockname()[1]
        except BaseException as e:
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            self._loop.run_until_complete(self._ws_server.wait_closed())
        finally:
            self.server.batcher.close()
            self._loop.run_until_complete(asyncio.sleep(0))  # let the cancelled worker finish
            self._loop.close()

    def __enter__(self) -> ServerThread:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._ws_server is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._ws_server.close)
        self._thread.join(10)


# ---- CLI --------------------------------------------------------------------------------
def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True,
                        help="checkpoint directory (config.json + model.safetensors), or a hub id org/name")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 exposes it)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000, openpi's)")
    parser.add_argument("--token", default=os.environ.get("RESVLA_TOKEN"),
                        help="shared secret; clients pass it as openpi_client api_key (Authorization: Api-Key ...); "
                        "default $RESVLA_TOKEN, which keeps it out of the process list")
    parser.add_argument("--max-message-mb", type=float, default=16,
                        help="largest observation accepted, in MiB (default 16); larger ones close the connection")
    parser.add_argument("--keymap", default="metaworld",
                        help=f"client observation names: {', '.join(builtin_names())} or a JSON file "
                        "(default metaworld: resvla's own names)")
    parser.add_argument("--nfe", type=int, default=None, help="Euler steps per chunk (default: the checkpoint's)")
    parser.add_argument("--max-batch", type=int, default=16,
                        help="most concurrent requests sampled together (1: no batching; default 16)")
    parser.add_argument("--batch-window-ms", type=float, default=2.0,
                        help="how long the first request waits for others to batch with (default 2 ms)")
    parser.add_argument("--max-clients", type=int, default=64, help="concurrent connections accepted (default 64)")
    parser.add_argument("--max-per-address", type=int, default=None,
                        help="concurrent connections from one IP address (default: 3/4 of --max-clients, 48 "
                             "of 64: a simulator farm on one machine fits, and no one address takes every place)")
    parser.add_argument("--idle-timeout", type=float, default=600.0, metavar="S",
                        help="close a connection silent for S seconds (default 600; 0: never). When the server is "
                        "full, a connection idle ≥ --evict-idle is closed to admit a new one")
    parser.add_argument("--evict-idle", type=float, default=5.0, metavar="S",
                        help="when full, a connection idle this long gives its place to a new one (default 5)")
    parser.add_argument("--handshake-timeout", type=float, default=10.0, metavar="S",
                        help="time a client has to complete the websocket handshake (default 10)")
    parser.add_argument("--device", default="cpu", help="torch device for the policy (default cpu)")
    parser.add_argument("--allow-backbone", action="store_true",
                        help="let the checkpoint load the backbone model its config.json names (a Qwen-VL "
                             "directory or hub id); off by default, as a downloaded checkpoint is not trusted")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--compile", nargs="?", const="trace", default=None, choices=COMPILE_BACKENDS,
                        help="run the flow expert's integration and the anchor as compiled graphs, one per batch "
                             "size and shape (Policy.compile_inference, docs/speed.md): trace (torch.jit, the "
                             "default of --compile; ≈0.1–1 s a shape) or inductor (AOTInductor, C++: ≈2× faster "
                             "at batch 1, ≈10–40 s a shape, built at a shape's first request); the eager path, "
                             "with a warning, where they cannot be built. Off by default")


def _address(connection: ServerConnection) -> str:
    peer = connection.remote_address
    return str(peer[0]) if isinstance(peer, tuple) and peer else str(peer)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def served_policy_id(name: str) -> str:
    """The id `resvla eval --policy` records for the same checkpoint (a run directory names its step, as
    there), so local and served results pair up and an evaluation begun locally resumes through the server."""
    return weights_id(local_path(name), WEIGHTS_FILE)  # a folder, or a hub id's cached snapshot


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.nfe is not None and args.nfe < 1:
        raise UserError(f"--nfe must be ≥ 1, got {args.nfe}")
    if args.max_message_mb <= 0:
        raise UserError("--max-message-mb must be positive")
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be in [0, 65535], got {args.port}")
    policy = Policy.from_pretrained(args.policy, map_location=args.device, allow_backbone=args.allow_backbone or None)
    if getattr(args, "compile", None):
        policy.compile_inference(backend=args.compile)
    server = PolicyServer(
        policy, load_keymap(args.keymap), token=args.token, max_message_mb=args.max_message_mb,
        nfe=args.nfe, max_batch=args.max_batch, window_ms=args.batch_window_ms, max_clients=args.max_clients,
        policy_id=served_policy_id(args.policy), max_per_address=args.max_per_address, idle_timeout_s=args.idle_timeout,
        evict_idle_s=args.evict_idle, handshake_timeout_s=args.handshake_timeout,
    )
    if not _is_loopback(args.host) and args.token is None:
        log.warning("serving on %s without --token: anyone who can reach this port can drive the policy", args.host)
    cfg = policy.config
    print(f"resvla serve: {cfg.variant} policy from {args.policy} on ws://{args.host}:{args.port} "
          f"(key map {server.keymap.name}: images {server.metadata['client_image_keys']}, "
          f"state {server.keymap.state}, prompt {server.keymap.prompt!r}); health: "
          f"http://{args.host}:{args.port}/healthz", flush=True)
    try:
        asyncio.run(server.serve_forever(args.host, args.port))
    except OSError as e:
        raise UserError(f"cannot serve on {args.host}:{args.port}: {e.strerror or e}") from e
    return 0
