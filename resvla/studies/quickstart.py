"""`resvla quickstart`: ResVLA vs the π0-style baseline on MT10, end to end, in about 10–20 minutes on a CPU.

    resvla quickstart                      # runs/quickstart: 4 policies × 1400 steps, ~10 min on 2 idle cores
    resvla quickstart --arms resvla-paper,pi0   # the two-arm comparison only (half the time)
    resvla quickstart --steps 3000         # another fixed step count
    resvla quickstart --minutes 60         # fit the step count to a time budget instead

The step count is fixed by default (DEFAULT_STEPS, the reference run's in docs/experiments.md), so
the table is the same study on any machine; `--minutes` measures a training step of each policy
and fits the steps to the budget, which makes the study depend on the machine's speed.

Stages: collect MT10 scripted demonstrations (39-d state + instruction, no camera:
see docs/experiments.md for why) → (with --minutes: measure a training step of each policy and fit
the step count to the time budget) → train ResVLA (paper and release presets), π0-style and
π0-style with ResVLA's trainable parameter count (its expert deepened/widened: policy/match.py) with
the same data, network, steps, batch and seed, evaluating each in closed loop along
the way → evaluate the final policies at several NFE on the same evaluation seeds
→ OUT/results.md, results.json, success_vs_step.png, nfe.png.

Rerunning with the same OUT reuses every finished stage (the plan is kept in OUT/study.json).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from tqdm.auto import tqdm

from resvla.common.heartbeat import DEFAULT_EVERY_S
from resvla.common.jsonl import read_jsonl
from resvla.common.tables import markdown_table
from resvla.config import apply_overrides, to_dict
from resvla.errors import UserError
from resvla.studies import experiment as ex
from resvla.studies import presets
from resvla.studies.jobs import Job, format_seconds, run_jobs
from resvla.studies.report import arms_table, results_table, write_report
from resvla.train import config as tc
from resvla.train.runlog import TRAIN_LOG

# ResVLA with the paper's and the released code's settings, π0-style as the paper's baseline, and π0-style
# with its expert grown to ResVLA's trainable parameters (within 2 %), so that capacity is not what tells
# them apart (issue #14). `--arms` picks a subset (e.g. resvla-paper,pi0: the earlier two-arm quickstart).
ARMS = ("resvla-paper", "resvla-release", "pi0", "pi0-matched")
NFES = {"resvla-paper": [1, 4], "resvla-release": [1, 4], "pi0": [1, 4, 10], "pi0-matched": [1, 4, 10]}
DEFAULTS = dict(demos_per_task=50, batch_size=128, eval_episodes=2, final_episodes=20)
# Minutes of the budget that do not scale with the step count: collection, calibration, the
# periodic evaluations, the final evaluations still running after the last training ends, and
# the summary. Measured on the reference run (docs/experiments.md) on a shared 2-core machine.
OVERHEAD_MIN = 8.0
CALIBRATION_STEPS, CALIBRATION_WINDOW = 15, 5
MIN_STEPS, MAX_STEPS, STEP_QUANTUM = 200, 50_000, 100
DEFAULT_STEPS = 1400  # the reference run's count (docs/experiments.md): ~20 min on a shared 2-core machine
QUESTION = ("With the same data, network, steps and batch, how does ResVLA (anchored residual flow) compare "
            "with the π0-style flow from noise in closed loop, and at what inference cost per NFE?")


def calibrate(study: presets.Study, dataset: Path, workers: int, progress: bool) -> dict[str, float]:
    """Seconds per training step of each arm, measured as the real runs will go: the real training
    loop, the arms side by side in `workers` processes, after a warm-up window."""

    out = {}
    with tempfile.TemporaryDirectory(prefix="resvla-calibrate-") as tmp:
        jobs = []
        for arm in study.arms:
            cfg = apply_overrides(ex.train_config(study, arm, 0, dataset, Path(tmp) / arm), [
                f"steps={CALIBRATION_STEPS}", "eval.suite=none", "eval.every=0", "eval.at_end=false",
                "checkpoint_every=0", f"log.every={CALIBRATION_WINDOW}"])
            jobs.append(Job(f"calibrate {arm}", ex.train_child, (to_dict(cfg), False), Path(tmp) / f"{arm}.log",
                            CALIBRATION_STEPS, "step", lambda run=Path(cfg.out): (
                                (read_jsonl(run / TRAIN_LOG) or [{"step": 0}])[-1]["step"], {})))
        run_jobs(jobs, workers, progress)
        for arm in study.arms:
            recs = [r for r in read_jsonl(Path(tmp) / arm / TRAIN_LOG) if r["step"] > CALIBRATION_WINDOW]
            out[arm] = statistics.median(1.0 / r["steps_per_s"] for r in recs)
            if progress:
                print(f"  {presets.ARMS[arm].label}: {1000 * out[arm]:.0f} ms per step at batch {study.batch_size} "
                      f"({100 * statistics.mean(r['data_share'] for r in recs):.0f} % waiting for data)", flush=True)
    return out


def fit_steps(step_s: dict[str, float], minutes: float, workers: int, n_runs: int) -> int:
    """Steps that fill the budget less its fixed part, the runs side by side on `workers` processes
    (the slowest arm sets the pace: every arm gets the same steps)."""
    rounds = -(-n_runs // max(1, workers))
    seconds = max(0.0, minutes - OVERHEAD_MIN) * 60 / rounds
    steps = int(seconds / max(step_s.values()) // STEP_QUANTUM * STEP_QUANTUM)
    return max(MIN_STEPS, min(MAX_STEPS, steps))


def parse_overrides(items: list[str]) -> tuple[dict, tuple[str, ...]]:
    """`policy.hidden=128 policy.backbone.width=128 optim.weight_decay=0` (`resvla train`'s names) → the
    nested policy values both policies share, and the other training overrides; checked before any work.
    The old short names (hidden=128) are still read as policy.hidden=128, with a deprecation note."""
    return presets.study_overrides(items, "quickstart")


def _merged(base: dict, extra: dict) -> dict:
    return presets.merged(base, extra)


def make_study(steps: int, args, eval_points: int = 4) -> presets.Study:
    policy, train = parse_overrides(args.overrides)
    arms = parse_arms(args.arms)
    return presets.Study(name="quickstart", suite=args.suite, arms=arms, nfes={a: NFES[a] for a in arms}, seeds=(0,),
                         steps=steps,
                         eval_every=max(1, steps // eval_points), demos_per_task=args.episodes_per_task,
                         batch_size=args.batch_size, eval_episodes=DEFAULTS["eval_episodes"],
                         final_episodes=args.eval_episodes,
                         policy=_merged(presets.CPU_POLICY, policy), train_overrides=train,
                         match_params=False)  # its plain π0-style arm stands beside the explicit pi0-matched one


def parse_arms(text: str | None) -> tuple[str, ...]:
    """`--arms resvla-paper,pi0` → the arms, in the quickstart's order; unknown or missing names in one line."""
    if text is None:
        return ARMS
    names = [a.strip() for a in text.split(",") if a.strip()]
    unknown = [a for a in names if a not in NFES]
    if unknown or not names:
        raise UserError(f"--arms: unknown arm(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(ARMS)}")
    if "pi0-matched" in names and "resvla-paper" not in names:
        raise UserError("--arms: pi0-matched is sized to resvla-paper's parameters; add resvla-paper")
    return tuple(a for a in ARMS if a in names)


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
    for arm, what in (("pi0", "π0-style's"), ("pi0-matched", "π0-style's with ResVLA's parameters")):
        other = row(arm, 10)
        if r4 and other:
            out.append({"name": f"ResVLA success ≥ {what} at equal steps (final, default NFE 4 vs 10)",
                        "value": r4["success"] - other["success"],
                        "text": f"{r4['success']:.3f} vs {other['success']:.3f}",
                        "ok": r4["success"] >= other["success"]})
    labels = [k for k in curves if k.startswith((presets.ARMS["resvla-paper"].label + ",", presets.ARMS["pi0"].label + ","))]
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


class EarlyResults:
    """Prints each final evaluation as it finishes and rewrites OUT/results.md with the rows finished
    so far, so the first arm's result is there long before the last one's (the full report replaces
    the file at the end, with the latency of each policy call timed alone)."""

    def __init__(self, study: presets.Study, out: Path, title: str):
        self.study, self.out, self.title, self.rows = study, out, title, {}
        self.wanted = [(arm, nfe) for arm in study.arms for nfe in study.nfes_for(arm)]

    def __call__(self, job=None) -> None:
        new = []
        for arm, nfe in self.wanted:
            summary = self.out_of(arm, nfe)
            if (arm, nfe) in self.rows or summary is None:
                continue
            self.rows[arm, nfe] = row = {"arm": arm, "label": presets.ARMS[arm].label, "nfe": nfe,
                                         **ex.pooled([summary]), "ms_per_chunk": None}
            new.append(row)
        for r in new:
            tqdm.write(f"result: {r['label']} NFE {r['nfe']}: success {r['success']:.2f} "
                       f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] ({r['successes']}/{r['n']} episodes) → "
                       f"{self.out / 'results.md'}", file=sys.stdout)
        if new:
            sys.stdout.flush()  # a log file's stdout is block-buffered: the line belongs here, not at exit
            self.write()

    def out_of(self, arm: str, nfe) -> dict | None:
        """The finished final evaluation's summary.json (every episode of the study in it), else None."""
        path = ex.eval_dir(self.out, arm, self.study.seeds[0], nfe) / "summary.json"
        try:
            summary = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return summary if summary["overall"]["n"] >= self.study.final_episodes * len(summary["tasks"]) else None

    def write(self) -> None:
        rows = [self.rows[k] for k in self.wanted if k in self.rows]
        waiting = [f"{presets.ARMS[a].label} NFE {n}" for a, n in self.wanted if (a, n) not in self.rows]
        text = [f"# {self.title} (in progress)", "",
                f"The final evaluations finished so far ({len(rows)} of {len(self.wanted)}); still running: "
                f"{', '.join(waiting) or 'none'}. The latency per chunk is timed at the end, when this file is "
                "replaced by the full report.", "", results_table(rows)]
        (self.out / "results.md").write_text("\n".join(text))


def checks_markdown(items: list[dict]) -> str:
    return markdown_table(["goal", "measured", "met"],
                          [[c["name"], c["text"], "yes" if c["ok"] else "no"] for c in items])


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/quickstart", help="output directory (default: runs/quickstart)")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"training steps per policy (default: {DEFAULT_STEPS}, the same on every machine)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="fit the training steps to this time budget for the whole command, after measuring "
                             "a step of each policy, instead of a fixed count (the study then depends on the "
                             "machine's speed)")
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"],
                        help=f"training batch size (default: {DEFAULTS['batch_size']})")
    parser.add_argument("--episodes-per-task", type=int, default=DEFAULTS["demos_per_task"],
                        help=f"scripted demonstrations per MT10 task (default: {DEFAULTS['demos_per_task']})")
    parser.add_argument("--eval-episodes", type=int, default=DEFAULTS["final_episodes"],
                        help=f"final evaluation episodes per task (default: {DEFAULTS['final_episodes']})")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes shared by the trainings and the evaluations: the policies train "
                             "side by side, each evaluation starts when a process is free (default: 2, one per core)")
    parser.add_argument("--arms", default=None, metavar="A,B,...",
                        help=f"policies to train and compare (default: {','.join(ARMS)}: ResVLA with the paper's and "
                             "the release's settings, π0-style, and π0-style with ResVLA's parameter count)")
    parser.add_argument("--suite", default="mt10",
                        help="Meta-World suite or task list to learn (default: mt10; e.g. reach-v3 for a "
                             "quick look)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (a progress line per "
                        "policy every --log-every seconds instead, as when the output goes to a file)")
    parser.add_argument("--log-every", type=float, default=DEFAULT_EVERY_S, metavar="SECONDS",
                        help="seconds between progress lines where no progress bar shows: output to a file or a "
                             f"pipe, or --no-progress (default: {DEFAULT_EVERY_S:g})")
    tc.add_overrides_argument(
        parser, "`resvla train` config overrides shared by every policy, in its names (resvla train --list-keys), "
                "e.g. policy.hidden=128 policy.expert_depth=4 optim.weight_decay=0 (network default: "
                f"{' '.join(presets.flat('policy.', presets.CPU_POLICY))})")


def _plan(args, out: Path, progress: bool) -> presets.Study:
    """The study to run: the saved one on a rerun, else a new one: DEFAULT_STEPS or --steps, or fitted to
    --minutes."""
    saved = out / "study.json"
    if saved.exists():
        data = json.loads(saved.read_text())
        if args.steps is not None and args.steps != data["steps"]:
            raise UserError(f"{out} was planned with {data['steps']} steps; rerun without --steps to resume, "
                            "or choose another --out")
        study = make_study(data["steps"], args)
        print(f"resuming the plan in {saved}: {study.steps} steps per policy", flush=True)
        return presets.load_or_save_study(study, out)
    if args.minutes is None:
        return presets.load_or_save_study(make_study(DEFAULT_STEPS if args.steps is None else args.steps, args), out)
    probe = make_study(MIN_STEPS, args)
    print("\n[0/3] collect the demonstrations and measure a training step of each policy", flush=True)
    data = ex.collect_data(probe, ex.dataset_dir(out), args.workers, progress)
    step_s = calibrate(probe, data, args.workers, progress)
    steps = fit_steps(step_s, args.minutes, args.workers, len(probe.arms))
    print(f"  → {steps} steps per policy fit a {args.minutes:g}-minute budget "
          f"(about {steps * max(step_s.values()) / 60:.1f} min of training)", flush=True)
    study = make_study(steps, args)
    presets.load_or_save_study(study, out)
    (out / "calibration.json").write_text(json.dumps({"step_s": step_s, "minutes": args.minutes}, indent=2) + "\n")
    return study


def run(args: argparse.Namespace) -> int:
    if (args.minutes is not None and args.minutes <= 0) or (args.steps is not None and args.steps < 1) \
            or args.workers < 1 or args.log_every <= 0:
        raise UserError("--minutes, --steps, --workers and --log-every must be positive")
    if args.minutes is not None and args.steps is not None:
        raise UserError("give --steps (a fixed count) or --minutes (steps fitted to a time budget), not both")
    t0 = time.perf_counter()
    out = Path(args.out)
    progress = not args.no_progress
    plan = f"budget {args.minutes:g} min" if args.minutes is not None else \
        f"{DEFAULT_STEPS if args.steps is None else args.steps} steps"
    arms = ", ".join(presets.ARMS[a].label for a in parse_arms(args.arms))
    print(f"resvla quickstart → {out}  ({arms} on {args.suite}, {plan})", flush=True)
    study = _plan(args, out, progress)
    plan_s = time.perf_counter() - t0
    budget_s = args.minutes * 60 if args.minutes is not None else None
    title = f"resvla quickstart: ResVLA vs π0-style on {args.suite}"
    results = ex.run_study(study, out, workers=args.workers, progress=progress, budget_s=budget_s, t0=t0,
                           every_s=args.log_every, on_job_done=EarlyResults(study, out, title))
    results["wall_s"] = {"plan": plan_s, **results["wall_s"], "total": time.perf_counter() - t0}
    results["checks"] = checks(results["rows"], results["curves"])
    report = write_report(results, out, title, QUESTION, report_name="results.md")
    with open(report, "a") as f:
        f.write("## Goals\n\n" + checks_markdown(results["checks"]) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")

    print("\n" + arms_table(results["rows"]))
    print("\n" + results_table(results["rows"]))
    print(checks_markdown(results["checks"]))
    print(f"done in {format_seconds(results['wall_s']['total'])}: {report} · {out / 'results.json'} · "
          + " · ".join(str(out / p) for p in results["plots"].values()), file=sys.stderr)
    return 0
