"""The server against the real openpi client over loopback sockets (our own `WebsocketClient` where
openpi-client is not installed: it pins numpy<2, so numpy 2 environments run without it)."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from resvla import cli
from resvla.policy.batch import from_env
from resvla.policy.config import make_config
from resvla.policy.policy import Policy
from resvla.serve import msgpack_numpy
from resvla.serve.keymaps import load_keymap
from resvla.serve.server import PolicyServer, ServerThread, configure

try:
    from openpi_client.action_chunk_broker import ActionChunkBroker
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    HAVE_OPENPI = True
except ImportError:  # openpi-client (the `client` extra) pins numpy<2
    from resvla.serve.remote import WebsocketClient as WebsocketClientPolicy

    ActionChunkBroker, HAVE_OPENPI = None, False
needs_openpi = pytest.mark.skipif(not HAVE_OPENPI, reason="openpi-client is not installed (pip install 'resvla[client]')")

CAM = "observation.images.corner2"
TIMEOUT = 20  # seconds any single client call may take before the test fails


def tiny_policy(variant: str = "resvla", seed: int = 0, cameras: tuple[str, ...] = (CAM,), state_dim: int = 4,
                action_dim: int = 4) -> Policy:
    torch.manual_seed(seed)
    cfg = make_config(
        variant, image_keys=cameras, image_size=(32, 32), hidden=32, heads=2, expert_depth=1, anchor_depth=1,
        anchor_queries=4, state_dim=state_dim, action_dim=action_dim,
        backbone={"width": 32, "tiny": {"conv_channels": [8, 16]}},
    )
    # Non-trivial statistics, so un-normalisation on the server is exercised.
    stats = {"observation.state": {"mean": np.linspace(-0.2, 0.3, state_dim).tolist(),
                                   "std": np.linspace(0.5, 2.0, state_dim).tolist()},
             "action": {"mean": np.linspace(-0.1, 0.5, action_dim).tolist(),
                        "std": np.linspace(0.3, 0.8, action_dim).tolist()}}
    return Policy(cfg, stats).eval()


def observation(rng: np.random.Generator, size: int = 32, task: str = "reach the goal") -> dict:
    return {CAM: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation.state": rng.standard_normal(4).astype(np.float32), "task": task}


def in_process(policy: Policy, obs: dict, seed: int) -> np.ndarray:
    return policy.sample(from_env(obs), generator=torch.Generator().manual_seed(seed))[0].numpy()


@pytest.fixture(scope="module")
def policy():
    torch.set_num_threads(1)
    return tiny_policy()


@pytest.fixture(scope="module")
def server(policy):
    with ServerThread(PolicyServer(policy, max_message_mb=1)) as s:
        yield s


def test_actions_equal_in_process_sample_for_a_seed(server, policy):
    client = WebsocketClientPolicy(server.url)
    meta = client.get_server_metadata()
    assert meta["image_keys"] == [CAM] and meta["chunk_size"] == 16 and meta["action_dim"] == 4
    assert meta["n_action_steps"] == policy.config.n_action_steps and meta["nfe"] == policy.config.nfe
    obs = observation(np.random.default_rng(0))
    first = client.infer({**obs, "seed": 7})
    assert first["actions"].shape == (16, 4) and first["actions"].dtype == np.float32
    np.testing.assert_array_equal(first["actions"], in_process(policy, obs, 7))
    assert set(first) == {"actions", "policy_timing", "server_timing"}
    assert first["policy_timing"]["infer_ms"] > 0 and first["server_timing"]["infer_ms"] > 0
    # reset() is a no-op in openpi's client; the server keeps no per-client state, so the same
    # seeded request gives the same chunk again, and another seed another chunk.
    client.reset()
    again = client.infer({**obs, "seed": 7})
    np.testing.assert_array_equal(again["actions"], first["actions"])
    assert "prev_total_ms" in again["server_timing"]
    assert not np.allclose(client.infer({**obs, "seed": 8})["actions"], first["actions"])


@needs_openpi
def test_openpi_action_chunk_broker_steps_through_a_chunk(server, policy):
    """openpi's ActionChunkBroker slices every array of a reply along the chunk axis."""
    obs = observation(np.random.default_rng(9))
    broker = ActionChunkBroker(WebsocketClientPolicy(server.url), action_horizon=policy.config.n_action_steps)
    want = in_process(policy, {**obs}, 4)
    for step in range(policy.config.n_action_steps):
        np.testing.assert_array_equal(broker.infer({**obs, "seed": 4})["actions"], want[step])


def test_health_check_over_plain_http(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=TIMEOUT) as r:
        assert r.status == 200 and r.read() == b"OK\n"


@pytest.mark.parametrize("style", ["libero", "aloha"])
def test_other_clients_key_maps_and_image_layouts(policy, style):
    """A LIBERO-style client (flat slash keys, larger float HWC images) and an ALOHA-style one
    (nested images, uint8 CHW) get what the in-process policy gives for the same content."""
    rng = np.random.default_rng(1)
    obs = observation(rng, size=64)  # the server resizes 64 → 32 as the policy would
    img, state = obs[CAM], obs["observation.state"]
    if style == "libero":
        sent = {"observation/image": img.astype(np.float32) / 255, "observation/wrist_image": img[::-1].copy(),
                "observation/state": state, "prompt": obs["task"], "seed": 3}
    else:
        sent = {"images": {"cam_high": img.transpose(2, 0, 1).copy()}, "state": state, "prompt": obs["task"],
                "seed": 3}
    with ServerThread(PolicyServer(policy, load_keymap(style))) as s:
        client = WebsocketClientPolicy(s.url)
        assert client.get_server_metadata()["client_image_keys"] == (
            ["observation/image"] if style == "libero" else ["images/cam_high"])
        got = client.infer(sent)["actions"]
    np.testing.assert_allclose(got, in_process(policy, obs, 3), rtol=0, atol=1e-6)


def _craft(obj) -> bytes:
    return msgpack_numpy.packb(obj)  # hand-made array encodings pass through as plain maps


def test_malformed_requests_are_answered_and_the_connection_survives(server, policy):
    client = WebsocketClientPolicy(server.url)
    good = observation(np.random.default_rng(2))
    object_array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    short_array = {b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [4]}
    bad_frames = {
        "not msgpack": b"\xc1\xc1 definitely not msgpack",
        "truncated": msgpack_numpy.packb(good)[:-10],
        "not a map": _craft([1, 2, 3]),
        "object array": _craft({**{k: v for k, v in good.items() if k != CAM}, CAM: object_array}),
        "short buffer": _craft({"observation.state": short_array}),
    }
    for name, frame in bad_frames.items():
        client._ws.send(frame)
        reply = client._ws.recv(timeout=TIMEOUT)
        assert isinstance(reply, str) and reply.startswith("bad request"), name
    client._ws.send("a text frame")
    assert client._ws.recv(timeout=TIMEOUT).startswith("bad request")
    bad_obs = {
        "missing image": {k: v for k, v in good.items() if k != CAM},
        "missing prompt": {k: v for k, v in good.items() if k != "task"},
        "2-d image": {**good, CAM: good[CAM][..., 0]},
        "4 channels": {**good, CAM: np.zeros((32, 32, 4), np.uint8)},
        "int16 image": {**good, CAM: good[CAM].astype(np.int16)},
        "nan image": {**good, CAM: np.full((3, 32, 32), np.nan, np.float32)},
        "0-255 float image": {**good, CAM: good[CAM].astype(np.float32)},
        "empty image": {**good, CAM: np.zeros((0, 0, 3), np.uint8)},
        "state size": {**good, "observation.state": np.zeros(5, np.float32)},
        "string state": {**good, "observation.state": "up"},
        "bad seed": {**good, "seed": -1},
        "bad rng state": {**good, "rng_state": np.zeros(7, np.uint8)},
        "empty batch": {"__batch__": []},
    }
    for name, obs in bad_obs.items():
        with pytest.raises(RuntimeError, match="bad request"):
            client.infer(obs)
            pytest.fail(f"{name}: accepted")
    # Same connection, then a fresh one: both still served correctly.
    np.testing.assert_array_equal(client.infer({**good, "seed": 1})["actions"], in_process(policy, good, 1))
    assert WebsocketClientPolicy(server.url).infer(good)["actions"].shape == (16, 4)


def test_oversized_message_closes_only_that_connection(server):
    client = WebsocketClientPolicy(server.url)
    huge = {**observation(np.random.default_rng(3)), "padding": np.zeros(2 * 2**20, np.uint8)}  # 2 MiB > 1
    with pytest.raises(ConnectionClosed) as info:
        client.infer(huge)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1009  # "message too big"
    assert WebsocketClientPolicy(server.url).infer(observation(np.random.default_rng(4)))["actions"].shape == (16, 4)


def test_token_is_required_when_set(policy):
    with ServerThread(PolicyServer(policy, token="s3cret")) as s:
        for wrong in (None, "guess"):
            with pytest.raises(InvalidStatus) as info:
                WebsocketClientPolicy(s.url, api_key=wrong)
            assert info.value.response.status_code == 401
        with urllib.request.urlopen(f"http://127.0.0.1:{s.port}/healthz", timeout=TIMEOUT) as r:
            assert r.status == 200
        client = WebsocketClientPolicy(s.url, api_key="s3cret")
        assert client.infer(observation(np.random.default_rng(5)))["actions"].shape == (16, 4)


def test_sixteen_concurrent_clients_are_batched_and_get_their_own_actions():
    """Regression is deterministic, so each client's batched answer must equal the
    in-process answer for its own observation: rows are not mixed up."""
    policy = tiny_policy("regression")
    rng = np.random.default_rng(6)
    observations = [observation(rng, task=f"task {i}") for i in range(16)]
    expected = [policy.sample(from_env(o))[0].numpy() for o in observations]
    requests_each, errors = 6, []
    deadline = time.monotonic() + 60

    with ServerThread(PolicyServer(policy, max_batch=16, window_ms=5)) as s:
        clients = [WebsocketClientPolicy(s.url) for _ in range(16)]
        barrier = threading.Barrier(16, timeout=TIMEOUT)

        def drive(i):
            try:
                barrier.wait()
                for _ in range(requests_each):
                    if time.monotonic() > deadline:
                        raise TimeoutError("load test ran past its deadline")
                    got = clients[i].infer(observations[i])["actions"]
                    np.testing.assert_allclose(got, expected[i], rtol=0, atol=1e-5)
            except Exception as e:  # reported below, in the test's thread
                errors.append(f"client {i}: {e!r}")

        threads = [threading.Thread(target=drive, args=(i,), daemon=True) for i in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()) + 1)
        sizes = list(s.server.batcher.batch_sizes)
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)
    assert sum(sizes) == 16 * requests_each
    assert max(sizes) > 1  # concurrent requests shared policy calls


def test_batch_extension_carries_the_generator_state(server, policy):
    """`__batch__` + `rng_state` sample several observations in one call with the caller's
    generator, and hand the advanced generator back (what RemotePolicy relies on)."""
    rng = np.random.default_rng(7)
    obs = [observation(rng) for _ in range(3)]
    g_local, g_remote = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    client = WebsocketClientPolicy(server.url)
    for _ in range(2):  # the second call starts from the state the first handed back
        want = policy.sample(from_env(obs), generator=g_local).numpy()
        reply = client.infer({"__batch__": obs, "rng_state": g_remote.get_state().numpy()})
        g_remote.set_state(torch.from_numpy(reply["rng_state"].copy()))
        assert reply["actions"].shape == (3, 16, 4)
        np.testing.assert_array_equal(reply["actions"], want)
    assert torch.equal(g_local.get_state(), g_remote.get_state())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_dir(tmp_path: Path, policy) -> Path:
    """A training run's layout: checkpoints/000007 (+ training/), `last`, RUN/{config,model} links to it."""
    from resvla.train.checkpoint import link_run_dir

    run = tmp_path / "run"
    policy.save_pretrained(run / "checkpoints" / "000007")
    (run / "checkpoints" / "000007" / "training").mkdir()
    (run / "checkpoints" / "000007" / "training" / "state.json").write_text("{}")
    (run / "checkpoints" / "last").symlink_to("000007")
    link_run_dir(run)
    return run


def test_cli_serves_a_checkpoint(tmp_path, policy):
    from resvla.eval.resolve import resolve_policy

    run = _run_dir(tmp_path, policy)  # served by its run directory: the id names the step, as eval's does
    port = _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RESVLA_TOKEN": "from-env"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "resvla.cli", "serve", "--policy", str(run), "--port", str(port),
         "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError):
                pass
            assert time.monotonic() < deadline, "server did not come up"
            time.sleep(0.2)
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy(f"ws://127.0.0.1:{port}")
        client = WebsocketClientPolicy(f"ws://127.0.0.1:{port}", api_key="from-env")
        served = client.get_server_metadata()["policy_id"]
        assert served.startswith("000007@") and served == resolve_policy(str(run)).policy_id
        obs = observation(np.random.default_rng(8))
        np.testing.assert_array_equal(client.infer({**obs, "seed": 2})["actions"], in_process(policy, obs, 2))
    finally:
        proc.terminate()
        proc.wait(10)


def test_cli_reports_a_bad_checkpoint_without_a_traceback(tmp_path, capsys):
    assert cli.main(["serve", "--policy", str(tmp_path / "nothing")]) == 2
    assert "not a policy checkpoint" in capsys.readouterr().err


def test_raw_websocket_client_gets_metadata_first(server):
    """What any non-Python client sees: a msgpack metadata map, then replies to binary frames."""
    with connect(server.url, open_timeout=TIMEOUT) as ws:
        meta = msgpack_numpy.unpackb(ws.recv(timeout=TIMEOUT))
        assert meta["server"] == "resvla" and meta["keymap"]["name"] == "metaworld"


def _run_example(name: str, *args: str) -> str:
    script = Path(__file__).resolve().parents[2] / "examples" / name
    done = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


@needs_openpi
def test_libero_example_client_drives_a_libero_keymap_server():
    policy = tiny_policy(cameras=("observation.images.agentview", "observation.images.wrist"), state_dim=8,
                         action_dim=7)
    with ServerThread(PolicyServer(policy, load_keymap("libero"), token="k")) as s:
        out = _run_example("libero_client.py", "--port", str(s.port), "--token", "k", "--steps", "10")
        assert s.server.batcher.batch_sizes == [1, 1]  # 10 steps, 8 per chunk: two chunks
    assert "2 chunks of shape (16, 7)" in out


@needs_openpi
def test_metaworld_example_client_runs_an_episode(policy):
    with ServerThread(PolicyServer(policy)) as s:
        out = _run_example("metaworld_client.py", "--port", str(s.port), "--task", "reach-v3", "--episodes", "1",
                           "--max-steps", "12")
        assert len(s.server.batcher.batch_sizes) == 2  # 12 steps, 8 per chunk
    assert "episode 0: failure after 12 steps" in out or "episode 0: success" in out
    assert "reach-v3: " in out


# ---- hardening: limits on what idle, slow or greedy clients can hold ------------------------------


def _idle(url: str, source: str = "127.0.0.1"):
    """A websocket client that takes the metadata and then sends nothing, from a chosen loopback address."""
    host, port = url.removeprefix("ws://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=TIMEOUT, source_address=(source, 0))
    ws = connect(url, sock=sock, open_timeout=TIMEOUT)
    ws.recv(timeout=TIMEOUT)
    return ws


def test_sixty_four_idle_clients_then_a_real_one_is_served(policy):
    with ServerThread(PolicyServer(policy, max_clients=64, max_per_address=64, evict_idle_s=0.5)) as s:
        idle = [_idle(s.url) for _ in range(64)]
        time.sleep(0.6)  # they are idle now: a newcomer may take one's place
        client = WebsocketClientPolicy(s.url)
        assert client.infer(observation(np.random.default_rng(9)))["actions"].shape == (16, 4)
        codes = _close_codes(idle)
        assert list(codes.values()) == [1013] and s.server.clients == 64
        for ws in idle:
            ws.close()


def _close_codes(sockets, deadline_s: float = 3.0) -> dict[int, int]:
    """index → close code of the sockets the server closed: polled together until one has closed (or the
    deadline passes), then each of the rest once more, where a second close would show by now. (Waiting
    for each in turn spent 2 s on every socket left open: 2 minutes for 64.)"""
    codes: dict[int, int] = {}
    end = time.monotonic() + deadline_s
    while not codes and time.monotonic() < end:
        codes = {i: c for i, ws in enumerate(sockets) if (c := _closed_with(ws, wait=0.01)) is not None}
    for i, ws in enumerate(sockets):
        if i not in codes and (c := _closed_with(ws, wait=0.05)) is not None:
            codes[i] = c
    return codes


def _closed_with(ws, wait: float = 2.0) -> int | None:
    try:
        ws.recv(timeout=wait)
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd is not None else -1
    except TimeoutError:
        return None
    return None


def test_a_full_server_refuses_with_a_reason_when_nobody_is_idle(policy):
    with ServerThread(PolicyServer(policy, max_clients=3, max_per_address=4, evict_idle_s=60)) as s:
        held = [_idle(s.url) for _ in range(3)]
        with pytest.raises(InvalidStatus) as info:
            WebsocketClientPolicy(s.url)
        response = info.value.response
        assert response.status_code == 503 and b"server full: 3 clients connected" in response.body
        assert response.headers["Retry-After"] == "60"
        for ws in held:
            ws.close()


def test_the_default_limits_admit_thirty_two_clients_from_one_host(policy):
    """A simulator farm on one machine: 32 clients (the per-address limit was 16, and half got HTTP 503)."""
    server = PolicyServer(policy, evict_idle_s=60)
    assert (server.max_clients, server.max_per_address) == (64, 48)
    with ServerThread(server) as s:
        clients = [_idle(s.url) for _ in range(32)]
        assert s.server.clients == 32 and not s.server.refused
        for ws in clients:
            ws.close()
    args = argparse.ArgumentParser()
    configure(args)
    assert args.parse_args(["--policy", "x"]).max_per_address is None  # the CLI leaves it to the server


def test_one_address_cannot_take_every_place(policy):
    with ServerThread(PolicyServer(policy, max_clients=8, max_per_address=2, evict_idle_s=60)) as s:
        mine = [_idle(s.url, "127.0.0.1") for _ in range(2)]
        with pytest.raises(InvalidStatus) as info:
            _idle(s.url, "127.0.0.1")
        assert b"too many connections from 127.0.0.1 (2" in info.value.response.body
        other = _idle(s.url, "127.0.0.2")  # another client (another loopback address) still gets in
        for ws in (*mine, other):
            ws.close()


def test_idle_connections_are_closed_and_silent_handshakes_dropped(policy):
    with ServerThread(PolicyServer(policy, idle_timeout_s=0.5, handshake_timeout_s=0.5)) as s:
        ws = _idle(s.url)
        assert _closed_with(ws, wait=5) == 1001
        raw = socket.create_connection(("127.0.0.1", s.port), timeout=5)  # never sends a handshake
        t0 = time.monotonic()
        assert raw.recv(1024) == b"" and time.monotonic() - t0 < 4  # the server hung up
        raw.close()
        assert s.server.clients == 0


def test_a_ragged_state_is_a_bad_request(server):
    client = WebsocketClientPolicy(server.url)
    obs = {**observation(np.random.default_rng(10)), "observation.state": [[1.0, 2.0], [3.0]]}
    with pytest.raises(RuntimeError, match="bad request: state .* ragged"):
        client.infer(obs)


@pytest.mark.parametrize("port", ["99999", "-1"])
def test_cli_refuses_a_port_out_of_range(tmp_path, policy, capsys, port):
    policy.save_pretrained(tmp_path / "ckpt")
    assert cli.main(["serve", "--policy", str(tmp_path / "ckpt"), "--port", port]) == 2
    assert "--port must be in [0, 65535]" in capsys.readouterr().err
