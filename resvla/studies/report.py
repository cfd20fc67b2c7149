"""A study's report: Markdown tables for results (success with its 95 % Wilson interval, latency, step
time, the arms' parameters) and `write_report`'s report.md, results.json and PNG plots.

Rows are plain dicts (the same dicts that go into results.json), so a table is
always a view of data that is also saved, never a number computed only for print.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from resvla.common import plots
from resvla.common.tables import markdown_table, number, rate_cell
from resvla.studies.jobs import format_seconds


def results_table(rows: Sequence[dict]) -> str:
    """Closed-loop results: one row per (policy, NFE). Keys: label, nfe, success, ci_low, ci_high,
    successes, n, ms_per_chunk (and optionally seeds: per-seed success rates)."""
    with_seeds = any(len(r.get("seed_success", [])) > 1 for r in rows)
    headers = ["policy", "NFE", "success [95 % CI]", "episodes", "latency / chunk (ms)"]
    if with_seeds:
        headers.insert(3, "per seed")
    out = []
    for r in rows:
        cells = [r["label"], number(r["nfe"], "d") if r.get("nfe") is not None else "–", rate_cell(r),
                 f"{r['successes']}/{r['n']}", number(r.get("ms_per_chunk"), ".2f")]
        if with_seeds:
            cells.insert(3, " · ".join(f"{s:.2f}" for s in r.get("seed_success", [])) or "–")
        out.append(cells)
    return markdown_table(headers, out, "llrrr" + ("r" if with_seeds else ""))


def curve_table(curves: dict[str, Sequence[dict]]) -> str:
    """Success vs training step, one column per policy (points: step, success, ci_low, ci_high, n)."""
    steps = sorted({p["step"] for pts in curves.values() for p in pts})
    labels = list(curves)
    rows = []
    for s in steps:
        cells: list = [s]
        for label in labels:
            point = next((p for p in curves[label] if p["step"] == s), None)
            cells.append(rate_cell(point) if point else "–")
        rows.append(cells)
    return markdown_table(["step", *labels], rows, "r" * (1 + len(labels)))


def arms_table(rows: list[dict]) -> str:
    """One line per arm: trainable parameters, what they are matched to, expert (blocks × width), time sampler."""
    seen = {}
    for r in rows:
        seen.setdefault(r["arm"], r)

    def matched(r):
        ref = seen.get(r.get("matched_to") or "")
        if ref is None or not r.get("params") or not ref.get("params"):
            return "–"
        return f"{ref['label']} ({100 * (r['params'] - ref['params']) / ref['params']:+.1f} %)"

    return markdown_table(["policy", "variant / preset", "trainable parameters", "matched to", "expert (blocks × width)",
                           "time sampler", "train step (ms)"],
                          [[r["label"], f"{r['variant']} / {r.get('preset', '–')}",
                            f"{r['params']:,}" if r.get("params") else "–", matched(r), r.get("expert", "–"),
                            r.get("time_sampler") or "–",
                            f"{r['ms_per_step']:.0f}" if r.get("ms_per_step") else "–"] for r in seen.values()],
                          "llrlllr")


def chance_level(suite: str) -> float | None:
    """Mean success, over the suite's mw-lang tasks, of a policy that ignores the instruction
    (it reaches one of the candidate goals); None when the suite has no mw-lang task."""
    from resvla.envs import get_suite
    from resvla.envs.metaworld.lang import PREFIX, chance

    tasks = [t for t in get_suite(suite) if t.startswith(PREFIX)]
    return sum(chance(t) for t in tasks) / len(tasks) if tasks else None


def write_report(results: dict, out: Path, title: str, question: str, report_name: str = "report.md") -> Path:
    """report.md (tables + plot links), results.json and the PNG plots."""

    study = results["study"]
    rows, curves_ = results["rows"], results["curves"]
    files = {}
    if any(curves_.values()):
        plots.success_vs_step(curves_, out / "success_vs_step.png")
        files["success_vs_step"] = "success_vs_step.png"
    if any(r["variant"] != "regression" for r in rows):
        nfe_rows = [r for r in rows if r["nfe"] is not None]
        if len({r["nfe"] for r in nfe_rows}) > 1 or len(nfe_rows) > 1:
            plots.nfe_figure(nfe_rows, out / "nfe.png")
            files["nfe"] = "nfe.png"
    chance = chance_level(study["suite"])
    best = {}
    for r in rows:
        if r["arm"] not in best or r["success"] > best[r["arm"]]["success"]:
            best[r["arm"]] = r
    if chance is not None:
        plots.bar_figure(list(best.values()), out / "success.png", title=f"{study['suite']}: success",
                         reference=chance, reference_label=f"ignores the instruction ({chance:.2f})")
        files["success"] = "success.png"
    results["plots"] = files

    seeds = ", ".join(map(str, study["seeds"]))
    lines = [f"# {title}", "", f"**Question.** {question}", "",
             f"Suite `{study['suite']}` · {study['demos_per_task']} scripted demos per task · "
             f"{'39-d state' if study['full_state'] else 'proprio state'} + instruction"
             f"{' + ' + study['camera'] + ' camera' if study.get('camera') else ''}"
             f" · {study['steps']} steps × batch {study['batch_size']} · lr {study['lr']} · seeds {seeds} · "
             f"final eval {study['final_episodes']} episodes per task per seed on the fixed evaluation seeds · "
             f"network {json.dumps(study['policy'])}", "",
             "## Arms", "", arms_table(rows), "",
             "## Closed-loop success", "", results_table(rows),
             "Success is pooled over seeds (successes / episodes) with its 95 % Wilson interval; "
             "latency per chunk is the median `policy.sample` call at batch 1 (1 thread), "
             "measured after training on this machine.", ""]
    if chance is not None:
        lines += [f"A policy that ignores the instruction succeeds ≈ {chance:.2f} of the time (it reaches one "
                  "of the candidate goals the scene shows; mean over the suite's tasks).", ""]
    if any(curves_.values()):
        lines += ["## Success vs training step", "", curve_table(curves_),
                  f"Periodic evaluation: {study['eval_episodes']} episodes per task per seed, at each arm's "
                  "default NFE.", ""]
    tasks = sorted({t for r in rows for t in r.get("per_task", {})})
    if tasks:
        head = ["task", *(f"{r['label']} NFE {r['nfe']}" if r["nfe"] else r["label"] for r in rows)]
        lines += ["## Per task", "", markdown_table(head, [[t, *(f"{r['per_task'].get(t, math.nan):.2f}"
                                                                 for r in rows)] for t in tasks]), ""]
    for name, path in files.items():
        lines += [f"![{name}]({path})", ""]
    w = results["wall_s"]
    parts = ", ".join(f"{k} {format_seconds(v)}" for k, v in w.items() if k != "total")
    lines += [f"Wall time of this invocation: {format_seconds(w['total'])} ({parts}); stages reused from an earlier "
              "run take no time.", ""]
    report = out / report_name
    report.write_text("\n".join(lines))
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return report
