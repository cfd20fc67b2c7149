"""The summary of an evaluation: success per task and overall with 95 % Wilson intervals, policy-call
latency, and `OUT/summary.{json,md}` (the markdown is also what `resvla eval` prints)."""

from __future__ import annotations

import json
from collections.abc import Sequence

from resvla.eval.metrics import rate_summary
from resvla.eval.plan import EvalPlan


def summarize_plan(plan: EvalPlan, extra: dict) -> dict:
    """The summary of `plan`'s episodes (each once, found or run), written next to episodes.jsonl."""
    wanted_keys = {(ep.task, ep.seed) for ep in plan.wanted}
    seen, mine = set(), []
    for r in plan.records:  # this run's episodes, each once
        key = (r["task"], r["seed"])
        if key in wanted_keys and key not in seen:
            seen.add(key)
            mine.append(r)
    summary = summarize(mine, plan.tasks, {**plan.settings, **extra})
    if plan.out is not None:
        (plan.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (plan.out / "summary.md").write_text(summary_markdown(summary))
    return summary


def summarize(records: Sequence[dict], tasks: Sequence[str], settings: dict) -> dict:
    by_task = {t: [r for r in records if r["task"] == t] for t in tasks}
    per_task = {}
    for t, rs in by_task.items():
        k = sum(bool(r["success"]) for r in rs)
        per_task[t] = {**rate_summary(k, len(rs)),
                       "mean_steps": sum(r["steps"] for r in rs) / len(rs) if rs else float("nan")}
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    calls = sum(r.get("policy_calls", 0) for r in records)
    rates = [v["rate"] for v in per_task.values() if v["n"]]
    return {
        **settings,
        "tasks": list(tasks),
        "success_rate": sum(rates) / len(rates) if rates else float("nan"),  # mean over tasks
        "overall": {**rate_summary(k, n), "mean_steps": sum(r["steps"] for r in records) / n if n else float("nan")},
        "per_task": per_task,
        "policy_calls": calls,
        # Latency an episode waits per (batched) call, and the per-chunk share of it.
        "policy_ms_per_call": 1000 * sum(r.get("policy_s", 0.0) for r in records) / calls if calls else None,
        "policy_ms_per_chunk": 1000 * sum(r.get("policy_s_amortized", 0.0) for r in records) / calls if calls else None,
        "episode_wall_s_mean": sum(r["wall_s"] for r in records) / n if n else None,
    }


def summary_markdown(summary: dict) -> str:
    nfe = summary.get("nfe")
    lines = [
        f"**policy** `{summary['policy']}`" + (f" · **NFE** {nfe}" if nfe is not None else "")
        + f" · **episodes/task** {summary['episodes_per_task']} · **seeds** eval {summary['seed_offset']}…"
        + f"{summary['seed_offset'] + summary['episodes_per_task'] - 1}"
        + (f" · **render** {summary['render']}" if summary.get("render", "protocol") != "protocol" else ""),
        "",
        "| task | success | 95 % CI | episodes | mean steps |",
        "|---|---|---|---|---|",
    ]
    for t, v in summary["per_task"].items():
        ci = f"[{v['ci_low']:.2f}, {v['ci_high']:.2f}]" if v["n"] else "–"
        rate = f"{v['rate']:.2f}" if v["n"] else "–"
        steps = f"{v['mean_steps']:.1f}" if v["n"] else "–"
        lines.append(f"| {t} | {rate} | {ci} | {v['n']} | {steps} |")
    o = summary["overall"]
    if o["n"]:
        lines.append(f"| **all** | **{summary['success_rate']:.3f}** | [{o['ci_low']:.3f}, {o['ci_high']:.3f}] "
                     f"| {o['n']} | {o['mean_steps']:.1f} |")
    if summary.get("policy_ms_per_call") is not None:
        lines += ["", f"policy call: {summary['policy_ms_per_call']:.2f} ms (batched), "
                      f"{summary['policy_ms_per_chunk']:.2f} ms per chunk"]
    lines += ["", "success is the mean of the per-task rates; its CI is the Wilson interval over all episodes."]
    return "\n".join(lines) + "\n"
