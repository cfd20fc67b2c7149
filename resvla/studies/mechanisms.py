"""The mechanisms study (docs/mechanisms.md): every variant on a clean task and on its obstacle
twin, where demonstrations go round an obstacle by one of two routes and their mean collides.

    resvla mechanisms --out runs/mechanisms            # ≈ 1 h on 2 cores (3 seeds)
    resvla mechanisms --out runs/mech-small --seeds 1 --steps 500

Arms: ResVLA (paper preset), π0-style, regression, anchor-only, resvla-fullband (ResVLA without the
DCT split; the arm was named cocos, and study folders begun under that name resume) and mip (two-step
regression). The clean suite is `reach-v3`, the obstacle suite
`mw-obstacle/reach-post` (the same reach task with a cup-shaped post between start and goal;
resvla/envs/metaworld/obstacle.py). Each suite is one `presets.Study` run by experiment.py's own
pipeline (collect → train with periodic evaluation → final evaluation at NFE 1, 2, 4, 10 for the
flow arms), so it resumes the same way; OUT/<suite>/report.md is that study's report and
OUT/report.md adds paired differences (ResVLA − each arm at the same NFE; each arm obstacle − clean).
Every difference is over training seeds (`resvla compare`'s paired hierarchical bootstrap on the
episodes: eval/compare.py), "separated" only when that interval excludes 0; the pooled interval
(episodes as if independent) stands beside it. π0-style, regression and MIP have their expert sized to
ResVLA's trainable parameters (policy/match.py, the study default); anchor-only and resvla-fullband keep
the shared network.

A σ sweep of ResVLA's source (`--sigmas 0.05,0.3`) is a study setting, not a variant: one more
obstacle-suite study per σ, ResVLA only, with `policy.source_sigma=σ`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from resvla.envs.seeds import split_and_index
from resvla.errors import UserError
from resvla.eval import compare
from resvla.studies import experiment, presets
from resvla.studies.presets import ARMS, Study
from resvla.studies.report import arms_table, write_report

MECHANISM_ARMS = ("resvla-paper", "pi0", "regression", "anchor-only", "resvla-fullband", "mip")
SUITES = {"clean": "reach-v3", "obstacle": "mw-obstacle/reach-post"}
NFES = [1, 2, 4, 10]
REFERENCE = "resvla-paper"
QUESTION = ("Where does a condition-dependent source help: on clean demonstrations, and on an obstacle "
            "task whose two routes average into a collision? Which variants keep their success at NFE 1?")


@dataclass
class Settings:
    seeds: int = 3
    steps: int = 1500
    batch_size: int = 64
    demos_per_task: int = 25
    eval_every: int = 500
    eval_episodes: int = 5  # per task, at each periodic evaluation
    final_episodes: int = 10  # per task per seed, at each (arm, NFE)
    arms: tuple[str, ...] = MECHANISM_ARMS
    suites: dict[str, str] = field(default_factory=lambda: dict(SUITES))
    nfes: list[int] = field(default_factory=lambda: list(NFES))
    sigmas: tuple[float, ...] = ()


def build_studies(s: Settings) -> dict[str, Study]:
    """label → Study: one per suite, then one per σ of the sweep (obstacle suite, ResVLA only)."""
    arms = tuple(presets.OLD_ARM_NAMES.get(a, a) for a in s.arms)  # `--arms cocos` still names its arm
    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        raise UserError(f"unknown arm(s) {unknown}; choose from {', '.join(ARMS)}")
    if s.seeds < 1 or s.steps < 1:
        raise UserError("--seeds and --steps must be ≥ 1")
    common = dict(seeds=tuple(range(s.seeds)), steps=s.steps, batch_size=s.batch_size,
                  demos_per_task=s.demos_per_task, eval_every=min(s.eval_every, s.steps),
                  eval_episodes=s.eval_episodes, final_episodes=s.final_episodes)
    studies = {label: Study(name=f"mechanisms-{label}", suite=suite, arms=arms,
                            nfes={a: list(s.nfes) for a in arms}, **common)
               for label, suite in s.suites.items()}
    if s.sigmas:
        if "obstacle" not in s.suites:
            raise UserError("the σ sweep runs on the obstacle suite")
        for sigma in s.sigmas:
            studies[f"obstacle-sigma{sigma:g}"] = Study(
                name=f"mechanisms-obstacle-sigma{sigma:g}", suite=s.suites["obstacle"], arms=(REFERENCE,),
                nfes={REFERENCE: list(s.nfes)}, train_overrides=(f"policy.source_sigma={sigma}",), **common)
    return studies


# ---- paired differences -----------------------------------------------------------------------


def _row(rows: list[dict], arm: str, nfe: int | None) -> dict | None:
    """The row of `arm` at `nfe` (a single-pass arm has one row, whatever the NFE)."""
    mine = [r for r in rows if r["arm"] == arm]
    if len(mine) == 1 and mine[0]["nfe"] is None:
        return mine[0]
    return next((r for r in mine if r["nfe"] == nfe), None)


Runs = Callable[[dict], list]  # a row → its per-seed episode outcomes (compare.Run each)


def eval_runs(where: Path, seeds) -> Runs:
    """A row of the study in `where` → one `compare.load` per training seed (its final evaluation)."""
    def runs(row: dict) -> list:
        nfe = row["nfe"] if experiment.VARIANTS[ARMS[row["arm"]].variant].flow else None
        return [compare.load(experiment.eval_dir(where, row["arm"], s, nfe)) for s in seeds]
    return runs


def by_episode_seed(runs: list) -> list:
    """Outcomes keyed by (evaluation episode index, perturbation) alone, so two suites' episodes pair up. An
    evaluation seed hashes its task's name (envs/seeds.py), so the suites share no seed; what they share is the
    index the seed encodes. The two suites' episodes are independent draws: the index only lines them up for
    the bootstrap (their covariance is 0 in expectation)."""
    return [{(split_and_index(k[1]), *k[2:]): v for k, v in r.items()} for r in runs]


def difference(a: dict, b: dict, runs_a: list, runs_b: list) -> dict:
    """a − b over training seeds (compare.arm_difference: the mean over seeds on the shared episodes, a
    paired hierarchical bootstrap interval, the pooled one beside it), and the per-seed differences."""
    d = compare.arm_difference(b["label"], runs_a, runs_b, a["label"])
    per_seed = [x - y for x, y in zip(*d["per_seed"])] if len(runs_a) == len(runs_b) else []
    return {"diff": d["difference"], "ci_low": d["ci_low"], "ci_high": d["ci_high"], "separated": d["separated"],
            "seeds": d["seeds"], "pooled_ci_low": d.get("pooled_ci_low"), "pooled_ci_high": d.get("pooled_ci_high"),
            "per_seed": per_seed, "seeds_positive": sum(x > 0 for x in per_seed),
            "seeds_negative": sum(x < 0 for x in per_seed)}


def paired_differences(rows: list[dict], nfes: list[int], runs: Runs, reference: str = REFERENCE) -> list[dict]:
    """reference − every other arm, at each NFE (single-pass arms compared at every NFE)."""
    out = []
    for nfe in nfes:
        ref = _row(rows, reference, nfe)
        if ref is None:
            continue
        for arm in dict.fromkeys(r["arm"] for r in rows):
            other = _row(rows, arm, nfe)
            if arm == reference or other is None:
                continue
            out.append({"nfe": nfe, "a": reference, "b": arm, "label": f"{ref['label']} − {other['label']}",
                        **difference(ref, other, runs(ref), runs(other))})
    return out


def suite_drops(clean: list[dict], obstacle: list[dict], clean_runs: Runs, obstacle_runs: Runs) -> list[dict]:
    """obstacle − clean for every arm and NFE both suites have (episodes paired by evaluation seed)."""
    out = []
    for r in obstacle:
        c = _row(clean, r["arm"], r["nfe"])
        if c is not None:
            out.append({"arm": r["arm"], "label": r["label"], "nfe": r["nfe"],
                        **difference(r, c, by_episode_seed(obstacle_runs(r)), by_episode_seed(clean_runs(c)))})
    return out


# ---- the report -------------------------------------------------------------------------------


def _cell(d: dict) -> str:
    if d["seeds"] == [1, 1]:
        return f"{d['diff']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}] (one seed)"
    seeds = f"{d['seeds_positive']}+/{d['seeds_negative']}− seeds" if d["per_seed"] else "seeds"
    pooled = f"; pooled [{d['pooled_ci_low']:+.2f}, {d['pooled_ci_high']:+.2f}]" if d.get("pooled_ci_low") is not None \
        else ""
    return f"{d['diff']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]{'*' if d['separated'] else ''} ({seeds}{pooled})"


INTERVALS = ("Difference of the mean over training seeds; brackets: 95 % paired hierarchical bootstrap over seeds, "
             "then episodes (`resvla compare --arm`), * where it excludes 0 (separated); then the seeds on which it "
             "is positive / negative, and the interval the seeds' episodes pooled as if independent would give. "
             "With one seed per arm the interval is over episodes only (paired Newcombe) and says \"one seed\".")


def write_summary(results: dict[str, dict], settings: Settings, out: Path) -> Path:
    from resvla.common.tables import markdown_table
    from resvla.studies.report import results_table

    lines = ["# Mechanisms study", "", f"**Question.** {QUESTION}", "",
             f"Settings: {json.dumps({k: v for k, v in vars(settings).items()}, default=list)}", ""]
    summary: dict = {"settings": vars(settings), "suites": {}}
    seeds = range(settings.seeds)
    runs = {label: eval_runs(out / label, seeds) for label in results}
    lines += ["## Trainable parameters", "", arms_table(next(iter(results.values()))["rows"]), "",
              INTERVALS, ""] if results else []
    for label, res in results.items():
        lines += [f"## {label}: `{res['study']['suite']}`", "", results_table(res["rows"]), "",
                  f"Report with learning curves and plots: [{label}/report.md]({label}/report.md)", ""]
        pairs = paired_differences(res["rows"], settings.nfes, runs[label])
        summary["suites"][label] = {"rows": res["rows"], "paired": pairs}
        if pairs:
            lines += [f"Paired differences ({label}), over training seeds:", "",
                      markdown_table(["NFE", "difference", "value"],
                                     [[p["nfe"], p["label"], _cell(p)] for p in pairs], "rll"), ""]
    if "clean" in results and "obstacle" in results:
        drops = suite_drops(results["clean"]["rows"], results["obstacle"]["rows"], runs["clean"], runs["obstacle"])
        summary["obstacle_minus_clean"] = drops
        lines += ["## Obstacle − clean, per arm", "",
                  markdown_table(["arm", "NFE", "obstacle − clean"],
                                 [[d["label"], d["nfe"] if d["nfe"] is not None else "–", _cell(d)] for d in drops],
                                 "lrl"), ""]
    for label, res in results.items():
        wall = res.get("wall_s", {}).get("total")
        if wall is not None:
            lines.append(f"- {label}: wall time of this invocation {wall / 60:.1f} min")
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=list) + "\n")
    return report


def run_mechanisms(settings: Settings, out: Path, workers: int = 2, progress: bool = True) -> dict[str, dict]:
    results = {}
    for label, study in build_studies(settings).items():
        where = out / label
        presets.load_or_save_study(study, where)
        print(f"\n=== {label}: {study.suite} ===", flush=True)
        res = experiment.run_study(study, where, workers=workers, progress=progress)
        write_report(res, where, f"Mechanisms: {label} ({study.suite})", QUESTION)
        results[label] = res
    write_summary(results, settings, out)
    return results


def configure(p: argparse.ArgumentParser) -> None:
    d = Settings()
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = __doc__
    p.add_argument("--out", default="runs/mechanisms", help="output directory (a rerun resumes)")
    p.add_argument("--seeds", type=int, default=d.seeds, help=f"training seeds per arm (default {d.seeds})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps per run (default {d.steps})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"(default {d.batch_size})")
    p.add_argument("--demos-per-task", type=int, default=d.demos_per_task, help=f"(default {d.demos_per_task})")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="steps between periodic evaluations")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="per periodic evaluation")
    p.add_argument("--final-episodes", type=int, default=d.final_episodes, help="per seed, arm and NFE")
    p.add_argument("--arms", default=",".join(d.arms), help="comma list of arms")
    p.add_argument("--suites", default=",".join(d.suites), help="which of clean, obstacle")
    p.add_argument("--nfes", default=",".join(map(str, d.nfes)), help="NFEs of the final evaluation")
    p.add_argument("--sigmas", default="", help="ResVLA source σ values for the sweep (obstacle suite)")
    p.add_argument("--workers", type=int, default=2, help="parallel trainings/evaluations")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(a: argparse.Namespace) -> int:
    try:
        suites = {k: SUITES[k] for k in a.suites.split(",") if k}
    except KeyError as e:
        raise UserError(f"unknown suite {e}; choose clean, obstacle") from e
    try:
        nfes, sigmas = [int(x) for x in a.nfes.split(",") if x], tuple(float(x) for x in a.sigmas.split(",") if x)
    except ValueError as e:
        raise UserError(f"--nfes takes integers and --sigmas numbers, comma-separated ({e})") from None
    s = Settings(seeds=a.seeds, steps=a.steps, batch_size=a.batch_size, demos_per_task=a.demos_per_task,
                 eval_every=a.eval_every, eval_episodes=a.eval_episodes, final_episodes=a.final_episodes,
                 arms=tuple(x for x in a.arms.split(",") if x), suites=suites, nfes=nfes, sigmas=sigmas)
    out = Path(a.out)
    run_mechanisms(s, out, workers=a.workers, progress=not a.no_progress)
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    return 0
