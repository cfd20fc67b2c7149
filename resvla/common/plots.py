"""The plots a person looks at after a run (matplotlib, Agg, PNG).

Each function takes the same plain dicts that are saved in results.json, draws
on a fresh `Figure` (no pyplot state, safe in workers), saves it and returns it,
so tests can read the series back from the axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402 — after choosing the backend

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def success_vs_step(curves: dict[str, Sequence[dict]], path: str | Path | None = None,
                    title: str = "Closed-loop success vs training step") -> Figure:
    """One line per policy (label → points with step, success, ci_low, ci_high), the 95 % band shaded."""
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for i, (label, points) in enumerate(curves.items()):
        pts = sorted(points, key=lambda p: p["step"])
        if not pts:
            continue
        steps = [p["step"] for p in pts]
        ax.plot(steps, [p["success"] for p in pts], marker="o", ms=4, color=colour(i), label=label)
        ax.fill_between(steps, [p["ci_low"] for p in pts], [p["ci_high"] for p in pts], color=colour(i),
                        alpha=0.15, linewidth=0)
    ax.set(xlabel="training step", ylabel="success rate", ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def nfe_figure(rows: Sequence[dict], path: str | Path | None = None,
               title: str = "Success and latency vs NFE") -> Figure:
    """Like the paper's Fig. 3b: success bars (95 % CI whiskers) grouped by NFE, one colour per
    policy, and latency per chunk as a line per policy on a second axis.
    Rows: label, nfe, success, ci_low, ci_high, ms_per_chunk."""
    fig = Figure(figsize=(7.2, 4.8), layout="constrained")
    ax = fig.add_subplot()
    lat = ax.twinx()
    nfes = sorted({r["nfe"] for r in rows})
    labels = list(dict.fromkeys(r["label"] for r in rows))
    width = 0.8 / max(1, len(labels))
    pos = {n: i for i, n in enumerate(nfes)}
    for j, label in enumerate(labels):
        mine = sorted((r for r in rows if r["label"] == label), key=lambda r: r["nfe"])
        xs = [pos[r["nfe"]] + (j - (len(labels) - 1) / 2) * width for r in mine]
        ys = [r["success"] for r in mine]
        err = [[y - r["ci_low"] for y, r in zip(ys, mine)], [r["ci_high"] - y for y, r in zip(ys, mine)]]
        ax.bar(xs, ys, width=width * 0.95, yerr=err, capsize=3, color=colour(j), alpha=0.75,
               label=f"{label} success")
        timed = [r for r in mine if r.get("ms_per_chunk") is not None]
        lat.plot([pos[r["nfe"]] for r in timed], [r["ms_per_chunk"] for r in timed], marker="s", ms=5,
                 color=colour(j), linestyle="--", label=f"{label} latency")
    ax.set_xticks(range(len(nfes)), [str(n) for n in nfes])
    ax.set(xlabel="NFE (Euler steps)", ylabel="success rate", ylim=(0, 1.05), title=title)
    lat.set_ylabel("latency per chunk (ms)")
    lat.set_ylim(bottom=0)
    ax.grid(axis="y", alpha=0.3)
    handles = ax.get_legend_handles_labels()
    more = lat.get_legend_handles_labels()
    # Two columns (legend fills column-first): successes left, latencies right; one column per policy
    # overflowed the figure's width at four policies.
    fig.legend(handles[0] + more[0], handles[1] + more[1], loc="outside lower center", fontsize=8, ncol=2)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def bar_figure(rows: Sequence[dict], path: str | Path | None = None, title: str = "Success",
               reference: float | None = None, reference_label: str = "chance") -> Figure:
    """Success per policy as bars with 95 % CI whiskers; optional horizontal reference line (e.g. chance).
    A row with `seed_rates` of several training seeds also shows each seed's rate as a dot on its bar: the
    pooled whisker is over episodes, and the dots show how far apart the training runs were."""
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.add_subplot()
    labels = [r["label"] for r in rows]
    ys = [r["success"] for r in rows]
    err = [[y - r["ci_low"] for y, r in zip(ys, rows)], [r["ci_high"] - y for y, r in zip(ys, rows)]]
    ax.bar(range(len(rows)), ys, yerr=err, capsize=4, color=[colour(i) for i in range(len(rows))],
           alpha=0.8, label="success")
    seeded = [(i, rates) for i, r in enumerate(rows) if len(rates := r.get("seed_rates") or ()) > 1]
    for n, (i, rates) in enumerate(seeded):
        offsets = [i + 0.25 * (j / max(len(rates) - 1, 1) - 0.5) for j in range(len(rates))]
        ax.scatter(offsets, rates, color="black", s=18, zorder=3, label="one training seed" if n == 0 else None)
    ax.set_xticks(range(len(rows)), labels, rotation=15, ha="right")
    if reference is not None:
        ax.axhline(reference, color="black", linestyle=":", label=reference_label)
    if reference is not None or seeded:
        ax.legend(loc="lower right" if seeded else "upper right")
    ax.set(ylabel="success rate", ylim=(0, 1.05), title=title)
    ax.grid(axis="y", alpha=0.3)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
