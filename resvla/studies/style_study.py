"""Which demonstration style tells regression, π0-style and ResVLA apart? (docs/styles.md)

    resvla style-study --suite mt10 --out runs/style_study

For each style (resvla/envs/styles.py) it measures the demonstrations themselves —
  hf share     the share of the action chunks' spectral energy beyond the low-pass cutoff
               (k=3 of chunk 16: what the anchor does not carry, `resvla.spectral`)
  modes        from one start state, draw several demonstrations (other style seeds) and
               cluster where the hand is after one chunk; clusters with ≥ 10 % mass count
  expert       the styled demonstrator's success per task
— then collects a small dataset in that style (`resvla.envs.collect`), trains the three
variants on it with one network and budget (`resvla.train.trainer`, through the experiment
helpers) and reads their closed-loop success at a few step counts (`resvla.eval.evaluate`,
the same evaluation seeds for every policy). Everything lands in OUT/study.json and
OUT/table.md; finished stages (datasets, runs) are reused on a rerun.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from resvla import spectral
from resvla.common.jsonl import read_jsonl
from resvla.common.tables import markdown_table, rate_cell
from resvla.eval.evaluate import evaluate
from resvla.eval.metrics import wilson_interval
from resvla.eval.options import RunOptions
from resvla.studies import experiment as ex
from resvla.studies import presets
from resvla.train import checkpoint as ckpt
from resvla.train.runlog import EVAL_LOG

# Simulators (resvla.envs, and resvla.eval which steps them) are imported inside the functions that
# use them: Meta-World and LIBERO are optional extras, and training on a dataset needs neither.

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
    from resvla.envs.metaworld.styles import rollout

    ends = []
    for j in range(draws):
        r = rollout(env, style, seed, draw=j, max_steps=steps)
        ends.append(r.hand[-1] - r.hand[0])
    return count_modes(np.stack(ends))


def measure_demonstrations(style, tasks: Sequence[str], episodes: int, mode_seeds: int = 3,
                           progress: bool = True) -> dict:
    """Roll the styled demonstrator out on `episodes` training seeds per task (success, hf share,
    perturbation autocorrelation of the kept episodes) and count its modes at `mode_seeds` starts."""

    from resvla.envs import episode_seed, make_env
    from resvla.envs.metaworld.styles import rollout

    per_task, kept = {}, []
    bar = tqdm(total=len(tasks) * episodes, desc=f"demos {style.name}", unit="ep", disable=None if progress else True,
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


# ---- training the three variants on each style ---------------------------------------------------


def make_study(style: str, args) -> presets.Study:
    """One style's study: the experiment pipeline's network, arms and budget, on this style's data."""

    return presets.Study(name=f"style-{style}", suite=args.suite, arms=ARMS, seeds=(args.seed,),
                         demos_per_task=args.demos_per_task, full_state=True, steps=args.steps,
                         batch_size=args.batch_size, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                         final_episodes=args.eval_episodes)


def success_curve(run_dir: Path) -> list[dict]:
    """Closed-loop success vs step of one run (its eval.jsonl), with 95 % Wilson intervals."""

    points = []
    for r in sorted(read_jsonl(run_dir / EVAL_LOG), key=lambda r: r["step"]):
        k, n = round(r["success"] * r["episodes"]), int(r["episodes"])
        lo, hi = wilson_interval(k, n)
        points.append({"step": int(r["step"]), "success": k / n, "ci_low": lo, "ci_high": hi, "n": n,
                       "nfe": r.get("nfe")})
    return points


def run_dir(args, style: str, arm: str) -> Path:
    """One run per (style, arm, budget): another budget trains afresh beside it."""

    budget = f"steps{args.steps}-batch{args.batch_size}-eval{args.eval_every}x{args.eval_episodes}"
    return ex.run_dir(Path(args.out) / style / budget, arm, args.seed)


def final_success(run: Path, args, progress: bool) -> dict:
    """The final checkpoint on `final_episodes` evaluation seeds per task (resumable in RUN/final)."""

    print(f"  final evaluation of {run}: {args.final_episodes} episodes per task", flush=True)
    s = evaluate(str(ckpt.resolve_policy_dir(run)), args.suite, args.final_episodes,
                 run=RunOptions(workers=args.workers, out_dir=run / f"final{args.final_episodes}", progress=progress))
    k, n = s["overall"]["successes"], s["overall"]["n"]
    lo, hi = wilson_interval(k, n)
    return {"step": args.steps, "success": k / n, "ci_low": lo, "ci_high": hi, "n": n, "nfe": s.get("nfe"),
            "per_task": {t: v["rate"] for t, v in s["per_task"].items()}}


def run_study(args) -> dict:
    from resvla.envs import get_suite
    from resvla.envs.collect import collect
    from resvla.envs.metaworld.styles import style_config

    out = Path(args.out)
    tasks = get_suite(args.suite)
    progress = not args.no_progress
    results: dict = {"command": " ".join(["resvla style-study", *sys.argv[1:]]),
                     "settings": {k: v for k, v in vars(args).items() if k != "no_progress"}, "styles": {}}
    path = out / "study.json"
    # The demonstration measures are kept across reruns that change only the training budget.
    saved = json.loads(path.read_text()).get("styles", {}) if path.exists() else {}
    out.mkdir(parents=True, exist_ok=True)

    def save():
        path.write_text(json.dumps(results, indent=2) + "\n")

    t0 = time.perf_counter()
    jobs, studies = [], {}
    for name in args.styles:
        style = style_config(name)
        measured = {"suite": args.suite, "episodes": args.measure_episodes, "style": style.metadata()}
        entry = results["styles"][name] = {"style": style.metadata(), "measured": measured}
        if saved.get(name, {}).get("measured") == measured:
            entry["demos"] = saved[name]["demos"]
        else:
            print(f"\n[{name}] measure the demonstrations: {args.measure_episodes} per task", flush=True)
            entry["demos"] = measure_demonstrations(style, tasks, args.measure_episodes, progress=progress)
            save()
        if args.steps == 0:
            continue
        root = out / name
        print(f"[{name}] collect {args.demos_per_task} demos per task", flush=True)
        data = collect(args.suite, args.demos_per_task, root / "data", camera=None, full_state=True,
                       workers=args.workers, seed=args.seed, style=style, progress=progress)
        study = studies[name] = make_study(name, args)
        jobs += [(f"{name}/{arm}", ex.train_config(study, arm, args.seed, data, run_dir(args, name, arm)))
                 for arm in ARMS]
    if jobs:
        print(f"\ntrain {len(jobs)} runs × {args.steps} steps, {args.workers} at a time; closed-loop eval "
              f"every {args.eval_every} steps ({args.eval_episodes} episodes per task)", flush=True)
        ex.train_all(jobs, args.workers, progress)
        for name in studies:
            results["styles"][name]["success"] = {
                arm: success_curve(run_dir(args, name, arm)) for arm in ARMS}
        if args.final_episodes:
            for name in studies:
                results["styles"][name]["final"] = {
                    arm: final_success(run_dir(args, name, arm), args, progress) for arm in ARMS}
                save()
    results["wall_s"] = time.perf_counter() - t0
    save()
    return results


def table(results: dict) -> str:
    """One row per style: the demonstrations' numbers, then each variant's success at each evaluated
    step (one cell, steps in order) and, when measured, its final success with the 95 % interval."""

    labels = {"regression": "regression", "pi0": "π0", "resvla-paper": "ResVLA"}
    entries = results["styles"]
    steps = sorted({p["step"] for e in entries.values() for c in e.get("success", {}).values() for p in c})
    final_n = next((f["n"] for e in entries.values() for f in e.get("final", {}).values()), None)
    at = "/".join(map(str, steps))
    head = ["style", "hf share (k≥3)", "modes", "expert success", *(f"{labels[a]} @{at}" for a in ARMS)]
    if final_n:
        head += [f"{labels[a]} final ({final_n} ep)" for a in ARMS]
    rows = []
    for name, e in entries.items():
        d = e["demos"]
        row = [name, f"{d['hf_share']:.3f}", f"{d['modes']:.1f}", f"{d['expert_success']:.2f}"]
        for a in ARMS:
            curve = {p["step"]: p["success"] for p in e.get("success", {}).get(a, [])}
            row.append(" · ".join(f"{curve[s]:.2f}" if s in curve else "–" for s in steps) if curve else "–")
        if final_n:
            row += [rate_cell(e["final"][a]) if a in e.get("final", {}) else "–" for a in ARMS]
        rows.append(row)
    return markdown_table(head, rows, "l" + "r" * (len(head) - 1))


def configure(parser: argparse.ArgumentParser) -> None:
    from resvla.envs.metaworld.styles import STYLES

    parser.add_argument("--suite", default="mt10", help="tasks (default: mt10)")
    parser.add_argument("--styles", default=",".join(STYLES), type=lambda s: s.split(","),
                        help=f"comma list of styles (default: {','.join(STYLES)})")
    parser.add_argument("--out", default="runs/style_study", help="output directory (default: runs/style_study)")
    parser.add_argument("--measure-episodes", type=int, default=20,
                        help="styled demonstrations per task for the demonstration measures (default: 20)")
    parser.add_argument("--demos-per-task", type=int, default=10, help="training demonstrations per task (default: 10)")
    parser.add_argument("--steps", type=int, default=3000, help="training steps per run; 0: measure only (default: 3000)")
    parser.add_argument("--eval-every", type=int, default=1000, help="steps between closed-loop evaluations (default: 1000)")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per task (default: 10)")
    parser.add_argument("--final-episodes", type=int, default=0,
                        help="also evaluate each final checkpoint on this many episodes per task (default: 0, off)")
    parser.add_argument("--batch-size", type=int, default=128, help="training batch size (default: 128)")
    parser.add_argument("--seed", type=int, default=0, help="training and data seed (default: 0)")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs / collection processes (default: 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    results = run_study(args)
    text = table(results)
    (Path(args.out) / "table.md").write_text(f"`{results['command']}`\n\n{text}")
    print("\n" + text)
    return 0

