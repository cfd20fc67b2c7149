"""Drive a Meta-World task with a policy served by `resvla serve`, through openpi's client.

    resvla serve --policy CHECKPOINT                     # key map `metaworld` (resvla's own names)
    python examples/metaworld_client.py --task reach-v3 --episodes 3

The observation goes over the wire as the env returns it; openpi's
ActionChunkBroker executes `n_action_steps` of each chunk, then asks again.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported

from openpi_client.action_chunk_broker import ActionChunkBroker  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from resvla.envs import episode_seed, make_env  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--token", default=None, help="the server's --token")
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes short (default: the env's limit)")
    args = p.parse_args()

    client = WebsocketClientPolicy(args.host, args.port, api_key=args.token)
    meta = client.get_server_metadata()
    cameras = [k.removeprefix("observation.images.") for k in meta["image_keys"]]
    env = make_env(args.task, camera=cameras[0] if cameras else None, image_size=max(meta["image_size"]),
                   full_state=meta["state_dim"] == 39)
    policy = ActionChunkBroker(client, action_horizon=meta["n_action_steps"])
    wins = 0
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=episode_seed(args.task, "eval", ep))
        policy.reset()
        success, done, steps = False, False, 0
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.infer(obs)["actions"])
            steps += 1
            success = success or bool(info["success"])
            done = success or terminated or truncated or steps >= (args.max_steps or env.max_episode_steps)
        wins += success
        print(f"episode {ep}: {'success' if success else 'failure'} after {steps} steps")
    env.close()
    print(f"{args.task}: {wins}/{args.episodes} successes")


if __name__ == "__main__":
    main()
