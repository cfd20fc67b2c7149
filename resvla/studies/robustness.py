"""`resvla robustness`: success under LIBERO-Plus's seven perturbation axes, on any simulator.

    resvla robustness --policy runs/resvla --policy runs/pi0 --suite mt10 --episodes-per-task 20 \\
        --out runs/robustness/mt10                      # every axis at its default severity
    resvla robustness --policy CKPT --perturb camera,light --severity 1 3 5   # a severity sweep

Each policy is evaluated unperturbed (the baseline) and under each axis (`resvla.envs.perturb`,
docs/robustness.md) on the same evaluation seeds, so the drops are paired: the same episode
configurations, perturbed or not, and the same perturbation per seed for every policy. Each
condition is one `resvla.eval.evaluate` run in OUT/<policy>/<condition>/ (a rerun resumes it).
OUT/robustness.md holds the table (success with 95 % Wilson intervals, drop vs unperturbed per
axis, per task), OUT/robustness.json the numbers, OUT/robustness.png the plot.

LIBERO-PRO's suites run as columns of their own beside the axes (`--pro`: a LIBERO base suite's
perturbed copies, e.g. libero_spatial_swap, libero_spatial_with_mug; docs/libero.md): each is the
unperturbed policy on that suite, under the base suite's protocol, its task i against the base's
task i. Its `with_<object>` suites are real scenes with a distractor object ("layout" with distractors).

A policy that reads no camera image (a state-only checkpoint, the scripted expert) cannot be
affected by the image-only axes (camera, light, background, sensor noise: they change nothing but
the rendered frames): those cells are not run and read "n/a (policy reads no image)", not a fake
0-point drop, and the mean over perturbed conditions is over the axes that were run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from resvla.errors import UserError
from resvla.eval.options import EnvOptions, RunOptions

BASELINE = "none"
# Axes that change only what the cameras see (resvla.envs.perturb: model camera, lights, materials, the frame).
IMAGE_AXES = ("camera", "light", "background", "sensor_noise")
NO_IMAGE = "n/a (policy reads no image)"
RESULTS_FILE, TABLE_FILE, PLOT_FILE = "robustness.json", "robustness.md", "robustness.png"


def conditions(spec: str | None, severities: Sequence[int] | None = None) -> list[tuple[str, str]]:
    """(label, spec) of every condition: the baseline, then each axis of `spec` (None: all seven at
    their defaults) at its severity, or at each of `severities` instead."""
    from resvla.envs.perturb import STUDY_AXES, format_spec, parse

    pairs = parse(spec if spec is not None else ",".join(STUDY_AXES))
    pairs = [(a, s) for a, s in pairs if s > 0 or severities]
    if severities:
        pairs = [(a, int(k)) for a, _ in pairs for k in severities]
        for pair in pairs:
            parse([pair])  # the range check (one axis at several severities is fine here)
        pairs = [p for p in pairs if p[1] > 0]
    if not pairs:
        raise UserError("no perturbed condition to run (every severity is 0)")
    out = [(BASELINE, "")]
    for axis, s in pairs:
        text = format_spec([(axis, s)])
        if (text, text) not in out:
            out.append((text, text))
    return out


def pro_suites(suite: str, variants: str | None) -> list[str]:
    """LIBERO-PRO's suites for `--pro VARIANTS` on base suite `suite`: "all" (every one it has) or a comma
    list ("swap,lan,with_mug"); None → none. A suite that is not one LIBERO base suite, or an unknown
    variant, is a one-line UserError listing what there is."""
    if variants is None:
        return []
    from resvla.envs.libero.suites import PRO_VARIANTS

    if suite not in PRO_VARIANTS:
        raise UserError(f"--pro needs --suite to be one LIBERO suite with LIBERO-PRO variants "
                        f"({', '.join(PRO_VARIANTS)}), not {suite!r}")
    known = PRO_VARIANTS[suite]
    asked = list(known) if variants.strip() == "all" else [v.strip() for v in variants.split(",") if v.strip()]
    unknown = [v for v in asked if v not in known]
    if unknown or not asked:
        raise UserError(f"unknown LIBERO-PRO variant(s) {', '.join(unknown) or repr(variants)} of {suite}; "
                        f"it has: all, {', '.join(known)}")
    return [f"{suite}_{v}" for v in dict.fromkeys(asked)]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_")[:60] or "policy"


def policy_labels(policies: Sequence[str]) -> list[str]:
    """Short unique labels: a checkpoint's run directory name (or 'expert')."""
    labels = []
    for p in policies:
        path = Path(str(p).rstrip("/"))
        name = path.name if path.name not in ("checkpoints", "last", "best") else path.parent.name
        name = _slug(name)
        labels.append(name if name not in labels else f"{name}-{len(labels) + 1}")
    return labels


def policy_reads_images(policy) -> bool | None:
    """Whether the policy looks at a camera image: not the scripted expert (it reads the simulator's
    state); a checkpoint, a server or a Policy object by its config's image keys. None when it cannot
    be told here (the evaluation then runs and reports its own error)."""
    if isinstance(policy, (str, Path)) and str(policy) == "expert":
        return False
    config = getattr(policy, "config", None)
    if config is None and isinstance(policy, (str, Path)):
        from resvla.eval.resolve import resolve_policy

        try:
            resolved = resolve_policy(str(policy))
        except UserError:
            return None
        config = resolved.config
        resolved.close()
    return None if config is None else bool(config.image_keys)


def parameter_counts(policies: Sequence, labels: Sequence[str]) -> dict[str, int | None]:
    """label → the checkpoint's trainable parameters (policy/match.py's count), None for what is not a
    checkpoint directory (the scripted expert, a server). Robustness compares the policies it is given: it
    cannot resize them, so it shows the counts and says where they are not matched (table_markdown)."""
    from resvla.policy.config import read_config
    from resvla.policy.lookup import resolve_policy_dir
    from resvla.policy.match import trainable_parameters

    out: dict[str, int | None] = {}
    for label, p in zip(labels, policies):
        out[label] = None
        if isinstance(p, (str, Path)) and Path(p).is_dir():
            try:
                d = resolve_policy_dir(p)
                out[label] = trainable_parameters(read_config(d))
            except (UserError, OSError, ValueError):
                pass  # the evaluation reports what is wrong with it
    return out


def parameters_line(params: dict[str, int | None], tolerance: float = 0.02) -> str:
    """'Trainable parameters: a 721,700 · b 552,164 (−23.5 % of a: not matched within 2 %)'; '' without counts."""
    known = {k: v for k, v in params.items() if v}
    if not known:
        return ""
    first, ref = next(iter(known.items()))
    parts = [f"{first} {ref:,}"]
    for k, v in list(known.items())[1:]:
        gap = (v - ref) / ref
        note = "" if abs(gap) <= tolerance else f": not matched within {100 * tolerance:g} % (resvla train --match-params)"
        parts.append(f"{k} {v:,} ({100 * gap:+.1f} % of {first}{note})")
    return "Trainable parameters: " + " · ".join(parts)


def image_only(spec: str) -> bool:
    """The condition perturbs nothing but the images (a policy that reads none sees no change)."""
    from resvla.envs.perturb import parse

    pairs = parse(spec)
    return bool(pairs) and all(axis in IMAGE_AXES for axis, _ in pairs)


def _evaluate_condition(evaluate: Callable, policy: str, suite: str, episodes: int, spec: str, out: Path,
                        instructions: str | None, nfe: int | None, env: EnvOptions, run: RunOptions) -> dict:
    language = instructions is not None and spec.startswith("language=")
    env = dataclasses.replace(env, perturb=spec or None, perturb_instructions=instructions if language else None)
    return evaluate(policy, suite, episodes, nfe=nfe, env=env, run=dataclasses.replace(run, out_dir=out))


def _condition_result(summary: dict, tasks: Sequence[str], ran: Sequence[str] | None = None) -> dict:
    """The summary's numbers, per task under `tasks`' names (`ran`: the tasks run, in the same order, when
    they are another suite's: a LIBERO-PRO suite's task i is its base suite's task i)."""
    from resvla.eval.metrics import rate_summary

    o = summary["overall"]
    ran = tasks if ran is None else ran
    return {
        "overall": rate_summary(o["successes"], o["n"]),
        "success_rate": summary["success_rate"],
        "per_task": {t: rate_summary(summary["per_task"][r]["successes"], summary["per_task"][r]["n"])
                     for t, r in zip(tasks, ran, strict=True)},
        "policy_path": summary.get("policy_path"), "policy_id": summary.get("policy"),
    }


def run_study(policies: Sequence[str], suite: str, episodes_per_task: int, conds: Sequence[tuple[str, str]],
              out: Path, instructions: str | None = None, evaluate: Callable | None = None,
              reads_images: Callable | None = None, pro: Sequence[str] = (), nfe: int | None = None,
              env: EnvOptions | None = None, run: RunOptions | None = None) -> dict:
    """Evaluate every policy under every condition, then on each LIBERO-PRO suite of `pro` (unperturbed,
    one column each); returns (and writes) the results. Image-only conditions of a policy that reads no
    image (`reads_images(policy)` False; default `policy_reads_images`) are recorded as {"na": NO_IMAGE},
    not run. Each condition is `env` with its perturbation, run by `run` into its own output directory."""
    from resvla.envs import get_suite

    env, run = env or EnvOptions(), run or RunOptions()

    if evaluate is None:
        from resvla.eval.evaluate import evaluate
    if reads_images is None:
        reads_images = policy_reads_images
    tasks = get_suite(suite)
    pro_tasks = {p: get_suite(p) for p in pro}  # checked (and listed) before anything is written
    labels = policy_labels(policies)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "suite": suite, "tasks": tasks, "episodes_per_task": episodes_per_task,
        "seed_offset": env.seed_offset, "render": env.render,
        "instructions": instructions,
        "conditions": [label for label, _ in conds] + list(pro), "specs": {**dict(conds), **dict.fromkeys(pro, "")},
        "pro_suites": list(pro), "policies": dict(zip(labels, map(str, policies))), "results": {},
        "params": parameter_counts(policies, labels),
    }
    if parameters_line(results["params"]):
        print(f"robustness: {parameters_line(results['params'])}", file=sys.stderr, flush=True)
    for label, policy in zip(labels, policies):
        results["results"][label] = {}
        blind = reads_images(policy) is False
        for cond, spec in conds:
            if blind and image_only(spec):
                print(f"robustness: {label} · {cond}: {NO_IMAGE}, not run", file=sys.stderr, flush=True)
                results["results"][label][cond] = {"na": NO_IMAGE}
                continue
            print(f"robustness: {label} · {cond}", file=sys.stderr, flush=True)
            summary = _evaluate_condition(evaluate, policy, suite, episodes_per_task, spec,
                                          out / _slug(label) / _slug(cond), instructions, nfe, env, run)
            results["results"][label][cond] = _condition_result(summary, tasks)
            (out / RESULTS_FILE).write_text(json.dumps(add_drops(results), indent=2) + "\n")
        for name in pro:  # LIBERO-PRO: the suite itself is the perturbation
            print(f"robustness: {label} · {name}", file=sys.stderr, flush=True)
            summary = evaluate(policy, name, episodes_per_task, nfe=nfe, env=env,
                               run=dataclasses.replace(run, out_dir=out / _slug(label) / _slug(name)))
            results["results"][label][name] = _condition_result(summary, tasks, pro_tasks[name])
            (out / RESULTS_FILE).write_text(json.dumps(add_drops(results), indent=2) + "\n")
    results = add_drops(results)
    (out / RESULTS_FILE).write_text(json.dumps(results, indent=2) + "\n")
    (out / TABLE_FILE).write_text(table_markdown(results))
    plot(results, out / PLOT_FILE)
    return results


def add_drops(results: dict) -> dict:
    """Each perturbed condition's drop vs the baseline (perturbed − unperturbed, with the Newcombe
    interval of a difference of two proportions: conservative, the seeds being paired)."""
    from resvla.eval.metrics import difference_interval

    for by_cond in results["results"].values():
        base = by_cond.get(BASELINE)
        if base is None:
            continue
        for cond, r in by_cond.items():
            if cond == BASELINE or "na" in r:
                continue
            a, b = r["overall"], base["overall"]
            lo, hi = difference_interval(a["successes"], a["n"], b["successes"], b["n"])
            r["drop"] = {"delta": a["rate"] - b["rate"], "ci_low": lo, "ci_high": hi}
            r["per_task_delta"] = {t: v["rate"] - base["per_task"][t]["rate"] for t, v in r["per_task"].items()
                                   if t in base["per_task"]}
    return results


def _rate(r: dict) -> str:
    return f"{r['rate']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]" if r["n"] else "–"


def table_markdown(results: dict) -> str:
    labels = list(results["results"])
    conds = results["conditions"]
    n = results["episodes_per_task"]
    off = results.get("seed_offset", 0)
    lines = [f"# Robustness · {results['suite']} · {n} episodes per task · eval seeds {off}…{off + n - 1}", "",
             "Success (95 % Wilson interval) and its change vs unperturbed, in points "
             "(Newcombe interval; the seeds are shared, so it is conservative).", ""]
    if parameters_line(results.get("params", {})):
        lines += [parameters_line(results["params"]), ""]
    head = ["condition"] + [h for label in labels for h in (f"{label} success", f"{label} Δ")]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cond in conds:
        row = [cond if cond != BASELINE else "**unperturbed**"]
        for label in labels:
            r = results["results"][label].get(cond)
            if r is None:
                row += ["–", "–"]
                continue
            if "na" in r:
                row += [r["na"], "–"]
                continue
            row.append(_rate(r["overall"]))
            d = r.get("drop")
            row.append("–" if d is None else f"{100 * d['delta']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]")
        lines.append("| " + " | ".join(row) + " |")
    perturbed = [c for c in conds if c != BASELINE]
    if perturbed:
        row = ["**mean over perturbed**"]
        for label in labels:
            rs = [results["results"][label][c] for c in perturbed
                  if c in results["results"][label] and "na" not in results["results"][label][c]]
            if not rs:
                row += ["–", "–"]
                continue
            mean = sum(r["overall"]["rate"] for r in rs) / len(rs)
            drop = sum(r["drop"]["delta"] for r in rs if "drop" in r) / len(rs)
            row += [f"**{mean:.3f}**", f"{100 * drop:+.1f}"]
        lines.append("| " + " | ".join(row) + " |")
    if any("na" in r for by_cond in results["results"].values() for r in by_cond.values()):
        lines += ["", f"{NO_IMAGE}: {', '.join(IMAGE_AXES)} change only the rendered images, which this policy "
                  "does not read; those conditions were not run (they would repeat the unperturbed episodes) "
                  "and the mean is over the conditions that were."]
    for label in labels:
        lines += ["", f"## {label}: per task (success; Δ vs unperturbed in points)", "",
                  "| task | " + " | ".join(conds) + " |", "|" + "---|" * (len(conds) + 1)]
        by_cond = results["results"][label]
        for t in results["tasks"]:
            cells = []
            for cond in conds:
                r = by_cond.get(cond)
                if r is not None and "na" in r:
                    cells.append("n/a")
                    continue
                if r is None or not r["per_task"][t]["n"]:
                    cells.append("–")
                    continue
                cell = f"{r['per_task'][t]['rate']:.2f}"
                if cond != BASELINE and "per_task_delta" in r:
                    cell += f" ({100 * r['per_task_delta'][t]:+.0f})"
                cells.append(cell)
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict, path: str | Path | None = None):
    """Grouped bars: success per condition, one colour per policy, 95 % CI whiskers."""
    from matplotlib.figure import Figure

    from resvla.common.plots import colour  # chooses the Agg backend

    conds = results["conditions"]
    labels = list(results["results"])
    fig = Figure(figsize=(max(6.4, 0.9 * len(conds) * max(1, len(labels)) + 1.5), 4.4), layout="constrained")
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(labels))
    for j, label in enumerate(labels):
        xs, ys, err = [], [], [[], []]
        for i, cond in enumerate(conds):
            r = results["results"][label].get(cond)
            x = i + (j - (len(labels) - 1) / 2) * width
            if r is not None and "na" in r:  # not run: the policy reads no image
                ax.text(x, 0.02, "n/a", ha="center", va="bottom", rotation=90, fontsize=7, color=colour(j))
                continue
            if r is None or not r["overall"]["n"]:
                continue
            o = r["overall"]
            xs.append(x)
            ys.append(o["rate"])
            err[0].append(o["rate"] - o["ci_low"])
            err[1].append(o["ci_high"] - o["rate"])
        ax.bar(xs, ys, width=width * 0.95, color=colour(j), label=label, yerr=err, capsize=3)
        base = results["results"][label].get(BASELINE)
        if base is not None:
            ax.axhline(base["overall"]["rate"], color=colour(j), ls="--", lw=1, alpha=0.7)
    ax.set_xticks(range(len(conds)), [c.replace("=", "\n") for c in conds], fontsize=8)
    ax.set(ylabel="success rate", ylim=(0, 1.05),
           title=f"Robustness on {results['suite']} ({results['episodes_per_task']} episodes/task); "
                 "dashed: unperturbed")
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside lower center", ncols=max(1, len(labels)), fontsize=8)  # outside: never over a bar
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    from resvla.envs.perturb import AXES
    from resvla.envs.protocol import RENDERS

    axes = ", ".join(f"{a.name} 0–{a.max_severity} (default {a.default})" for a in AXES.values())
    parser.add_argument("--policy", action="append", required=True,
                        help="a checkpoint or run directory, or 'expert'; repeat for policies side by side")
    parser.add_argument("--suite", default="mt10", help="suite, task or comma list (default: mt10)")
    parser.add_argument("--episodes-per-task", type=int, default=20,
                        help="episodes per task and condition, on the fixed evaluation seeds (default: 20)")
    parser.add_argument("--perturb", default=None, metavar="SPEC",
                        help=f"axes to run, e.g. 'camera=2,light' (default: all seven at their defaults), run and "
                             f"tabled in the order listed here whatever the order given: {axes}")
    parser.add_argument("--severity", type=int, nargs="+", default=None, metavar="K",
                        help="run every axis of --perturb at each of these severities instead (a sweep)")
    parser.add_argument("--pro", default=None, metavar="VARIANTS",
                        help="also run LIBERO-PRO's copies of the LIBERO --suite, each a column: 'all' or a comma "
                             "list of variants (lan, object, swap, task, with_mug, temp_x0.1, ...; docs/libero.md)")
    parser.add_argument("--instructions", default=None, metavar="JSON",
                        help="the language axis draws from this file ({task: [instruction, ...]}) instead of "
                             "its built-in rewrites")
    parser.add_argument("--out", default=None, help="output directory (default: runs/robustness/SUITE)")
    parser.add_argument("--nfe", type=int, default=None, help="Euler steps at inference (default: the checkpoint's)")
    parser.add_argument("--workers", type=int, default=2, help="evaluation worker processes (default: 2)")
    parser.add_argument("--envs-per-worker", type=int, default=4, help="envs each worker steps (default: 4)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first evaluation seed index (default: 0)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the env's)")
    parser.add_argument("--device", default="cpu", help="torch device for the policy (default: cpu)")
    parser.add_argument("--render", default="protocol", choices=RENDERS,
                        help="how frames are drawn: protocol (default) or simplified (LIBERO only: decimated visual "
                             "meshes, docs/libero.md), in every condition")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if args.episodes_per_task < 1:
        raise UserError(f"episodes per task must be ≥ 1, got {args.episodes_per_task}")
    conds = conditions(args.perturb, args.severity)
    pro = pro_suites(args.suite, args.pro)
    from resvla.envs import EnvSettings, simulator_for

    EnvSettings(render=args.render).check_render(simulator_for(args.suite))  # before anything is written
    if args.instructions is not None:
        from resvla.envs.perturb.language import load_instructions

        table = load_instructions(args.instructions)  # fail before any episode runs (or anything is written)
        if not any(spec.startswith("language=") for _, spec in conds):
            raise UserError("--instructions is for the language axis; add language to --perturb")
        from resvla.envs import get_suite

        missing = [t for t in get_suite(args.suite) if t not in table]
        if missing:
            raise UserError(f"{args.instructions} has no instructions for {len(missing)} task(s) of {args.suite}: "
                            f"{', '.join(missing[:3])}{', …' if len(missing) > 3 else ''}")
    out = Path(args.out) if args.out else Path("runs") / "robustness" / _slug(args.suite)
    results = run_study(args.policy, args.suite, args.episodes_per_task, conds, out,
                        instructions=args.instructions, pro=pro, nfe=args.nfe,
                        env=EnvOptions(seed_offset=args.seed_offset, max_episode_steps=args.max_steps,
                                       render=args.render),
                        run=RunOptions(workers=args.workers, envs_per_worker=args.envs_per_worker,
                                       device=args.device, progress=not args.no_progress))
    print(table_markdown(results))
    print(f"results: {out / TABLE_FILE}  ·  {out / RESULTS_FILE}  ·  {out / PLOT_FILE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="resvla robustness", description=__doc__.splitlines()[0])
    configure(parser)
    try:
        raise SystemExit(run(parser.parse_args()))
    except UserError as e:
        print(f"resvla robustness: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
