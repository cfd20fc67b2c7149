"""`resvla experiment PRESET`: the paper's hypotheses, with several seeds and 95 % intervals.

    resvla experiment h2-learning  --seeds 3      # success vs training step, every variant
    resvla experiment h2-inference --seeds 3      # success and latency vs NFE ∈ {1, 2, 4, 10}
    resvla experiment h1-lang      --seeds 3      # mw-lang: only the instruction tells the goal

A study is: collect scripted demonstrations once (`resvla.envs.collect`), train every
arm × seed with the same data, backbone, steps and batch (`resvla.train.trainer`, with
periodic closed-loop evaluation → a success-vs-step curve), evaluate the final
checkpoints on the same evaluation seeds at each NFE (`resvla.eval.evaluate`), and
write OUT/report.md, OUT/results.json and PNG plots. Every stage is resumable:
the dataset, finished runs and finished evaluation episodes are reused, and an
interrupted training run continues from its last checkpoint.

What each preset is (arms, NFEs, seeds, steps, network) is resvla/studies/presets.py; the report,
resvla/studies/report.py. Training runs and evaluations are jobs of the studies' process runner
(resvla/studies/jobs.py).
`resvla quickstart` is the same pipeline at a 20-minute budget (resvla/studies/quickstart.py).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from resvla.bench.policies import first_batch, sample_times
from resvla.common.heartbeat import DEFAULT_EVERY_S
from resvla.common.jsonl import read_jsonl
from resvla.common.processes import die_with_parent
from resvla.config import apply_overrides, from_dict, to_dict
from resvla.data.chunks import ChunkDataset
from resvla.errors import UserError
from resvla.eval.evaluate import evaluate
from resvla.eval.metrics import wilson_interval
from resvla.eval.options import EnvOptions, RunOptions
from resvla.eval.plan import EPISODES_FILE, load_records
from resvla.policy.policy import Policy
from resvla.policy.variants import VARIANTS
from resvla.studies.jobs import Job, Stages, child_output, run_jobs
from resvla.studies.presets import (
    ARMS,
    CPU_POLICY,
    OLD_ARM_NAMES,
    PRESETS,
    QUESTIONS,
    Study,
    as_dict,
    build_study,
    flat,
    load_or_save_study,
)
from resvla.studies.report import results_table, write_report
from resvla.train import checkpoint as ckpt
from resvla.train import config as tc
from resvla.train.runlog import EVAL_LOG, TRAIN_LOG
from resvla.train.trainer import train

# Simulators (resvla.envs, and resvla.eval which steps them) are imported inside the functions that
# use them: Meta-World and LIBERO are optional extras, and training on a dataset needs neither.


def _arm_folder(root: Path, arm: str) -> Path:
    """root/ARM, or root/OLD where a study begun before the arm was renamed holds its folder there."""
    for old in (o for o, new in OLD_ARM_NAMES.items() if new == arm):
        if (root / old).is_dir() and not (root / arm).exists():
            return root / old
    return root / arm


# ---- stage 1: data ------------------------------------------------------------------------------


def collect_data(study: Study, root: Path, workers: int, progress: bool) -> Path:
    """Scripted demonstrations of the study's suite (skipped when `root` already holds them)."""
    from resvla.envs.collect import collect

    collect(study.suite, study.demos_per_task, root, camera=study.camera, image_size=study.image_size,
            full_state=study.full_state, workers=workers, seed=study.data_seed, progress=progress)
    return root


# ---- stage 2: training ------------------------------------------------------------------------


def train_config(study: Study, arm: str, seed: int, dataset: Path, run_dir: Path):
    """The `resvla train` config of one arm × seed: identical for every arm but the policy variant and,
    for a matched arm (`match_reference`), its expert's depth and width."""
    cfg = shared_config(study, arm, seed, dataset, run_dir)
    reference = match_reference(study, arm)
    if reference is None:
        return cfg
    matched = matched_policy(cfg, train_config(study, reference, seed, dataset, run_dir).policy, dataset).config
    return apply_overrides(cfg, [f"policy.expert_depth={matched.expert_depth}", f"policy.hidden={matched.hidden}"])


def shared_config(study: Study, arm: str, seed: int, dataset: Path, run_dir: Path):
    """The arm's config on the study's shared network, before any matching."""
    a = ARMS[arm]
    policy = [f"policy.{k}={json.dumps(v)}" for k, v in study.policy.items()]
    overrides = [
        *policy, "image_keys=[]" if study.camera is None else f'image_keys=["observation.images.{study.camera}"]',
        f"optim.lr_heads={study.lr}", f"optim.lr_backbone={study.lr}",
        f"optim.warmup_steps={min(500, study.steps // 10)}", "num_workers=0", f"augment={json.dumps(study.augment)}",
        f"eval.every={study.eval_every}", f"eval.episodes_per_task={study.eval_episodes}", "eval.workers=1",
        f"eval.suite={study.suite}", f"checkpoint_every={study.eval_every}", "keep_checkpoints=2",
        f"log.every={max(1, min(50, study.steps // 100))}", "log.tensorboard=false", *study.train_overrides,
    ]
    return tc.build_config(None, overrides, variant=a.variant, preset=a.preset, dataset=str(dataset),
                           out=str(run_dir), steps=study.steps, batch_size=study.batch_size, seed=seed)


def match_reference(study: Study, arm: str) -> str | None:
    """The arm whose trainable parameters `arm`'s expert is sized to: its own `Arm.match`, else (with
    `study.match_params`) the study's ResVLA arm for every variant policy/match.py matches by default."""
    from resvla.policy.match import REFERENCE, matched_by_default, parse_reference

    a = ARMS[arm]
    if a.match is not None or not study.match_params or not matched_by_default(a.variant):
        return a.match
    variant, preset = parse_reference(REFERENCE)  # the variant row (and preset) every comparison matches to
    refs = [x for x in study.arms if VARIANTS[ARMS[x].variant] is VARIANTS[variant] and ARMS[x].match is None]
    return ([x for x in refs if ARMS[x].preset == preset] or refs or [None])[0]


def matched_policy(cfg, reference, dataset: Path):
    """policy/match.py's `match_to` for `cfg.policy` against `reference`, both counted with the dataset's
    features (action/state dims, cameras) where the dataset exists, else with the configs' own."""
    from resvla.policy.match import match_to
    from resvla.train.dataset import open_dataset, policy_features

    features = policy_features(cfg, open_dataset(cfg, ())) if Path(dataset).exists() else {}
    return match_to(cfg.policy, reference, features)


def parameter_lines(study: Study, dataset: Path, out: Path) -> list[str]:
    """One line per arm: its trainable parameters and, for a matched arm, its reference's and how its
    expert was sized (what every study prints before it trains)."""
    seed, lines = study.seeds[0], []
    for arm in study.arms:
        cfg = shared_config(study, arm, seed, dataset, run_dir(out, arm, seed))
        reference = match_reference(study, arm)
        if reference is None:
            m = matched_policy(cfg, cfg.policy, dataset)  # counted with the dataset's features; unchanged
            lines.append(f"  {ARMS[arm].label}: {m.params:,} trainable parameters, expert blocks × width "
                         f"{m.after[0]} × {m.after[1]} (not matched)")
            continue
        ref = train_config(study, reference, seed, dataset, run_dir(out, reference, seed))
        lines.append("  " + matched_policy(cfg, ref.policy, dataset).describe(ARMS[arm].label, ARMS[reference].label))
    return lines


def run_state(cfg) -> str:
    """'done', 'resume' (a checkpoint to continue from) or 'new' for a run directory."""

    run_dir = Path(cfg.out)
    found = ckpt.latest(run_dir)
    if found is None:
        return "new"
    step = json.loads((found / ckpt.TRAINING / "state.json").read_text())["step"]
    evals = {r.get("step") for r in read_jsonl(run_dir / EVAL_LOG)}
    if step >= cfg.steps and (not cfg.eval.at_end or cfg.eval.suite == "none" or step in evals):
        return "done"
    return "resume"


def train_child(cfg_dict: dict, resume: bool, log_path: str) -> None:
    """A training process: the real `resvla.train.train`, its output in RUN_DIR/train.log."""
    die_with_parent()
    torch.set_num_threads(1)
    child_output(log_path)
    try:
        train(from_dict(tc.TrainConfig, cfg_dict), resume=resume, progress=False)
    except UserError as e:
        print(f"error: {e}", flush=True)
        sys.exit(2)


def _eval_child(policy_dir: str, suite: str, episodes: int, nfe: int | None, out_dir: str,
                max_episode_steps: int | None, log_path: str) -> None:
    """An evaluation process: `resvla.eval.evaluate.evaluate` in-process (one worker, one thread)."""
    die_with_parent()
    torch.set_num_threads(1)
    child_output(log_path)
    try:
        evaluate(policy_dir, suite, episodes, nfe=nfe, env=EnvOptions(max_episode_steps=max_episode_steps),
                 run=RunOptions(workers=1, out_dir=out_dir, progress=False))
    except UserError as e:
        print(f"error: {e}", flush=True)
        sys.exit(2)


def train_jobs(runs: list[tuple[str, object]]) -> list[Job]:
    """Jobs for the (name, TrainConfig) runs not finished yet (a run with a checkpoint resumes from it)."""

    jobs = []
    for name, cfg in runs:
        state = run_state(cfg)
        if state == "done":
            print(f"  {name}: trained already ({cfg.steps} steps), reusing {cfg.out}", flush=True)
            continue
        if state == "new" and Path(cfg.out).exists():
            shutil.rmtree(cfg.out)  # killed before its first checkpoint: nothing to keep
        run = Path(cfg.out)

        def progress(run=run):
            rec, evals = read_jsonl(run / TRAIN_LOG), read_jsonl(run / EVAL_LOG)
            post = {"loss": f"{rec[-1]['loss']:.3f}"} if rec and "loss" in rec[-1] else {}
            if evals:
                post["success"] = f"{evals[-1]['success']:.2f}@{evals[-1]['step']}"
            return (rec[-1]["step"] if rec else 0), post

        def events(run=run):
            return [f"step {r['step']}: success {r['success']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}] over "
                    f"{r['episodes']} episodes (periodic evaluation, {r.get('wall_s', 0):.0f} s)"
                    for r in read_jsonl(run / EVAL_LOG)]

        jobs.append(Job(f"train {name}", train_child, (to_dict(cfg), state == "resume"), run / "train.log",
                        cfg.steps, "step", progress, events=events))
    return jobs


def train_all(runs: list[tuple[str, object]], workers: int, progress: bool) -> None:
    """Train every (name, TrainConfig), `workers` at a time in spawned processes (one torch thread each)."""
    run_jobs(train_jobs(runs), workers, progress)


def eval_dir(out: Path, arm: str, seed: int, nfe: int | None) -> Path:
    return _arm_folder(out / "eval", arm) / f"seed{seed}" / ("default" if nfe is None else f"nfe{nfe}")


def eval_jobs(study: Study, out: Path) -> list[Job]:
    """One job per arm × seed × NFE whose final evaluation is not complete; each waits for its training."""

    total = study.final_episodes * len(_tasks(study))
    jobs = []
    for seed in study.seeds:
        for arm in study.arms:
            for nfe in study.nfes_for(arm):
                where = eval_dir(out, arm, seed, nfe)
                episodes = where / EPISODES_FILE
                if (where / "summary.json").exists() and len(load_records(episodes)) >= total:
                    continue

                def progress(episodes=episodes):
                    recs = read_jsonl(episodes)
                    wins = sum(bool(r.get("success")) for r in recs)
                    return len(recs), ({"success": f"{wins / len(recs):.2f}"} if recs else {})

                run = run_dir(out, arm, seed)
                jobs.append(Job(f"eval {arm}/seed{seed} NFE {nfe or 'default'}", _eval_child,
                                (str(run), study.suite, study.final_episodes, nfe, str(where),
                                 study.max_episode_steps), where / "eval.log", total, "ep", progress,
                                after=(f"train {arm}/seed{seed}",)))
    return jobs


# ---- results ----------------------------------------------------------------------------------


def pooled(summaries: list[dict]) -> dict:
    """Success pooled over seeds: successes / episodes with the Wilson interval, plus per-seed rates."""
    k = sum(s["overall"]["successes"] for s in summaries)
    n = sum(s["overall"]["n"] for s in summaries)
    lo, hi = wilson_interval(k, n)
    chunks = [s["policy_ms_per_chunk"] for s in summaries if s.get("policy_ms_per_chunk") is not None]
    return {"success": k / n if n else float("nan"), "ci_low": lo, "ci_high": hi, "successes": k, "n": n,
            "seed_success": [s["success_rate"] for s in summaries],
            "ms_per_chunk_eval": sum(chunks) / len(chunks) if chunks else None}


def chunk_latency(policy_dir: Path, dataset: Path, nfe: int | None, repeats: int = 50, warmup: int = 10) -> float:
    """Median ms of one `policy.sample` call at batch 1 (a real observation), after warm-up (the
    first calls of a fresh process run slow: measured 10 ms instead of 6 with 3 warm-up calls)."""

    torch.set_num_threads(1)
    policy = Policy.from_pretrained(policy_dir, allow_backbone=True)  # this study's own run
    batch = first_batch(ChunkDataset(dataset, policy.config.chunk_size, image_keys=list(policy.config.image_keys)), 1)
    return statistics.median(sample_times(policy, batch, nfe, repeats, warmup)) * 1000


def collect_results(study: Study, out: Path, dataset: Path) -> list[dict]:
    """One row per arm × NFE from the finished evaluations (pooled over seeds), with the batch-1
    latency per chunk measured now, in this process alone."""

    rows = []
    for arm in study.arms:
        for nfe in study.nfes_for(arm):
            summaries, latencies = [], []
            for seed in study.seeds:
                policy_dir = ckpt.resolve_policy_dir(run_dir(out, arm, seed))
                # Every episode is on disk already: this only reads and summarizes them.
                summaries.append(evaluate(str(policy_dir), study.suite, study.final_episodes, nfe=nfe,
                                          env=EnvOptions(max_episode_steps=study.max_episode_steps),
                                          run=RunOptions(workers=1, out_dir=eval_dir(out, arm, seed, nfe),
                                                         progress=False)))
                latencies.append(chunk_latency(policy_dir, dataset, nfe))
            used_nfe = nfe if nfe is not None else _default_nfe(policy_dir)
            rows.append({"arm": arm, "label": ARMS[arm].label, "variant": ARMS[arm].variant,
                         "nfe": used_nfe if VARIANTS[ARMS[arm].variant].flow else None,
                         **pooled(summaries), "ms_per_chunk": sum(latencies) / len(latencies),
                         "per_task": _per_task(summaries), **arm_info(policy_dir),
                         "matched_to": match_reference(study, arm), "seeds": len(study.seeds),
                         "ms_per_step": train_step_ms([run_dir(out, arm, seed) for seed in study.seeds])})
    return rows


def train_step_ms(run_dirs: list[Path]) -> float | None:
    """Median training step (ms) over the runs' logged steps: a fair report shows what each arm costs
    to train, not only what it scores. Measured while the other arms trained alongside (see `--workers`)."""
    times = [1000.0 / r["steps_per_s"] for d in run_dirs for r in read_jsonl(Path(d) / TRAIN_LOG)
             if r.get("steps_per_s")]
    return statistics.median(times) if times else None


def arm_info(policy_dir: Path) -> dict:
    """What a fair comparison must show per arm, from its checkpoint's config: trainable parameters,
    expert size, time sampler (flow variants) and source σ."""
    from resvla.policy.config import read_config
    from resvla.policy.match import trainable_parameters

    cfg = read_config(policy_dir)
    flows = VARIANTS[cfg.variant].flow
    return {"params": trainable_parameters(cfg), "expert": f"{cfg.expert_depth} × {cfg.hidden}",
            "time_sampler": cfg.time_sampler if flows else None, "preset": cfg.preset}


def _default_nfe(policy_dir: Path) -> int:
    from resvla.policy.config import read_config

    return read_config(policy_dir).nfe


def _tasks(study: Study) -> list[str]:
    from resvla.envs import get_suite

    return get_suite(study.suite)


def _per_task(summaries: list[dict]) -> dict[str, float]:
    tasks = summaries[0]["per_task"]
    return {t: sum(s["per_task"][t]["successes"] for s in summaries) / max(1, sum(s["per_task"][t]["n"]
                                                                                 for s in summaries))
            for t in tasks}


def curves(study: Study, out: Path) -> dict[str, list[dict]]:
    """Success vs step per arm from the runs' eval.jsonl, pooled over seeds at each step."""

    result = {}
    for arm in study.arms:
        by_step: dict[int, list[dict]] = {}
        for seed in study.seeds:
            for r in read_jsonl(run_dir(out, arm, seed) / EVAL_LOG):
                by_step.setdefault(int(r["step"]), []).append(r)
        points = []
        for step, recs in sorted(by_step.items()):
            n = sum(r["episodes"] for r in recs)
            k = round(sum(r["success"] * r["episodes"] for r in recs))
            lo, hi = wilson_interval(k, n)
            points.append({"step": step, "success": k / n if n else math.nan, "ci_low": lo, "ci_high": hi,
                           "n": n, "seeds": len(recs), "nfe": recs[0].get("nfe")})
        nfe = points[0]["nfe"] if points else None
        label = ARMS[arm].label + (f", NFE {nfe}" if nfe and VARIANTS[ARMS[arm].variant].flow else "")
        result[label] = points
    return result


def run_dir(out: Path, arm: str, seed: int) -> Path:
    return _arm_folder(out / "runs", arm) / f"seed{seed}"


def dataset_dir(out: Path) -> Path:
    return out / "data"


# ---- the whole study --------------------------------------------------------------------------


def run_study(study: Study, out: Path, workers: int = 2, progress: bool = True,
              budget_s: float | None = None, t0: float | None = None, every_s: float = DEFAULT_EVERY_S,
              on_job_done: Callable[[Job], None] | None = None) -> dict:
    """Collect → train + evaluate → results dict (written to OUT/results.json by `write_report`).

    Training runs and final evaluations share `workers` processes: each evaluation starts as soon
    as its policy is trained. `budget_s` and `t0` (when the whole command started) only feed the
    stage headers; every job's bar shows its own ETA (a line every `every_s` seconds where no bar
    shows); `on_job_done(job)` runs as each training or evaluation ends (e.g. to report early results)."""
    start = time.perf_counter()
    walls: dict[str, float] = {}
    stages = Stages(3, budget_s, t0)
    stages.start(f"collect {study.demos_per_task} scripted demos per task of {study.suite}")
    data = collect_data(study, dataset_dir(out), workers, progress)
    walls["collect"] = time.perf_counter() - start

    runs = [(f"{arm}/seed{seed}", train_config(study, arm, seed, data, run_dir(out, arm, seed)))
            for seed in study.seeds for arm in study.arms]
    print("trainable parameters (policy/match.py sizes every arm without an anchor to the study's ResVLA arm):\n"
          + "\n".join(parameter_lines(study, data, out)), flush=True)
    n_evals = sum(len(study.nfes_for(a)) for a in study.arms) * len(study.seeds)
    stages.start(f"train {len(runs)} policies × {study.steps} steps (batch {study.batch_size}) with a closed-loop "
                 f"eval every {study.eval_every} steps, then {n_evals} final evaluations × {study.final_episodes} "
                 f"episodes per task on the same seeds; {workers} processes")
    t = time.perf_counter()
    run_jobs(train_jobs(runs) + eval_jobs(study, out), workers, progress, every_s, on_job_done)
    walls["train_and_evaluate"] = time.perf_counter() - t

    stages.start("summarize, and time one policy call (batch 1) per policy and NFE")
    t = time.perf_counter()
    rows = collect_results(study, out, data)
    walls["summarize"] = time.perf_counter() - t
    walls["total"] = time.perf_counter() - start
    return {"study": as_dict(study), "rows": rows, "curves": curves(study, out), "wall_s": walls,
            "dataset": str(data), "runs": {name: cfg.out for name, cfg in runs}}



# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "\n".join(f"  {k}: {v}" for k, v in QUESTIONS.items()) + (
        "\n\nexpected wall time on a 2-core CPU (defaults, 3 seeds): several hours per preset; "
        "see docs/experiments.md")
    parser.add_argument("preset", choices=sorted(PRESETS), help="which hypothesis to test")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per arm (default: 3)")
    parser.add_argument("--out", default=None, help="output directory (default: runs/experiments/PRESET)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per run (default: 10000)")
    parser.add_argument("--episodes-per-task", type=int, default=None,
                        help="scripted demonstrations per task (default: 50)")
    parser.add_argument("--batch-size", type=int, default=None, help="training batch size (default: 128)")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="final evaluation episodes per task per seed (default: 20)")
    parser.add_argument("--eval-every", type=int, default=None, help="steps between periodic evaluations")
    parser.add_argument("--suite", default=None,
                        help="another task list than the preset's (e.g. a few MT10 tasks, or some mw-lang tasks "
                             "for h1-lang)")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes shared by the training runs and the evaluations (default: 2, one per core)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    tc.add_overrides_argument(parser, "`resvla train` config overrides for every arm, in its names (resvla train "
                                      "--list-keys), e.g. policy.hidden=128 optim.weight_decay=0; policy.* "
                                      "ones change the study's network "
                                      f"(default: {' '.join(flat('policy.', CPU_POLICY))})")


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise UserError("--workers must be ≥ 1")
    study = build_study(args.preset, args.seeds, args.steps, args.episodes_per_task, args.batch_size,
                        args.eval_episodes, args.eval_every, args.suite, getattr(args, "overrides", ()))
    out = Path(args.out or Path("runs") / "experiments" / args.preset)
    load_or_save_study(study, out)
    results = run_study(study, out, workers=args.workers, progress=not args.no_progress)
    report = write_report(results, out, f"Experiment {args.preset}", QUESTIONS[args.preset])

    print("\n" + results_table(results["rows"]))
    print(f"report: {report}  ·  {out / 'results.json'}", file=sys.stderr)
    return 0
