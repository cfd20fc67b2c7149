"""`resvla eval`: closed-loop evaluation (Meta-World, LIBERO, ALOHA), with 95 % Wilson intervals.

    resvla eval --policy runs/x --suite mt10 --episodes-per-task 20      # a run dir or a checkpoint dir
    resvla eval --policy expert --suite mt10        # the scripted expert: the sanity row

Every policy sees the same evaluation seeds (`episode_seed(task, "eval", i)`,
disjoint from the training seeds), so two policies' results are paired.

How it runs, in four steps (`evaluate`), each in its own module:
  resolve (`resolve.py`): the tasks, and the policy → what the workers load, its id, its config, the env
    settings it needs;
  plan (`plan.py`): the episodes wanted, less those already in `OUT/episodes.jsonl` (a resume, refused
    when the file holds another evaluation);
  run (`workers.py`): in this process or in worker processes (2 by default), each stepping several
    environments in lock-step (`rollout.py`), a controller planning the chunks of every environment that
    needs one (`controllers.py`: an `ActionChunkBroker` keeps one action queue per environment, because
    episodes end at different times). Each finished episode is appended as one JSON line to
    `OUT/episodes.jsonl` and flushed, so an interrupted evaluation resumes where it stopped;
  summarize (`summary.py`): `OUT/summary.{md,json}`.
What changes an episode is `EnvOptions`, how it runs `RunOptions` (`options.py`).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from resvla.common.lock import DirLock
from resvla.envs import simulator_for
from resvla.envs.protocol import RENDERS
from resvla.errors import UserError
from resvla.eval.options import EnvOptions, RunOptions
from resvla.eval.plan import EPISODES_FILE, plan_episodes
from resvla.eval.resolve import (
    EXPERT,
    env_settings_for,
    instructions_digest,
    render_warning,
    resolve_policy,
    resolve_tasks,
    seen_camera,
)
from resvla.eval.rollout import WorkerSpec, episode_settings
from resvla.eval.summary import summarize_plan, summary_markdown
from resvla.eval.workers import run_plan
from resvla.policy import COMPILE_BACKENDS


def evaluate(policy, tasks: str | Sequence[str], episodes_per_task: int, *, nfe: int | None = None,
             env: EnvOptions | None = None, run: RunOptions | None = None) -> dict:
    """Evaluate `policy` closed-loop: a checkpoint (or run) directory, "expert", a `Policy`
    object, or the ws://HOST:PORT address of a `resvla serve` server (with `run.token`), sampling
    with `nfe` Euler steps (None: the policy's own).

    `tasks`: a suite name ("mt10"), a task name, a comma list, or a list of task names.
    `env` (default `EnvOptions()`) says what changes the episodes (seeds, perturbations, instructions,
    render, step limit), `run` (default `RunOptions()`) how they run (workers, device, output directory:
    with one, episodes are logged to `out_dir/episodes.jsonl`, a rerun resumes, and `summary.{md,json}`
    are written). Returns the summary dict.

    `run.policy_in`: "workers" — each worker process loads its own policy copy (CPU: the policy's compute
    spreads over the cores); "main" — the policy is loaded once, in this process, on `run.device`, and the
    workers only step environments, sending it their observations (a GPU, a VLM: `workers` then scales
    simulators, not models); "auto" — main on a CUDA device, else workers. Both run the same episodes.
    """
    if episodes_per_task < 1:
        raise UserError(f"episodes per task must be ≥ 1, got {episodes_per_task}")
    env, run = env or EnvOptions(), run or RunOptions()
    policy_in = run.policy_home
    suite, task_list = resolve_tasks(tasks)
    out = run.out

    # policy_in="main": an in-memory policy stays where it is (not saved for the workers to load)
    resolved = resolve_policy(policy, nfe=nfe, workers=1 if policy_in == "main" else run.workers, token=run.token)
    lock = DirLock(out, "evaluation") if out is not None else None  # one writer per output directory
    try:
        # The inputs are checked before the lock creates the output directory: a refusal leaves nothing.
        settings = env_settings_for(resolved, task_list, env, videos=run.videos)
        if (warning := render_warning(resolved, settings.render)) is not None:
            print(warning, file=sys.stderr, flush=True)
        if lock is not None:
            lock.acquire()  # before episodes.jsonl is read: a second `eval --out` is refused, naming the first
        spec = WorkerSpec(
            policy_dir=resolved.policy_dir, policy_id=resolved.policy_id, nfe=resolved.nfe, env=settings,
            policy_camera=seen_camera(resolved, settings), envs_per_worker=run.envs_per_worker,
            video_dir=str(out / "videos") if out and run.videos else None, videos=run.videos, device=run.device,
            server=resolved.server, token=run.token, allow_backbone=run.allow_backbone or resolved.allow_backbone,
            served_config=resolved.config if policy_in == "main" and resolved.server is None else None,
            compile=run.compile, instructions_digest=instructions_digest(settings.perturb_instructions),
        )
        plan = plan_episodes(task_list, episodes_per_task, episode_settings(spec), seed_offset=env.seed_offset, out=out)
        run_plan(spec, plan, run.workers, progress=run.progress, in_memory_policy=resolved.in_memory)
        return summarize_plan(plan, {"suite": suite, "episodes_per_task": episodes_per_task,
                                     "seed_offset": env.seed_offset, "policy_path": resolved.path})
    finally:
        resolved.close()
        if lock is not None:
            lock.release()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text)[:60]


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", default=None,
                        help="a checkpoint directory (config.json + model.safetensors) or a training run directory "
                             "(its latest checkpoint), a hub id org/name, or 'expert' for the simulator's scripted expert (the sanity row)")
    parser.add_argument("--suite", default="mt10",
                        help="a suite (mt10, mt50, mw-lang, mw-obstacle, libero_spatial|object|goal|10|90, aloha-transfer-cube, aloha-insertion), a task (reach-v3, libero_spatial/0) or a comma list of one simulator's (default: mt10)")
    parser.add_argument("--episodes-per-task", type=int, default=None,
                        help="episodes per task, on the fixed evaluation seeds (default: the simulator's: 50 on LIBERO, "
                             "the standard protocol's trials = its 50 official initial states; 20 on Meta-World and ALOHA)")
    parser.add_argument("--nfe", type=int, default=None,
                        help="Euler steps of the flow at inference (default: the checkpoint's nfe)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2; 1 runs in-process)")
    parser.add_argument("--envs-per-worker", type=int, default=4,
                        help="environments each worker steps in lock-step, batching the policy calls (default: 4)")
    parser.add_argument("--out", default=None,
                        help="output directory for episodes.jsonl, summary.{md,json} and videos/; rerunning "
                             "into it resumes (default: CHECKPOINT/eval-SUITE[-nfeK], or runs/eval/expert-SUITE)")
    parser.add_argument("--videos", type=int, default=0, metavar="K",
                        help="save mp4 videos of the first K episodes of each task in OUT/videos (default: 0)")
    parser.add_argument("--camera", default=None,
                        help="camera to render: for an image policy this replaces its own camera (a viewpoint "
                             "test); otherwise the videos' camera (default: the policy's, or corner2)")
    parser.add_argument("--seed-offset", type=int, default=0,
                        help="use evaluation seeds from this index on (default: 0; same seeds for every policy)")
    parser.add_argument("--perturb", default=None, metavar="AXIS[=SEVERITY],...",
                        help="evaluate under robustness perturbations: camera, robot, language, light, background, "
                             "sensor_noise, layout, each with a severity (docs/robustness.md), e.g. camera=2,light")
    parser.add_argument("--instructions", default=None, metavar="JSON",
                        help="instructions for the language perturbation: a JSON object, task → list of instructions; "
                             "needs --perturb language=N (N ≥ 1), refused without it. Its content is a setting of "
                             "the evaluation: resuming --out with another file is refused")
    parser.add_argument("--paraphrase", action="store_true",
                        help="give each episode a paraphrased instruction (chosen from its seed)")
    parser.add_argument("--render", default="protocol", choices=RENDERS,
                        help="how frames are drawn: protocol (default, the benchmark's) or simplified (LIBERO only: "
                             "decimated visual meshes, docs/libero.md); a setting of the evaluation, as --perturb")
    parser.add_argument("--device", default="cpu", help="torch device for the policy (default: cpu)")
    parser.add_argument("--policy-in", default="auto", choices=["auto", "main", "workers"],
                        help="main: load the policy once, in this process, and let the workers only step environments "
                             "(one model copy: a VLM on a GPU); workers: a copy per worker; auto (default): main on a "
                             "CUDA device, else workers")
    parser.add_argument("--allow-backbone", action="store_true",
                        help="let the checkpoint load the backbone model its config.json names (a Qwen-VL "
                             "directory or hub id); off by default, as a downloaded checkpoint is not trusted")
    parser.add_argument("--server", default=None, metavar="ws://HOST:PORT",
                        help="evaluate the policy a `resvla serve` server serves, instead of --policy "
                             "(same seeds and noise: the same episodes as evaluating its checkpoint locally)")
    parser.add_argument("--token", default=os.environ.get("RESVLA_TOKEN"),
                        help="the server's shared token (default: $RESVLA_TOKEN)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="episode step limit (default: the simulator's, 300 for Meta-World); an episode ends at its "
                             "first success")
    parser.add_argument("--compile", nargs="?", const="trace", default=None, choices=COMPILE_BACKENDS,
                        help="run the policy's inference as compiled graphs (Policy.compile_inference, docs/speed.md): "
                             "trace (torch.jit, the default of --compile; ≈0.1–1 s a shape) or inductor (AOTInductor, "
                             "C++, ≈2× faster at batch 1, ≈10–40 s a shape); the same episodes within float "
                             "tolerance. Off by default")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _default_episodes(suite: str) -> int:
    return int(simulator_for(suite).eval_episodes)


def _default_out(policy: str, suite: str, nfe: int | None) -> Path:
    name = f"eval-{_slug(suite)}" + (f"-nfe{nfe}" if nfe is not None else "")
    if policy == EXPERT:
        return Path("runs") / "eval" / f"expert-{_slug(suite)}"
    if policy.startswith(("ws://", "wss://")):
        return Path("runs") / "eval" / f"server-{_slug(policy.split('://', 1)[1])}-{name}"
    return Path(policy) / name


def run(args: argparse.Namespace) -> int:
    if (args.policy is None) == (args.server is None):
        raise UserError("give either --policy (a checkpoint or 'expert') or --server ws://HOST:PORT")
    policy = args.policy if args.server is None else args.server
    if args.server is not None and not args.server.startswith(("ws://", "wss://")):
        raise UserError(f"--server {args.server!r} must look like ws://HOST:PORT")
    out = Path(args.out) if args.out else _default_out(policy, args.suite, args.nfe)
    env = EnvOptions(seed_offset=args.seed_offset, camera=args.camera, paraphrase=args.paraphrase,
                     max_episode_steps=args.max_steps, perturb=args.perturb, perturb_instructions=args.instructions,
                     render=getattr(args, "render", "protocol"))
    run_options = RunOptions(workers=args.workers, envs_per_worker=args.envs_per_worker, out_dir=out,
                             videos=args.videos, progress=not args.no_progress, device=args.device,
                             policy_in=getattr(args, "policy_in", "auto"), compile=getattr(args, "compile", None),
                             token=args.token, allow_backbone=args.allow_backbone)
    summary = evaluate(policy, args.suite, args.episodes_per_task or _default_episodes(args.suite), nfe=args.nfe,
                       env=env, run=run_options)
    print(summary_markdown(summary))
    print(f"results: {out / 'summary.md'}  ·  {out / EPISODES_FILE}", file=sys.stderr)
    return 0


