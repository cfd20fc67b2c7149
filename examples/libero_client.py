"""A LIBERO-style client for `resvla serve`, written the way openpi's LIBERO example is.

    resvla serve --policy CHECKPOINT --keymap libero          # on the GPU machine / another terminal
    python examples/libero_client.py --steps 20               # synthetic frames: checks the wiring

It needs only `openpi-client` (no torch, no resvla). Inside a real LIBERO loop,
build each request with `libero_request(obs, instruction)` from the env's raw
observation, call `client.infer(...)["actions"]` once per chunk, and execute
the first `n_action_steps` actions (the server's metadata says how many).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from openpi_client import image_tools
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def _quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion → axis-angle, as robosuite and openpi's LIBERO example do."""
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3, dtype=np.float32)
    return (quat[:3] * 2.0 * math.acos(w) / den).astype(np.float32)


def libero_request(obs: dict, instruction: str, size: int) -> dict:
    """A LIBERO env observation → openpi's LIBERO request (images rotated 180°, as LIBERO renders them)."""
    image = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    wrist = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
    return {
        "observation/image": image_tools.convert_to_uint8(image_tools.resize_with_pad(image, size, size)),
        "observation/wrist_image": image_tools.convert_to_uint8(image_tools.resize_with_pad(wrist, size, size)),
        "observation/state": np.concatenate(
            (obs["robot0_eef_pos"], _quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"])
        ).astype(np.float32),
        "prompt": instruction,
    }


def synthetic_libero_obs(rng: np.random.Generator, state_dim: int) -> dict:
    """Random frames and a state shaped like LIBERO's (8-d: eef pos, axis-angle, gripper)."""
    quat = rng.standard_normal(4)
    quat /= np.linalg.norm(quat)
    extra = max(0, state_dim - 6)
    return {"agentview_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eye_in_hand_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eef_pos": rng.standard_normal(3), "robot0_eef_quat": quat,
            "robot0_gripper_qpos": rng.standard_normal(extra)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--token", default=None, help="the server's --token")
    p.add_argument("--steps", type=int, default=20, help="control steps to run (synthetic frames)")
    p.add_argument("--prompt", default="put the bowl on the plate")
    args = p.parse_args()

    client = WebsocketClientPolicy(args.host, args.port, api_key=args.token)
    meta = client.get_server_metadata()
    print(f"server: {meta.get('variant')} policy, chunk {meta.get('chunk_size')}, "
          f"executes {meta.get('n_action_steps')} per chunk, key map {meta.get('keymap', {}).get('name')}")
    size = max(meta["image_size"]) if "image_size" in meta else 224
    rng = np.random.default_rng(0)
    chunk, used, calls, t0 = None, 0, 0, time.perf_counter()
    for _ in range(args.steps):
        if chunk is None or used == meta.get("n_action_steps", 8):
            request = libero_request(synthetic_libero_obs(rng, meta.get("state_dim", 8)), args.prompt, size)
            chunk, used, calls = client.infer(request)["actions"], 0, calls + 1
        action = chunk[used]  # env.step(action.tolist()) in a real LIBERO loop
        used += 1
    print(f"{args.steps} steps, {calls} chunks of shape {chunk.shape}, last action {np.round(action, 3).tolist()}, "
          f"{(time.perf_counter() - t0) / calls * 1000:.1f} ms per chunk")


if __name__ == "__main__":
    main()
