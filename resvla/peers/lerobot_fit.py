"""Train a LeRobot 0.6.1 policy (ACT, Diffusion, …) on a LeRobot v3 dataset held in memory.

Runs INSIDE a LeRobot 0.6.1 virtual environment, like `lerobot_server.py`; of resvla it imports only
`split_state.check_paths` (which imports nothing of ours).

Why not `lerobot-train`: on the 2-core development CPU its data loader cost 4.6–4.9 s per batch of 128
(`data_s` in its log, 2026-12-22, `--num_workers=0`, LIBERO privileged state, ACT chunk 100 and Diffusion
horizon 64), more than the update itself: 2 000 steps would spend 2.5 h reading 3.7 MB of parquet. This
loop keeps LeRobot's policy, loss, normalisation and optimizer: `make_policy`, `make_pre_post_processors`
(with the dataset's stats), `policy.forward(batch)`, the config's optimizer preset and LeRobot's gradient
clipping, and it saves what `lerobot-train` saves in `pretrained_model/` (so `lerobot_server.py` loads
it). Only the batches are built here, from the arrays, as `LeRobotDataset.__getitem__` builds them with
the policy's delta indices: each key at the frame's offsets clamped to its episode, `<key>_is_pad` where
an offset leaves the episode. `check_batches` compares that against `LeRobotDataset` itself at the start
of every run, camera images included, and refuses to train if one value differs.

Datasets: state-only ones (`split_state.py`) and ones with cameras stored as images in the parquet
(`observation.images.<cam>`, dtype "image", as resvla's writer stores them; "video" features are refused).
Each camera is decoded once, at the start, through the dataset's own image feature (PIL, as
`LeRobotDataset` decodes it) into a uint8 (N, C, H, W) tensor (9 500 ALOHA frames × 3 cameras at 96 px:
≈260 MB); a batch indexes it (at the delta offsets where the policy asks for them, else the frame itself)
and divides by 255 in float32, as torchvision's `ToTensor` does, so the pixels equal LeRobotDataset's.
ACT's default backbone is torchvision's ImageNet ResNet-18, downloaded on first use: offline, pass
`pretrained_backbone_weights=null` (a random backbone); requested weights missing from the torch hub cache
stop the run with a one-line error before the policy is built.

The learning-rate schedule is a flag, because the presets are tuned for other budgets (ACT: constant 1e-5
for 100 k steps of batch 8; Diffusion: 1e-4, cosine, 500 warm-up steps, 200 k steps of 64): `--lr` is the
peak, `--warmup` linear steps, then cosine to lr × `--min-lr-ratio` (resvla's own schedule); without `--lr`
the policy's preset schedule runs.

    PYTHONPATH=. .venv-lerobot/bin/python -m resvla.peers.lerobot_fit --dataset DS --out OUT \\
        --steps 2000 --batch-size 128 --lr 1e-3 --warmup 200 act chunk_size=8 n_action_steps=5
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from resvla.peers.split_state import check_paths


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def build(kind: str, overrides: dict, dataset_root: Path):
    """The LeRobot dataset (read mode), policy config, policy and processors, as lerobot-train builds them."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.factory import make_policy_config

    meta = LeRobotDatasetMetadata("local/fit", root=dataset_root)
    cfg = make_policy_config(kind, device="cpu", push_to_hub=False, **overrides)
    check_backbone_weights(getattr(cfg, "pretrained_backbone_weights", None))
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    timestamps = resolve_delta_timestamps(cfg, meta) or {}  # lerobot-train's own offsets, in seconds
    dataset = LeRobotDataset("local/fit", root=dataset_root, delta_timestamps=timestamps or None)
    deltas = {key: [round(t * meta.fps) for t in ts] for key, ts in timestamps.items()}  # the same, in frames
    return dataset, cfg, policy, pre, post, deltas


def check_backbone_weights(name: str | None) -> None:
    """Refuse (one line) torchvision weights that are not in the torch hub cache: the download cannot run here."""
    if name is None:
        return
    import torchvision

    cached = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(torchvision.models.get_weight(name).url)
    if not cached.is_file():
        raise ValueError(f"pretrained_backbone_weights={name} is not in the torch hub cache ({cached}) and cannot be "
                         "downloaded offline: pass pretrained_backbone_weights=null for a randomly initialised backbone")


def decode_images(dataset, key: str, chunk: int = 500) -> torch.Tensor:
    """Every frame of one camera as uint8 (N, C, H, W), decoded by the dataset's image feature (PIL), as LeRobot does."""
    table = dataset.hf_dataset.with_format(None).select_columns([key])  # the Image feature decodes to PIL
    out = None
    for lo in range(0, len(table), chunk):
        for i, img in enumerate(table[lo:lo + chunk][key], start=lo):
            pixels = np.asarray(img)
            if pixels.dtype != np.uint8:  # ToTensor keeps other modes (depth) in their own units
                raise ValueError(f"{key}: {img.mode} images are not 8-bit; this loop decodes 8-bit cameras only")
            pixels = torch.from_numpy(pixels.reshape(*pixels.shape[:2], -1).copy()).permute(2, 0, 1)
            if out is None:
                out = torch.empty((len(table), *pixels.shape), dtype=torch.uint8)
            out[i] = pixels
    return out


class Frames:
    """The dataset's columns in memory (cameras as uint8), and LeRobot's item for any frame index, batched."""

    def __init__(self, dataset, deltas: dict[str, list[int]]):
        features = dataset.meta.features
        videos = [k for k, ft in features.items() if ft["dtype"] == "video"]
        if videos:
            raise ValueError(f"this loop reads cameras stored as images, not videos ({', '.join(videos)})")
        table = dataset.hf_dataset.with_format("numpy")
        self.keys = [k for k, ft in features.items()
                     if ft["dtype"] != "string" and k not in ("index", "timestamp", "frame_index")]
        self.images = {k for k in self.keys if features[k]["dtype"] == "image"}
        indices = ("episode_index", "task_index")
        self.columns = {k: decode_images(dataset, k) if k in self.images else
                        torch.from_numpy(np.asarray(table[k], dtype=np.int64 if k in indices else np.float32))
                        for k in self.keys}
        episodes = self.columns["episode_index"].reshape(-1)
        self.start = torch.zeros_like(episodes)
        self.end = torch.zeros_like(episodes)  # exclusive
        for ep in torch.unique(episodes):
            idx = torch.nonzero(episodes == ep).reshape(-1)
            self.start[idx], self.end[idx] = int(idx[0]), int(idx[-1]) + 1
        self.deltas = {k: torch.tensor(v) for k, v in deltas.items()}
        self.tasks = {int(i): t for t, i in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"], strict=True)}
        self.n = len(episodes)

    def batch(self, rows: torch.Tensor) -> dict:
        out = {}
        for key in self.keys:
            if key in ("episode_index", "task_index"):
                continue
            column = self.columns[key]
            if key in self.deltas:
                want = rows[:, None] + self.deltas[key][None, :]
                lo, hi = self.start[rows][:, None], self.end[rows][:, None] - 1
                out[key] = column[want.clamp(lo, hi)]
                out[f"{key}_is_pad"] = (want < lo) | (want > hi)
            else:
                out[key] = column[rows]
            if key in self.images:  # uint8 → [0, 1] as ToTensor: float32, then ÷ 255
                out[key] = out[key].to(torch.float32).div(255)
        out["task"] = [self.tasks[int(t)] for t in self.columns["task_index"].reshape(-1)[rows]]
        return out


def check_batches(frames: Frames, dataset, n: int = 16, seed: int = 0) -> list[str]:
    """Refuse to train unless our batch equals LeRobotDataset's items at `n` random frames (episode ends included);
    returns the keys compared."""
    rng = np.random.default_rng(seed)
    rows = np.concatenate([rng.integers(0, frames.n, n), frames.end[:1].numpy() - 1, frames.start[-1:].numpy()])
    ours = frames.batch(torch.as_tensor(rows))
    for i, row in enumerate(rows):
        item = dataset[int(row)]
        for key, value in ours.items():
            if key == "task":
                ok = value[i] == item["task"]
            else:  # the same shape and the same values, bit for bit
                ok = torch.equal(value[i], item[key] if key.endswith("_is_pad") else item[key].to(torch.float32))
            if not ok:
                raise RuntimeError(f"batch check: {key} at frame {row} differs from LeRobotDataset's item")
    return sorted(ours)


def lr_lambda(warmup: int, steps: int, min_ratio: float):
    """Linear warm-up, then cosine from 1 to `min_ratio`: resvla's own schedule (train/optim.py WarmupCosine)."""
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, steps - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return f


def fit(kind: str, overrides: dict, dataset_root: Path, out: Path, *, steps: int, batch_size: int, seed: int,
        lr: float | None, warmup: int, min_lr_ratio: float = 0.1, log_every: int = 100) -> dict:
    torch.manual_seed(seed)
    dataset, cfg, policy, pre, post, deltas = build(kind, overrides, dataset_root)
    frames = Frames(dataset, deltas)
    checked = check_batches(frames, dataset, seed=seed)
    params = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    optim_cfg = cfg.get_optimizer_preset()
    if lr is not None:
        optim_cfg.lr = lr
    optimizer = optim_cfg.build(policy.get_optim_params())
    if lr is not None:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(warmup, steps, min_lr_ratio))
    else:
        preset = cfg.get_scheduler_preset()
        scheduler = preset.build(optimizer, steps) if preset is not None else None
    print(f"{kind}: {params:,} trainable parameters; {frames.n} frames; deltas "
          f"{ {k: (v[0], v[-1], len(v)) for k, v in deltas.items()} }; batch check against LeRobotDataset passed on "
          f"{', '.join(checked)}", flush=True)
    generator = torch.Generator().manual_seed(seed)
    policy.train()
    t0, last, log = time.time(), time.time(), []
    for step in range(steps):
        rows = torch.randint(0, frames.n, (batch_size,), generator=generator)
        batch = pre(frames.batch(rows))
        loss, _ = policy.forward(batch)
        loss.backward()
        grad = torch.nn.utils.clip_grad_norm_(policy.parameters(), optim_cfg.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        if scheduler is not None:
            scheduler.step()
        if (step + 1) % log_every == 0 or step + 1 == steps or time.time() - last > 60:
            last = time.time()
            rate = (step + 1) / (last - t0)
            row = {"step": step + 1, "loss": loss.item(), "grad_norm": grad.item(), "lr": optimizer.param_groups[0]["lr"],
                   "steps_per_s": rate}
            log.append(row)
            print(f"{kind} step {step + 1}/{steps} loss {row['loss']:.4f} grad {row['grad_norm']:.2f} "
                  f"lr {row['lr']:.2e} {rate:.2f} steps/s ETA {(steps - step - 1) / rate / 60:.1f} min", flush=True)
    target = out / "pretrained_model"  # created only now: a refused or failed run leaves no folder
    target.mkdir(parents=True)
    policy.save_pretrained(target)
    pre.save_pretrained(target)
    post.save_pretrained(target)
    summary = {"kind": kind, "overrides": overrides, "trainable_parameters": params, "steps": steps,
               "batch_size": batch_size, "seed": seed, "lr": lr, "warmup": warmup, "min_lr_ratio": min_lr_ratio if lr is not None else None, "wall_s": time.time() - t0,
               "final_loss": log[-1]["loss"], "log": log}
    (out / "fit.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resvla.peers.lerobot_fit", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", help="LeRobot policy type: act, diffusion, …")
    p.add_argument("overrides", nargs="*", help="policy config fields, key=value (JSON values: down_dims=[40,80,160])")
    p.add_argument("--dataset", type=Path, required=True,
                   help="a LeRobot v3 dataset: state-only (split_state.py) or with cameras stored as images")
    p.add_argument("--out", type=Path, required=True, help="run folder (must not exist); the model goes to OUT/pretrained_model")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the machine is shared)")
    p.add_argument("--lr", type=float, default=None, help="peak lr, linear warm-up then cosine to lr × --min-lr-ratio (default: the preset's lr and schedule)")
    p.add_argument("--warmup", type=int, default=200, help="warm-up steps when --lr is given")
    p.add_argument("--min-lr-ratio", type=float, default=0.1,
                   help="with --lr: the cosine ends at lr × this (resvla's optim.min_lr_ratio default, 0.1)")
    args = p.parse_args(argv)
    check_paths(p, args.dataset, args.out)
    if (args.steps < 1 or args.batch_size < 1 or args.threads < 1 or args.warmup < 0
            or not 0 <= args.min_lr_ratio <= 1):
        p.error("--steps, --batch-size and --threads must be ≥ 1, --warmup ≥ 0, --min-lr-ratio in [0, 1]")
    overrides = {}
    for item in args.overrides:
        key, eq, value = item.partition("=")
        if not eq:
            p.error(f"override {item!r} is not key=value")
        overrides[key] = _parse_value(value)
    torch.set_num_threads(args.threads)
    try:
        summary = fit(args.kind, overrides, args.dataset, args.out, steps=args.steps, batch_size=args.batch_size,
                      seed=args.seed, lr=args.lr, warmup=args.warmup, min_lr_ratio=args.min_lr_ratio)
    except (TypeError, ValueError) as e:  # an unknown config field or a dataset this loop cannot read
        p.error(str(e).splitlines()[0])
    print(f"wrote {args.out / 'pretrained_model'}: {summary['steps']} steps, final loss {summary['final_loss']:.4f}, "
          f"{summary['wall_s'] / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
