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
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resvla.common.jsonl import read_jsonl
from resvla.common.tables import markdown_table
from resvla.errors import UserError
from resvla.eval.metrics import paired_difference_interval, wilson_interval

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
    for i, record in enumerate(read_jsonl(file)):
        try:
            outcomes[_key(record)] = bool(record["success"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{file}: line {i + 1} is not an episode record ({e})") from None
    if not outcomes:
        raise UserError(f"{file}: no episodes")
    return outcomes


def compare(runs: list[dict[tuple, bool]], labels: list[str]) -> dict:
    """Per run: its rate on all its episodes; against runs[0]: the paired difference on the shared ones."""
    rows, diffs = [], []
    for label, run in zip(labels, runs):
        k, n = sum(run.values()), len(run)
        lo, hi = wilson_interval(k, n)
        rows.append({"label": label, "successes": k, "n": n, "rate": k / n, "ci_low": lo, "ci_high": hi})
    ref = runs[0]
    for label, run in zip(labels[1:], runs[1:]):
        shared = sorted(set(ref) & set(run))
        if not shared:
            raise UserError(f"{labels[0]} and {label} share no episode (task, seed): evaluate both on the same suite and seeds")
        a, b = [ref[s] for s in shared], [run[s] for s in shared]
        lo, hi = paired_difference_interval(a, b)
        diffs.append({
            "label": label, "n": len(shared), "difference": (sum(a) - sum(b)) / len(shared), "ci_low": lo,
            "ci_high": hi, "only_reference": sum(x and not y for x, y in zip(a, b)),
            "only_other": sum(y and not x for x, y in zip(a, b)), "separated": lo > 0 or hi < 0,
        })
    return {"reference": labels[0], "rows": rows, "differences": diffs}


def to_markdown(result: dict) -> str:
    table = markdown_table(
        ["policy", "success [95 % Wilson]", "episodes"],
        [[r["label"], f"{r['rate']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]", f"{r['successes']}/{r['n']}"]
         for r in result["rows"]], align="lrr")
    if not result["differences"]:
        return table
    ref = result["reference"]
    diffs = markdown_table(
        [f"{ref} − …", "difference [95 % paired Newcombe]", "shared episodes",
         f"only {ref} succeeds", "only the other succeeds", "separated"],
        [[d["label"], f"{d['difference']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]", d["n"],
          d["only_reference"], d["only_other"], "yes" if d["separated"] else "no"]
         for d in result["differences"]], align="lrrrrl")
    return f"{table}\n{diffs}"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("runs", nargs="+", metavar="EVAL_DIR",
                        help="`resvla eval --out` directories (or their episodes.jsonl); the first is the reference")
    parser.add_argument("--labels", default=None, help="comma-separated names, one per EVAL_DIR (default: the directory names)")
    parser.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="also write the result as JSON")
    parser.add_argument("--plot", default=None, metavar="FILE.png", help="also draw the success rates with their intervals")
    parser.add_argument("--title", default="Success", help="the plot's title")


def run(args: argparse.Namespace) -> int:
    labels = args.labels.split(",") if args.labels else [Path(p).name for p in args.runs]
    if len(labels) != len(args.runs):
        raise UserError(f"--labels names {len(labels)} policies for {len(args.runs)} evaluation directories")
    result = compare([load(p) for p in args.runs], labels)
    print(to_markdown(result))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2) + "\n")
    if args.plot:
        from resvla.studies.plots import bar_figure

        bar_figure([{**r, "success": r["rate"]} for r in result["rows"]], args.plot, title=args.title)
    return 0
