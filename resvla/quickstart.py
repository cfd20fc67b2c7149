"""`resvla quickstart`: ResVLA vs the π0-style baseline on MT10, end to end, in about 20 minutes on a CPU.

    resvla quickstart                      # runs/quickstart, ~20 min on 2 cores
    resvla quickstart --minutes 60         # a bigger training budget
    resvla quickstart --steps 3000         # fix the step count instead of fitting it to the time

Stages: collect MT10 scripted demonstrations (39-d state + instruction, no camera:
see docs/experiments.md for why) → measure a training step of each policy and fit
the step count to the time budget → train ResVLA (paper preset) and π0-style with
the same data, network, steps, batch and seed, evaluating both in closed loop along
the way → evaluate the final policies at several NFE on the same evaluation seeds
→ OUT/results.md, results.json, success_vs_step.png, nfe.png.

Rerunning with the same OUT reuses every finished stage (the plan is kept in OUT/study.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from resvla import experiment as ex
from resvla.errors import UserError

ARMS = ("resvla-paper", "pi0")
NFES = {"resvla-paper": [1, 4], "pi0": [1, 4, 10]}
DEFAULTS = dict(demos_per_task=50, batch_size=128, eval_episodes=3, final_episodes=20)
# Share of the time budget given to the training loops (the two runs train side by side, one
# per core); the rest covers collection, calibration, periodic and final evaluation.
TRAIN_SHARE = 0.55
MIN_STEPS, MAX_STEPS, STEP_QUANTUM = 200, 50_000, 100
QUESTION = ("With the same data, network, steps and batch, how does ResVLA (anchored residual flow) compare "
            "with the π0-style flow from noise in closed loop, and at what inference cost per NFE?")


def calibrate(study: ex.Study, dataset: Path, progress: bool) -> dict[str, float]:
    """Seconds per training step of each arm: a few steps of the real training loop after warm-up."""
    from resvla.bench import train_row

    policy = [f"{k}={json.dumps(v)}" for k, v in study.policy.items()]
    out = {}
    with tempfile.TemporaryDirectory(prefix="resvla-calibrate-") as tmp:
        for arm in study.arms:
            a = ex.ARMS[arm]
            row = train_row(a.variant, a.preset, dataset, Path(tmp), policy, study.batch_size, window=5,
                            windows=2, num_workers=0)
            out[arm] = row["step_ms"] / 1000
            if progress:
                print(f"  {a.label}: {row['step_ms']:.0f} ms per step at batch {study.batch_size} "
                      f"({100 * row['data_share']:.0f} % waiting for data)", flush=True)
    return out


def fit_steps(step_s: dict[str, float], minutes: float, workers: int, n_runs: int) -> int:
    """Steps that fill TRAIN_SHARE of the budget, runs side by side on `workers` processes."""
    rounds = -(-n_runs // max(1, workers))
    seconds = TRAIN_SHARE * minutes * 60 / rounds
    steps = int(seconds / max(step_s.values()) // STEP_QUANTUM * STEP_QUANTUM)
    return max(MIN_STEPS, min(MAX_STEPS, steps))


def parse_overrides(items: list[str]) -> dict:
    """`hidden=128 backbone.width=128` → a nested dict of policy config values (JSON-parsed)."""
    from resvla.policy_config import make_config

    out: dict = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"override {item!r} must look like key=value (a policy config field)")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    make_config("resvla", "paper", **_merged(ex.CPU_POLICY, out))  # unknown keys fail here, before any work
    return out


def _merged(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def make_study(steps: int, args, eval_points: int = 4) -> ex.Study:
    return ex.Study(name="quickstart", suite=args.suite, arms=ARMS, nfes=dict(NFES), seeds=(0,), steps=steps,
                    eval_every=max(1, steps // eval_points), demos_per_task=args.episodes_per_task,
                    batch_size=args.batch_size, eval_episodes=DEFAULTS["eval_episodes"],
                    final_episodes=args.eval_episodes,
                    policy=_merged(ex.CPU_POLICY, parse_overrides(args.overrides)))


def checks(rows: list[dict], curves: dict[str, list[dict]]) -> list[dict]:
    """The quickstart's goals, measured: each a dict with name, value, goal, ok."""
    def row(arm, nfe):
        return next((r for r in rows if r["arm"] == arm and r["nfe"] == nfe), None)

    out = []
    r1, r4 = row("resvla-paper", 1), row("resvla-paper", 4)
    if r1 and r4:
        ratio = r1["success"] / r4["success"] if r4["success"] > 0 else float("nan")
        out.append({"name": "ResVLA NFE 1 keeps ≥ 90 % of its NFE-4 success", "value": ratio,
                    "text": f"{r1['success']:.3f} / {r4['success']:.3f} = {ratio:.2f}", "ok": ratio >= 0.9})
    p10 = row("pi0", 10)
    if r4 and p10:
        out.append({"name": "ResVLA success ≥ π0-style's at equal steps (final, default NFE 4 vs 10)",
                    "value": r4["success"] - p10["success"],
                    "text": f"{r4['success']:.3f} vs {p10['success']:.3f}", "ok": r4["success"] >= p10["success"]})
    labels = list(curves)
    if len(labels) == 2:
        a, b = (curves[k] for k in labels)
        shared = sorted({p["step"] for p in a} & {p["step"] for p in b})
        wins = sum(next(p["success"] for p in a if p["step"] == s) >= next(p["success"] for p in b if p["step"] == s)
                   for s in shared)
        if shared:
            out.append({"name": "… and along training (periodic evaluations)", "value": wins,
                        "text": f"ResVLA ≥ π0-style at {wins} of {len(shared)} evaluated steps",
                        "ok": wins == len(shared)})
    if r1 and p10 and r1.get("ms_per_chunk"):
        ratio = p10["ms_per_chunk"] / r1["ms_per_chunk"]
        out.append({"name": "π0-style NFE-10 latency ≥ 5× ResVLA NFE-1 latency", "value": ratio,
                    "text": f"{p10['ms_per_chunk']:.2f} ms / {r1['ms_per_chunk']:.2f} ms = {ratio:.1f}×",
                    "ok": ratio >= 5})
    return out


def checks_markdown(items: list[dict]) -> str:
    from resvla.report import markdown_table

    return markdown_table(["goal", "measured", "met"],
                          [[c["name"], c["text"], "yes" if c["ok"] else "no"] for c in items])


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/quickstart", help="output directory (default: runs/quickstart)")
    parser.add_argument("--minutes", type=float, default=20.0,
                        help="time budget for the whole command; the training steps are fitted to it after "
                             "measuring a step of each policy (default: 20)")
    parser.add_argument("--steps", type=int, default=None,
                        help="training steps per policy (default: fitted to --minutes)")
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"],
                        help=f"training batch size (default: {DEFAULTS['batch_size']})")
    parser.add_argument("--episodes-per-task", type=int, default=DEFAULTS["demos_per_task"],
                        help=f"scripted demonstrations per MT10 task (default: {DEFAULTS['demos_per_task']})")
    parser.add_argument("--eval-episodes", type=int, default=DEFAULTS["final_episodes"],
                        help=f"final evaluation episodes per task (default: {DEFAULTS['final_episodes']})")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes: the two trainings run side by side, evaluation uses this many "
                             "workers (default: 2, one per core)")
    parser.add_argument("--suite", default="mt10",
                        help="Meta-World suite or task list to learn (default: mt10; e.g. reach-v3 for a "
                             "quick look)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="network settings shared by both policies, e.g. hidden=128 expert_depth=4 "
                             f"(default: {' '.join(f'{k}={json.dumps(v)}' for k, v in ex.CPU_POLICY.items())})")


def _plan(args, out: Path, progress: bool) -> ex.Study:
    """The study to run: the saved one on a rerun, else a new one fitted to the budget."""
    saved = out / "study.json"
    if saved.exists():
        data = json.loads(saved.read_text())
        if args.steps is not None and args.steps != data["steps"]:
            raise UserError(f"{out} was planned with {data['steps']} steps; rerun without --steps to resume, "
                            "or choose another --out")
        study = make_study(data["steps"], args)
        print(f"resuming the plan in {saved}: {study.steps} steps per policy", flush=True)
        return ex.load_or_save_study(study, out)
    if args.steps is not None:
        return ex.load_or_save_study(make_study(args.steps, args), out)
    probe = make_study(MIN_STEPS, args)
    print("\n[0/3] collect the demonstrations and measure a training step of each policy", flush=True)
    data = ex.collect_data(probe, ex.dataset_dir(out), args.workers, progress)
    step_s = calibrate(probe, data, progress)
    steps = fit_steps(step_s, args.minutes, args.workers, len(ARMS))
    print(f"  → {steps} steps per policy fit a {args.minutes:g}-minute budget "
          f"(about {steps * max(step_s.values()) / 60:.1f} min of training)", flush=True)
    study = make_study(steps, args)
    ex.load_or_save_study(study, out)
    (out / "calibration.json").write_text(json.dumps({"step_s": step_s, "minutes": args.minutes}, indent=2) + "\n")
    return study


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0 or (args.steps is not None and args.steps < 1) or args.workers < 1:
        raise UserError("--minutes, --steps and --workers must be positive")
    t0 = time.perf_counter()
    out = Path(args.out)
    progress = not args.no_progress
    print(f"resvla quickstart → {out}  (ResVLA paper preset vs π0-style on {args.suite}, "
          f"budget {args.minutes:g} min)", flush=True)
    study = _plan(args, out, progress)
    plan_s = time.perf_counter() - t0
    estimates = None
    calibration = out / "calibration.json"
    if calibration.exists():  # rough: training from the measured step time, evaluation from what is left
        step_s = max(json.loads(calibration.read_text())["step_s"].values())
        train_s = 1.2 * study.steps * step_s * -(-len(ARMS) // args.workers)
        estimates = [10.0, train_s, max(60.0, args.minutes * 60 - plan_s - train_s)]
    results = ex.run_study(study, out, workers=args.workers, progress=progress, estimates_s=estimates)
    results["wall_s"] = {"plan": plan_s, **results["wall_s"], "total": time.perf_counter() - t0}
    results["checks"] = checks(results["rows"], results["curves"])
    report = ex.write_report(results, out, f"resvla quickstart: ResVLA vs π0-style on {args.suite}", QUESTION,
                             report_name="results.md")
    with open(report, "a") as f:
        f.write("## Goals\n\n" + checks_markdown(results["checks"]) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")

    from resvla.report import results_table

    print("\n" + results_table(results["rows"]))
    print(checks_markdown(results["checks"]))
    print(f"done in {ex._fmt_s(results['wall_s']['total'])}: {report} · {out / 'results.json'} · "
          + " · ".join(str(out / p) for p in results["plots"].values()), file=sys.stderr)
    return 0
