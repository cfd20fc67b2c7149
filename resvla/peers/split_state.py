"""Copy a state-only LeRobot dataset, splitting its flat state into robot state and environment state.

Runs INSIDE a LeRobot 0.6.1 virtual environment, like `lerobot_server.py`, and imports nothing of ours.

Why: LeRobot's ACT and Diffusion Policy refuse to train without a camera or an
`observation.environment_state` ("You must provide at least one image or the environment state among the
inputs", their `validate_features`), and a state-only dataset from `resvla collect` (LIBERO's privileged
state, Meta-World's 39-d state) holds everything in one flat `observation.state`. This writes the same
episodes, frames, actions and tasks with `observation.state` = the first `--robot-dims` values and
`observation.environment_state` = the rest, through LeRobot's own writer (so its stats are LeRobot's). The
served policy then reads the flat state a client sends, split at the same place (`lerobot_server.py`), so
`resvla eval` feeds it exactly what it trained on.

    PYTHONPATH=. .venv-lerobot/bin/python -m resvla.peers.split_state SRC DST --robot-dims 8
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

STATE, ENV = "observation.state", "observation.environment_state"


def split(src: Path, dst: Path, robot_dims: int, repo_id: str = "local/split") -> dict:
    """Write `dst` from `src`; returns a summary. ValueError for a dataset it cannot split."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    source = LeRobotDataset(repo_id, root=src)
    features = dict(source.meta.features)
    if any(ft["dtype"] in ("image", "video") for ft in features.values()):
        raise ValueError(f"{src} has camera features; ACT and Diffusion read those directly, no split needed")
    if STATE not in features or ENV in features:
        raise ValueError(f"{src} must have {STATE} and no {ENV}")
    dim = int(features[STATE]["shape"][0])
    if not 0 < robot_dims < dim:
        raise ValueError(f"--robot-dims must be between 1 and {dim - 1} (the state has {dim} values)")
    names = features[STATE].get("names") or [f"s{i}" for i in range(dim)]
    keep = {k: v for k, v in features.items()
            if k not in (STATE, "timestamp", "frame_index", "episode_index", "index", "task_index")}
    keep[STATE] = {"dtype": "float32", "shape": (robot_dims,), "names": list(names[:robot_dims])}
    keep[ENV] = {"dtype": "float32", "shape": (dim - robot_dims,), "names": list(names[robot_dims:])}

    table = source.hf_dataset.with_format("numpy")
    columns = {k: np.asarray(table[k]) for k in (*keep.keys() - {ENV}, "episode_index", "task_index")}
    tasks = {int(i): t for t, i in zip(source.meta.tasks.index, source.meta.tasks["task_index"], strict=True)}
    out = LeRobotDataset.create(repo_id, fps=source.fps, features=keep, root=dst,
                                robot_type=source.meta.robot_type, use_videos=False)
    episodes = columns["episode_index"]
    for ep in np.unique(episodes):
        for row in np.flatnonzero(episodes == ep):
            flat = columns[STATE][row].astype(np.float32)
            frame = {k: columns[k][row] for k in keep if k not in (STATE, ENV)}
            frame.update({STATE: flat[:robot_dims], ENV: flat[robot_dims:], "task": tasks[int(columns["task_index"][row])]})
            out.add_frame(frame)
        out.save_episode()
    out.finalize()
    return {"episodes": int(len(np.unique(episodes))), "frames": int(len(episodes)), STATE: robot_dims, ENV: dim - robot_dims}


def check_paths(parser: argparse.ArgumentParser, dataset: Path, out: Path) -> None:
    """One-line refusals before anything is read or written: an existing output folder, a folder that is not a
    LeRobot v3 dataset (shared with lerobot_fit.py)."""
    if out.exists():
        parser.error(f"{out} exists; give a new folder")
    if not (dataset / "meta" / "info.json").is_file():
        parser.error(f"{dataset} is not a LeRobot v3 dataset (no meta/info.json)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resvla.peers.split_state", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="a state-only LeRobot v3 dataset (e.g. from resvla collect --no-images)")
    p.add_argument("dst", type=Path, help="where to write the copy (must not exist)")
    p.add_argument("--robot-dims", type=int, required=True,
                   help="how many leading state values are the robot's (LIBERO privileged: 8; Meta-World: 4)")
    args = p.parse_args(argv)
    check_paths(p, args.src, args.dst)
    try:
        summary = split(args.src, args.dst, args.robot_dims)
    except ValueError as e:
        p.error(str(e))
    print(f"wrote {args.dst}: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
