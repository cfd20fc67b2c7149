"""`resvla compare`: evaluations side by side, with the paired differences their shared episodes allow.

Every `resvla eval` runs the same evaluation seeds for every policy (on LIBERO, the same official
initial states), so two evaluations of one suite share their episodes. Comparing them as
independent samples throws that away: when both policies fail on the same hard episodes, the
difference is much better determined than the two intervals suggest. This command pairs
episodes by (task, seed, perturbation) and gives each policy's success with its Wilson interval
and, against the reference (the first directory), the difference on the shared episodes with
Newcombe's paired interval and the discordant counts behind it.

    resvla compare runs/eval_resvla runs/eval_pi0 runs/eval_pi0_nfe1 --labels "ResVLA,π0,π0 NFE 1" \
        [--json compare.json] [--plot compare.png]

Rates here are pooled over a run's episodes (with equal episodes per task, the mean of the
per-task rates that `eval` prints).

Seeds are the unit of inference. One evaluation directory per arm is one training seed, and every
table says "one seed": its interval is over episodes only, so it says nothing about how another
training run of the same arm would do. With several training seeds per arm, give each arm's
directories together:

    resvla compare --arm ResVLA runs/eval/resvla-paper/seed*/nfe4 --arm π0 runs/eval/pi0/seed*/nfe10

The difference is then the mean over seeds of each arm's success rate on the episodes every run
shares, and its 95 % interval comes from a paired hierarchical bootstrap (`seed_interval`): resample
each arm's seeds, then the shared episodes within them, the same episodes for both arms. It is
"separated" only when that interval excludes 0. The pooled interval (every seed's episodes treated
as independent, Newcombe) is shown beside it: it is what a study that pools seeds would claim, and
it is too narrow when seeds disagree.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from resvla.common.diskerrors import check_writable, disk_errors
from resvla.common.jsonl import read_jsonl_torn
from resvla.common.tables import markdown_table
from resvla.errors import UserError
from resvla.eval.metrics import difference_interval, paired_difference_interval, wilson_interval

EPISODES_FILE = "episodes.jsonl"  # as resvla.eval.evaluate writes it


def _key(record: dict) -> tuple:
    return record["task"], int(record["seed"]), json.dumps(record.get("perturb"), sort_keys=True)


def load(path: str | Path) -> dict[tuple, bool]:
    """One evaluation's outcomes by episode key; a file that is not an evaluation is a UserError."""
    path = Path(path)
    file = path / EPISODES_FILE if path.is_dir() else path
    if not file.is_file():
        raise UserError(f"{path}: no {EPISODES_FILE} here (pass the --out directory of a `resvla eval` run)")
    outcomes: dict[tuple, bool] = {}
    records, torn = read_jsonl_torn(file)
    if torn:  # a run killed mid-write: its last episode is not counted, and the numbers must say so
        print(f"note: {file}: the last line is cut off (a run killed while writing it?); compared without it: "
              f"{len(records)} episodes", file=sys.stderr)
    for i, record in enumerate(records):
        try:
            outcomes[_key(record)] = bool(record["success"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{file}: line {i + 1} is not an episode record ({e})") from None
    if not outcomes:
        raise UserError(f"{file}: no episodes")
    return outcomes


Run = dict[tuple, bool]  # one evaluation (one training seed): outcome by episode key


def seed_interval(a: np.ndarray, b: np.ndarray, reps: int = 4000, seed: int = 0,
                  same_runs: bool = False) -> tuple[float, float]:
    """95 % percentile interval of mean_seeds(rate a) − mean_seeds(rate b) by a paired hierarchical
    bootstrap. `a` (seeds_a, E) and `b` (seeds_b, E) are outcomes on the same E episodes. Each replicate
    draws max(seeds_a, seeds_b) seed slots, each arm's seeds with replacement, then E episodes with
    replacement within each slot, the same episodes for both arms' run in that slot (the pairing).
    `same_runs`: row i of `a` and of `b` are one training run (one policy under two conditions), so a slot
    draws one run for both. Hand-written (scipy.stats.bootstrap resamples one level only); seeded, so a
    table reproduces."""
    rng = np.random.default_rng(seed)
    slots, episodes = max(len(a), len(b)), a.shape[1]
    if same_runs and len(a) != len(b):
        raise ValueError(f"same_runs needs one row per run in both: {len(a)} and {len(b)}")
    sa = rng.integers(0, len(a), (reps, slots))
    sb = sa if same_runs else rng.integers(0, len(b), (reps, slots))
    e = rng.integers(0, episodes, (reps, slots, episodes))
    diff = (a[sa[..., None], e].mean(-1) - b[sb[..., None], e].mean(-1)).mean(-1)  # (reps,)
    lo, hi = np.percentile(diff, [2.5, 97.5])
    return float(lo), float(hi)


def _why_unshared(ref_label: str, ref: list[Run], label: str, other: list[Run]) -> str:
    """Episodes pair only under the same perturbation: say so when that, not the seeds, is what differs."""
    conditions = [{k[2] for r in runs for k in r} for runs in (ref, other)]
    episodes = [{k[:2] for r in runs for k in r} for runs in (ref, other)]
    if episodes[0] & episodes[1] and not conditions[0] & conditions[1]:
        names = [", ".join(sorted("unperturbed" if c == "null" else str(json.loads(c)) for c in cs)) for cs in conditions]
        return (f"{ref_label} ({names[0]}) and {label} ({names[1]}) share their seeds but not a perturbation: "
                "compare pairs policies under one condition; a policy's change under a perturbation is in "
                "`resvla robustness`'s table")
    return f"{ref_label} and {label} share no episode (task, seed): evaluate both on the same suite and seeds"


def arm_difference(label: str, ref: list[Run], other: list[Run], ref_label: str) -> dict:
    """ref − other on the episodes every run of both arms shares: one seed each, Newcombe's paired interval
    over episodes; several, the seed interval (`seed_interval`), with the pooled one beside it."""
    shared = sorted(set.intersection(*(set(r) for r in ref + other)))
    if not shared:
        raise UserError(_why_unshared(ref_label, ref, label, other))
    a = np.array([[r[s] for s in shared] for r in ref], dtype=float)
    b = np.array([[r[s] for s in shared] for r in other], dtype=float)
    out = {"label": label, "n": len(shared), "seeds": [len(ref), len(other)],
           "difference": float(a.mean() - b.mean()), "per_seed": [a.mean(1).tolist(), b.mean(1).tolist()]}
    if len(ref) == len(other) == 1:
        lo, hi = paired_difference_interval(a[0].astype(bool).tolist(), b[0].astype(bool).tolist())
        out.update(interval="one seed: paired Newcombe over episodes", only_reference=int(((a[0] > b[0])).sum()),
                   only_other=int((b[0] > a[0]).sum()))
    else:
        lo, hi = seed_interval(a, b)
        k_a, k_b = int(a.sum()), int(b.sum())
        plo, phi = difference_interval(k_a, a.size, k_b, b.size)
        out.update(interval="seeds: paired hierarchical bootstrap", only_reference=None, only_other=None,
                   pooled_ci_low=plo, pooled_ci_high=phi, pooled_separated=plo > 0 or phi < 0)
    out.update(ci_low=lo, ci_high=hi, separated=lo > 0 or hi < 0)
    return out


def compare(runs: list[Run | list[Run]], labels: list[str]) -> dict:
    """Per arm (one run, or a list of runs: its training seeds): its rate on all its episodes; against
    runs[0]: the difference on the shared episodes (see `arm_difference`)."""
    arms = [r if isinstance(r, list) else [r] for r in runs]
    rows, diffs = [], []
    for label, seeds in zip(labels, arms):
        k, n = sum(sum(r.values()) for r in seeds), sum(len(r) for r in seeds)
        lo, hi = wilson_interval(k, n)
        rows.append({"label": label, "successes": k, "n": n, "rate": k / n, "ci_low": lo, "ci_high": hi,
                     "seeds": len(seeds), "seed_rates": [sum(r.values()) / len(r) for r in seeds]})
    for label, seeds in zip(labels[1:], arms[1:]):
        diffs.append(arm_difference(label, arms[0], seeds, labels[0]))
    return {"reference": labels[0], "rows": rows, "differences": diffs}


def _seeds(n: int) -> str:
    return "one seed" if n == 1 else f"{n} seeds"


def to_markdown(result: dict) -> str:
    table = markdown_table(
        ["policy", "success [95 % Wilson]", "episodes", "seeds", "per seed"],
        [[r["label"], f"{r['rate']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]", f"{r['successes']}/{r['n']}",
          _seeds(r.get("seeds", 1)), " · ".join(f"{x:.2f}" for x in r.get("seed_rates", [r["rate"]]))]
         for r in result["rows"]], align="lrrll")
    if not result["differences"]:
        return table
    ref = result["reference"]
    if all(d["seeds"] == [1, 1] for d in result["differences"]):
        diffs = markdown_table(
            [f"{ref} − …", "difference [95 % paired Newcombe]", "shared episodes",
             f"only {ref} succeeds", "only the other succeeds", "separated", "seeds"],
            [[d["label"], f"{d['difference']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]", d["n"],
              d["only_reference"], d["only_other"], "yes" if d["separated"] else "no", "one seed"]
             for d in result["differences"]], align="lrrrrll")
        return f"{table}\n{diffs}\nOne training seed per arm: the intervals are over episodes, not over training runs.\n"

    def pooled(d):
        if "pooled_ci_low" not in d:
            return "–"
        return f"[{d['pooled_ci_low']:+.3f}, {d['pooled_ci_high']:+.3f}]" + (" separated" if d["pooled_separated"]
                                                                             else "")
    diffs = markdown_table(
        [f"{ref} − …", "difference [95 % over seeds]", "seeds", "shared episodes",
         "pooled as if independent [Newcombe]", "separated"],
        [[d["label"], f"{d['difference']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]",
          " vs ".join(_seeds(n) for n in d["seeds"]), d["n"], pooled(d), "yes" if d["separated"] else "no"]
         for d in result["differences"]], align="lrrrll")
    return (f"{table}\n{diffs}\nDifference: mean over seeds of each arm's rate on the shared episodes; interval: paired "
            "hierarchical bootstrap (seeds, then episodes; one seed per arm: paired Newcombe over episodes). "
            "Separated: that interval excludes 0.\n")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("runs", nargs="*", metavar="EVAL_DIR",
                        help="`resvla eval --out` directories (or their episodes.jsonl), one training seed per arm; "
                             "the first is the reference")
    parser.add_argument("--arm", dest="arms", action="append", nargs="+", metavar="LABEL EVAL_DIR",
                        help="an arm with several training seeds: its label, then one evaluation directory per seed "
                             "(repeat per arm; the first is the reference), e.g. --arm ResVLA runs/eval/r/seed*/nfe4")
    parser.add_argument("--labels", default=None, help="comma-separated names, one per EVAL_DIR (default: the directory names)")
    parser.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="also write the result as JSON")
    parser.add_argument("--plot", default=None, metavar="FILE.png", help="also draw the success rates with their intervals")
    parser.add_argument("--title", default="Success", help="the plot's title")


def arm_groups(runs: list[str], arms: list[list[str]] | None, labels: str | None) -> tuple[list[str], list[list[str]]]:
    """(labels, evaluation directories per arm) from EVAL_DIR... (one seed per arm) or --arm LABEL DIR... groups."""
    if runs and arms:
        raise UserError("give either EVAL_DIR ... (one seed per arm) or --arm LABEL EVAL_DIR ... groups, not both")
    if arms:
        short = [a[0] for a in arms if len(a) < 2]
        if short:
            raise UserError(f"--arm {short[0]}: give the arm's label, then at least one evaluation directory")
        if labels:
            raise UserError("--labels names EVAL_DIR arguments; an --arm group carries its own label")
        return [a[0] for a in arms], [a[1:] for a in arms]
    if not runs:
        raise UserError("nothing to compare: give evaluation directories (or --arm LABEL EVAL_DIR ... groups)")
    names = labels.split(",") if labels else [Path(p).name for p in runs]
    if len(names) != len(runs):
        raise UserError(f"--labels names {len(names)} policies for {len(runs)} evaluation directories")
    return names, [[p] for p in runs]


def check_plot_format(path: str) -> None:
    """Refuse, before any work, a --plot name whose suffix matplotlib cannot write (savefig raises only after the
    comparison and the --json are done). No suffix is matplotlib's default format (png)."""
    from matplotlib.backend_bases import FigureCanvasBase

    suffix = Path(path).suffix.lower().lstrip(".")
    formats = FigureCanvasBase.get_supported_filetypes()
    if suffix and suffix not in formats:
        raise UserError(f"--plot {path}: matplotlib cannot write .{suffix} files; "
                        f"name one of {', '.join(sorted(formats))} (e.g. compare.png)")


def run(args: argparse.Namespace) -> int:
    labels, groups = arm_groups(args.runs, getattr(args, "arms", None), args.labels)
    if args.plot:
        check_plot_format(args.plot)
    for option, path in (("--json", args.json_out), ("--plot", args.plot)):
        if path:
            check_writable(path, option)  # before anything is written: a bad path refuses the whole command
    result = compare([[load(p) for p in group] for group in groups], labels)
    print(to_markdown(result))
    if args.json_out:
        with disk_errors(f"writing --json {args.json_out}", kept="the table above is complete"):
            Path(args.json_out).write_text(json.dumps(result, indent=2) + "\n")
    if args.plot:
        from resvla.common.plots import bar_figure

        with disk_errors(f"writing --plot {args.plot}", kept="the table above is complete"):
            bar_figure([{**r, "success": r["rate"]} for r in result["rows"]], args.plot, title=args.title)
    return 0
