"""`resvla robustness-seeds`: the robustness table over training seeds, from finished `resvla robustness` runs.

    resvla robustness-seeds --arm ResVLA rob_s0/run_resvla_s0 rob_s1/run_resvla_s1 rob_s2/run_resvla_s2 \\
        --arm π0 rob_s0/run_pi0_s0 rob_s1/run_pi0_s1 rob_s2/run_pi0_s2 --out rob_seeds

Runs nothing. Each directory is one policy's folder of a robustness study (its OUT/<policy>/, holding one
evaluation per condition: none/, camera=3/, …) and stands for one training seed of its arm. For every
condition that each run holds, finished (the others are named and left out):

* each arm's success, the mean over its seeds, with every seed's rate beside it;
* its change vs unperturbed: the mean over seeds of (perturbed − unperturbed) on the episodes all its runs
  share, in points, with a 95 % interval from a paired hierarchical bootstrap that draws training runs, then
  episodes, an episode's perturbed and unperturbed outcomes staying together (`compare.seed_interval`);
* against the first arm, the difference under that condition (`resvla compare`'s: over seeds when an arm has
  several, paired Newcombe over episodes when each has one).

The seed is the unit: `resvla robustness` on one checkpoint gives intervals over episodes, which say nothing
about another training run; this table's intervals resample the training runs too, so with two or three
seeds they are wide, and that is what they should be. The same checkpoint given twice is refused.
OUT/robustness_seeds.md, .json and .png hold the table, the numbers and the plot (bars: the mean over seeds;
dots: one seed each).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from resvla.common.diskerrors import check_writable, disk_errors
from resvla.common.tables import markdown_table
from resvla.errors import UserError
from resvla.eval import compare as cmp
from resvla.eval.metrics import paired_difference_interval
from resvla.studies.robustness import BASELINE

TABLE_FILE, RESULTS_FILE, PLOT_FILE = "robustness_seeds.md", "robustness_seeds.json", "robustness_seeds.png"
# as resvla.eval.summary writes it, after the last episode (not imported from there: that module pulls in every
# simulator, 0.7 s of start-up for a command that reads files)
SUMMARY_FILE = "summary.json"
Cells = dict[str, cmp.Run]  # one training run: condition name → its evaluation's outcomes


def load_run(path: str | Path) -> Cells:
    """A robustness study's policy folder: its condition directories' outcomes, by condition name."""
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"{path}: not a directory (give a robustness study's policy folder, e.g. OUT/run_resvla)")
    found = [d for d in sorted(path.iterdir()) if (d / cmp.EPISODES_FILE).is_file()]
    # `resvla eval` writes its summary when the last episode is in: without it the cell is still running, or
    # was stopped, and its rate would be over fewer episodes than its neighbours'.
    finished = [d for d in found if (d / SUMMARY_FILE).is_file()]
    for d in sorted(set(found) - set(finished)):
        print(f"note: {d}: no {SUMMARY_FILE} (still running, or stopped): left out", file=sys.stderr)
    cells = {d.name: cmp.load(d) for d in finished}
    if not found:
        raise UserError(f"{path}: no condition here holds a {cmp.EPISODES_FILE} (give the folder of one policy "
                        "inside a `resvla robustness --out` directory, e.g. OUT/run_resvla)")
    if BASELINE not in cells:
        if (path / BASELINE).is_dir():
            raise UserError(f"{path / BASELINE}: the unperturbed cell is not finished (no {SUMMARY_FILE})")
        raise UserError(f"{path}: no unperturbed cell ({BASELINE}/): the changes are measured against it")
    return cells


def _policy_id(path: Path) -> str | None:
    """The checkpoint identity its evaluations recorded (`resvla eval`'s `policy` field)."""
    for line in (path / BASELINE / cmp.EPISODES_FILE).read_text().splitlines()[:1]:
        return json.loads(line).get("policy")
    return None


def check_distinct(arms: dict[str, list[Path]]) -> None:
    """Refuse one checkpoint counted as two training seeds (of one arm or of two)."""
    seen: dict[str, str] = {}
    for label, paths in arms.items():
        for p in paths:
            pid = _policy_id(p)
            if pid is not None and pid in seen:
                raise UserError(f"{p} evaluates the same checkpoint ({pid}) as {seen[pid]}: each directory must be "
                                "another training run (the seed is the unit)")
            if pid is not None:
                seen[pid] = f"{p} ({label})"


def _order(conds: set[str]) -> list[str]:
    """Unperturbed first, then the study axes in `resvla robustness`'s order, then anything else by name."""
    from resvla.envs.perturb import STUDY_AXES

    def key(c: str):
        axis = c.split("=")[0]
        return (c != BASELINE, STUDY_AXES.index(axis) if axis in STUDY_AXES else len(STUDY_AXES), c)
    return sorted(conds, key=key)


def _by_episode(run: cmp.Run) -> dict[tuple, bool]:
    """Outcomes keyed by (task, evaluation seed) alone, so one policy's perturbed and unperturbed episodes pair."""
    return {k[:2]: v for k, v in run.items()}


def change(runs: list[Cells], cond: str) -> dict:
    """One arm's perturbed − unperturbed success, mean over its runs, on the episodes every run has in both."""
    pert = [_by_episode(r[cond]) for r in runs]
    base = [_by_episode(r[BASELINE]) for r in runs]
    shared = sorted(set.intersection(*(set(x) for x in pert + base)))
    if not shared:
        raise UserError(f"{cond}: its episodes and the unperturbed ones share no (task, seed): "
                        "were they run with other --seed-offset or --episodes-per-task?")
    a = np.array([[x[s] for s in shared] for x in pert], dtype=float)
    b = np.array([[x[s] for s in shared] for x in base], dtype=float)
    if len(runs) == 1:
        lo, hi = paired_difference_interval(a[0].astype(bool).tolist(), b[0].astype(bool).tolist())
    else:
        lo, hi = cmp.seed_interval(a, b, same_runs=True)
    return {"n": len(shared), "delta": float(a.mean() - b.mean()), "ci_low": lo, "ci_high": hi,
            "per_seed": (a.mean(1) - b.mean(1)).tolist()}


def table(arms: dict[str, list[Cells]]) -> dict:
    """The numbers: per condition every run holds, each arm's rate and change, and each arm against the first."""
    labels = list(arms)
    held = [set(r) for runs in arms.values() for r in runs]
    conds = _order(set.intersection(*held))
    left_out = sorted(set.union(*held) - set(conds))
    rows = []
    for cond in conds:
        row: dict = {"condition": cond, "arms": {}, "vs_first": []}
        for label, runs in arms.items():
            rates = [sum(r[cond].values()) / len(r[cond]) for r in runs]
            entry = {"seeds": len(runs), "seed_rates": rates, "rate": float(np.mean(rates)),
                     "episodes": [len(r[cond]) for r in runs]}
            if cond != BASELINE:
                entry["change"] = change(runs, cond)
            row["arms"][label] = entry
        ref = [r[cond] for r in arms[labels[0]]]
        for label in labels[1:]:
            row["vs_first"].append(cmp.arm_difference(label, ref, [r[cond] for r in arms[label]], labels[0]))
        rows.append(row)
    perturbed = [r for r in rows if r["condition"] != BASELINE]
    # the table's summary line, kept with the numbers: each arm's mean success and change over the perturbed rows
    mean = {label: {"rate": float(np.mean([r["arms"][label]["rate"] for r in perturbed])),
                    "change": float(np.mean([r["arms"][label]["change"]["delta"] for r in perturbed]))}
            for label in labels} if perturbed else {}
    return {"arms": labels, "seeds": {k: len(v) for k, v in arms.items()}, "rows": rows,
            "mean_perturbed": mean, "left_out": left_out}


def _seeds(rates: list[float]) -> str:
    return " · ".join(f"{x:.2f}" for x in rates)


def _points(d: dict) -> str:
    return f"{100 * d['delta']:+.0f} [{100 * d['ci_low']:+.0f}, {100 * d['ci_high']:+.0f}]"


def to_markdown(result: dict) -> str:
    labels, rows = result["arms"], result["rows"]
    first = labels[0]
    head = ["condition"]
    for label in labels:
        head += [f"{label} success (per seed)", f"{label} Δ (points)"]
    head += [f"{first} − {label}" for label in labels[1:]]
    body = []
    for row in rows:
        cells = ["**unperturbed**" if row["condition"] == BASELINE else f"`{row['condition']}`"]
        for label in labels:
            e = row["arms"][label]
            cells += [f"{e['rate']:.2f} ({_seeds(e['seed_rates'])})", _points(e["change"]) if "change" in e else "–"]
        for d in row["vs_first"]:
            cells.append(f"{d['difference']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"
                         + (" **separated**" if d["separated"] else ""))
        body.append(cells)
    if result["mean_perturbed"]:
        cells = ["**mean over the perturbed rows**"]
        for label in labels:
            m = result["mean_perturbed"][label]
            cells += [f"{m['rate']:.2f}", f"{100 * m['change']:+.0f}"]
        cells += [""] * (len(labels) - 1)
        body.append(cells)
    seeds = ", ".join(f"{k} {v}" for k, v in result["seeds"].items())
    lines = [f"# Robustness over training seeds ({seeds})", "",
             "Success: the mean over training seeds (each seed's rate in brackets). Δ: perturbed − unperturbed, "
             "mean over seeds, in points. Intervals 95 %: with several seeds a paired hierarchical bootstrap over "
             "training runs, then episodes; with one seed, paired Newcombe over episodes. Separated: the "
             "interval excludes 0.", "",
             markdown_table(head, body, "l" + "rr" * len(labels) + "r" * (len(labels) - 1))]
    if result["left_out"]:
        lines += ["", f"Left out (not held by every run): {', '.join(result['left_out'])}."]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: str | Path | None = None, title: str | None = None):
    """Grouped bars (mean over seeds per condition and arm), one dot per seed, dashed: each arm unperturbed."""
    from matplotlib.figure import Figure

    from resvla.common.plots import colour  # chooses the Agg backend

    labels, rows = result["arms"], result["rows"]
    width = 0.8 / len(labels)
    fig = Figure(figsize=(max(6.4, 0.8 * len(rows) * len(labels) + 1.5), 4.4), layout="constrained")
    ax = fig.add_subplot()
    for j, label in enumerate(labels):
        xs = [i + (j - (len(labels) - 1) / 2) * width for i in range(len(rows))]
        ax.bar(xs, [r["arms"][label]["rate"] for r in rows], width=width * 0.95, color=colour(j), alpha=0.8,
               label=f"{label} (mean of {result['seeds'][label]} seeds)")
        for x, r in zip(xs, rows):
            rates = r["arms"][label]["seed_rates"]
            ax.plot([x] * len(rates), rates, "o", color="black", ms=3.5, alpha=0.8)
        if rows and rows[0]["condition"] == BASELINE:
            ax.axhline(rows[0]["arms"][label]["rate"], color=colour(j), ls="--", lw=1, alpha=0.7)
    ax.set_xticks(range(len(rows)), [r["condition"].replace("=", "\n") for r in rows], fontsize=8)
    ax.set(ylabel="success rate", ylim=(0, 1.05))
    ax.set_title((title or "Robustness over training seeds") + "\nbars: mean over seeds · dots: one seed each · "
                 "dashed: unperturbed", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside lower center", ncols=len(labels), fontsize=8)  # outside the axes: never over a bar
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--arm", dest="arms", action="append", nargs="+", required=True, metavar="LABEL DIR",
                        help="an arm: its label, then one robustness policy folder per training seed "
                             "(OUT/<policy>/ of `resvla robustness`); repeat per arm, the first is the reference")
    parser.add_argument("--out", required=True, help=f"directory for {TABLE_FILE}, {RESULTS_FILE} and {PLOT_FILE}")
    parser.add_argument("--title", default=None, help="the plot's title")


def run(args: argparse.Namespace) -> int:
    short = [a[0] for a in args.arms if len(a) < 2]
    if short:
        raise UserError(f"--arm {short[0]}: give the arm's label, then at least one robustness policy folder")
    labels = [a[0] for a in args.arms]
    if len(set(labels)) != len(labels):
        raise UserError(f"two arms are labelled alike ({', '.join(labels)}): give each its own label")
    paths = {a[0]: [Path(p) for p in a[1:]] for a in args.arms}
    arms = {label: [load_run(p) for p in ps] for label, ps in paths.items()}
    check_distinct(paths)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create --out {out}: {e.strerror or e}") from None
    check_writable(out / TABLE_FILE, "--out")  # before the work, as every writing command here
    result = table(arms)
    text = to_markdown(result)
    print(text)
    with disk_errors(f"writing into --out {out}", kept="the table above is complete"):
        (out / TABLE_FILE).write_text(text)
        (out / RESULTS_FILE).write_text(json.dumps(result, indent=2) + "\n")
        plot(result, out / PLOT_FILE, args.title)
    print(f"results: {out / TABLE_FILE}  ·  {out / RESULTS_FILE}  ·  {out / PLOT_FILE}", file=sys.stderr)
    return 0
