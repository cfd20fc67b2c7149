"""Which demonstration style tells regression, π0-style and ResVLA apart? (docs/styles.md)

    python -m resvla.style_study --suite mt10 --out runs/style_study

For each style (resvla/envs/styles.py) it measures the demonstrations themselves —
  hf share     the share of the action chunks' spectral energy beyond the low-pass cutoff
               (k=3 of chunk 16: what the anchor does not carry, `resvla.spectral`)
  modes        from one start state, draw several demonstrations (other style seeds) and
               cluster where the hand is after one chunk; clusters with ≥ 10 % mass count
  expert       the styled demonstrator's success per task
— then collects a small dataset in that style (`resvla.collect`), trains the three
variants on it with one network and budget (`resvla.train`, through the experiment
helpers) and reads their closed-loop success at a few step counts (`resvla.evaluate`,
the same evaluation seeds for every policy). Everything lands in OUT/study.json and
OUT/table.md; finished stages (datasets, runs) are reused on a rerun.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

CHUNK, CUTOFF_K = 16, 3  # the policies' chunk and the paper preset's low-pass cutoff
MODE_DRAWS = 10  # demonstrations drawn from one start state to count its modes
MODE_DISTANCE = 0.05  # m: detours closer than this (average linkage) are one mode
MODE_MASS = 0.10  # a mode must hold at least this share of the episodes
ARMS = ("regression", "pi0", "resvla-paper")


# ---- measures of the demonstrations ------------------------------------------------------------


def action_chunks(actions: Sequence[np.ndarray], chunk: int = CHUNK, stride: int = CHUNK // 2) -> np.ndarray:
    """(N, chunk, D) windows of each episode's actions, as the policy is trained and executes them."""
    out = [a[s:s + chunk] for a in actions for s in range(0, len(a) - chunk + 1, stride)]
    return np.stack(out) if out else np.zeros((0, chunk, actions[0].shape[-1]))


def high_frequency_share(actions: Sequence[np.ndarray], k: int = CUTOFF_K, chunk: int = CHUNK) -> float:
    """Share of the chunks' DCT energy in modes ≥ k, pooled over chunks and action dimensions."""
    import torch

    from resvla import spectral

    x = torch.as_tensor(action_chunks(actions, chunk), dtype=torch.float64)
    energy = spectral.dct(x).pow(2).sum(dim=(0, 2))
    return float(energy[k:].sum() / energy.sum().clamp_min(1e-30))


def lag1_autocorrelation(x: np.ndarray) -> float:
    """Lag-1 autocorrelation of a (T, D) series, pooled over dimensions (mean removed per dimension)."""
    x = x - x.mean(0)
    den = (x * x).sum()
    return float((x[1:] * x[:-1]).sum() / den) if den > 0 else 0.0


def count_modes(points: np.ndarray, distance: float = MODE_DISTANCE, min_mass: float = MODE_MASS) -> int:
    """Clusters (average linkage cut at `distance`) holding ≥ `min_mass` of the points."""
    from scipy.cluster.hierarchy import fcluster, linkage

    if len(points) < 2:
        return len(points)
    labels = fcluster(linkage(points, method="average"), t=distance, criterion="distance")
    return int((np.bincount(labels) >= min_mass * len(points)).sum())


def modes_at_start(env, style, seed: int, draws: int = MODE_DRAWS, steps: int = CHUNK) -> int:
    """Distinct ways the demonstrator leaves one start state: the hand's displacement after one
    chunk over `draws` demonstrations from the same env seed (other style draws), clustered.

    This is the conditional action distribution the policy must fit at that state: the clean
    expert gives one point, OU noise a small cloud, via-points one cloud per route."""
    from resvla.envs.styles import rollout

    ends = []
    for j in range(draws):
        r = rollout(env, style, seed, draw=j, max_steps=steps)
        ends.append(r.hand[-1] - r.hand[0])
    return count_modes(np.stack(ends))


def measure_demonstrations(style, tasks: Sequence[str], episodes: int, mode_seeds: int = 3,
                           progress: bool = True) -> dict:
    """Roll the styled demonstrator out on `episodes` training seeds per task (success, hf share,
    perturbation autocorrelation of the kept episodes) and count its modes at `mode_seeds` starts."""
    from tqdm.auto import tqdm

    from resvla.envs import episode_seed, make_env
    from resvla.envs.styles import rollout

    per_task, kept = {}, []
    bar = tqdm(total=len(tasks) * episodes, desc=f"demos {style.name}", unit="ep", disable=not progress,
               dynamic_ncols=True)
    for task in tasks:
        env = make_env(task, camera=None)
        try:
            rs = []
            for i in range(episodes):
                rs.append(rollout(env, style, episode_seed(task, "train", i)))
                bar.update()
            modes = [modes_at_start(env, style, episode_seed(task, "train", i)) for i in range(mode_seeds)]
        finally:
            env.close()
        ok = [r for r in rs if r.success]
        kept += [r.actions for r in ok]
        perturbation = [r.actions[:, :3] - r.intended[:, :3] for r in ok]
        per_task[task] = {
            "expert_success": len(ok) / len(rs),
            "steps": float(np.mean([len(r.actions) for r in ok])) if ok else None,
            "hf_share": high_frequency_share([r.actions for r in ok]) if ok else None,
            "modes": float(np.mean(modes)),
            "perturbation_lag1": lag1_autocorrelation(np.concatenate(perturbation)) if ok and style.noisy else None,
        }
    bar.close()
    return {
        "per_task": per_task,
        "expert_success": float(np.mean([v["expert_success"] for v in per_task.values()])),
        "hf_share": high_frequency_share(kept) if kept else None,  # pooled over every kept episode
        "modes": float(np.mean([v["modes"] for v in per_task.values()])),
        "steps": float(np.mean([v["steps"] for v in per_task.values() if v["steps"] is not None])),
    }
