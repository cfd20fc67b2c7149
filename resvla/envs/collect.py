"""`resvla collect`: scripted demonstrations (Meta-World, LIBERO, ALOHA) → a LeRobotDataset v3.

Attempt k of task t runs on the training seed `episode_seed(t, "train", k, seed)`; only
successful episodes are kept, and each task gets the first N successful attempts (by k),
so the dataset depends only on the parameters, never on scheduling or on interruptions.

Resumable: every finished attempt is written atomically to `<out>.staging/` (one .npz per
success, a small .failed marker otherwise) and skipped on a re-run. Only when every task
is done is the dataset assembled (the writer builds it in a temporary folder and renames
it onto `<out>`); the staging folder is then removed.

One module (over 500 lines) because it is one pipeline: the settings, the attempts' staging files, the
plan and the assembled dataset must agree on what decides a collection's content, and splitting them
would scatter that one contract across files.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from resvla.common.atomic import write_atomically
from resvla.common.diskerrors import disk_errors
from resvla.common.heartbeat import Heartbeat, rate_eta
from resvla.common.processes import process_pool
from resvla.envs import episode_seed, get_suite, make_env, simulator_for
from resvla.envs.metaworld.styles import STYLES, Demonstrator, StyleConfig, style_config
from resvla.envs.protocol import RENDERS, STATE, STATE_KINDS, EnvSettings, Simulator, common_max_episode_steps
from resvla.errors import UserError

STAGING_VERSION = 1

DEFAULT_CAMERAS = "default"  # the simulator's own cameras (Simulator.default_cameras)


# ---- the demonstrator: one place that decides the recorded action --------------------------------


class CleanDemonstrator:
    """The scripted expert as is. Other styles (resvla.envs.metaworld.styles) have the same interface:
    `reset(seed)` after `env.reset(seed=seed)`, then `act()` once per step."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed: int) -> None:
        pass

    def act(self) -> np.ndarray:
        return self.env.expert_action()


def _style(style):
    """(metadata for info.json, factory env → demonstrator) of a style name or StyleConfig."""
    if (getattr(style, "name", style) or "clean") == "clean":
        return {"name": "clean"}, CleanDemonstrator
    cfg = style if isinstance(style, StyleConfig) else style_config(str(style))
    return cfg.metadata(), lambda env: Demonstrator(env, cfg)


def record_episode(env, demonstrator, seed: int) -> dict:
    """Run one demonstration from `seed` until success or the step cap; the arrays hold the
    observation before each action and the action executed."""
    obs, _ = env.reset(seed=seed)
    demonstrator.reset(seed)
    keys = [k for k in obs if k != "task"]
    frames: dict[str, list] = {k: [] for k in (*keys, "action")}
    success = False
    for _ in range(env.max_episode_steps):
        action = np.asarray(demonstrator.act(), dtype=np.float32)
        for k in keys:
            frames[k].append(obs[k])
        frames["action"].append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            success = bool(info["success"])
            break
    out = {k: np.stack(v) for k, v in frames.items()}
    return {"frames": out, "success": success, "instruction": env.instruction, "seed": int(seed)}


# ---- settings: everything that decides a collection's content -----------------------------------


@dataclass(frozen=True)
class CollectSettings:
    """A collection's settings (picklable: workers get them). `record()` is what meta/resvla.json
    and the staging folder's params.json hold, so a rerun can tell it is the same."""

    suite: str
    tasks: tuple[str, ...]
    episodes_per_task: int
    env: EnvSettings
    video: bool  # frames as mp4 (only with a camera)
    seed: int  # the family of training seeds
    style: Any  # a style name or a StyleConfig (resvla.envs.metaworld.styles)
    max_attempts: int
    simulator: str  # name and version, e.g. "metaworld 3.1.1"

    def record(self) -> dict:
        env = self.env
        return {
            "format": "resvla-collect/1",
            "suite": self.suite,
            "tasks": list(self.tasks),
            "episodes_per_task": self.episodes_per_task,
            "camera": env.camera,
            **({"cameras": list(env.cameras)} if len(env.cameras) > 1 else {}),
            "image_size": env.image_size if env.camera is not None else None,
            "full_state": env.full_state,
            **({"state": env.state} if env.state not in ("proprio", "full") else {}),
            **({"render": env.render} if env.render != "protocol" else {}),  # absent: the protocol's frames
            "video": self.video,
            "seed": self.seed,
            "seed_split": "train",
            "style": _style(self.style)[0],
            "paraphrase": env.paraphrase,
            "max_attempts": self.max_attempts,
            "max_episode_steps": env.max_episode_steps,
            "simulator": self.simulator,
        }


def collection_settings(
    suite: str,
    episodes_per_task: int,
    *,
    camera: str | Sequence[str] | None = DEFAULT_CAMERAS,
    image_size: int | None = None,
    full_state: bool = False,
    state: str | None = None,
    video: bool = False,
    seed: int = 0,
    style="clean",
    paraphrase: bool = False,
    max_attempts: int | None = None,
    max_episode_steps: int | None = None,
    render: str = "protocol",
) -> CollectSettings:
    """Resolve `collect`'s arguments (UserError for what cannot be collected). `camera`: a camera, a
    list or comma list of them, None for a state-only dataset, or DEFAULT_CAMERAS (the simulator's
    own: Meta-World corner2, LIBERO agent + wrist, ALOHA top). `state`: the state kind (proprio,
    full, privileged); `full_state=True` is Meta-World's `state="full"`. `render`: how frames are drawn
    (`EnvSettings.render`; recorded only when not the protocol's, so earlier datasets still match)."""
    if episodes_per_task < 1:
        raise UserError("--episodes-per-task must be at least 1")
    simulator = simulator_for(suite)
    if camera == DEFAULT_CAMERAS:
        cameras = tuple(simulator.default_cameras)
    elif camera is None:
        cameras = ()
    else:
        cameras = tuple(c.strip() for c in camera.split(",")) if isinstance(camera, str) else tuple(camera)
    for c in cameras:
        if c not in simulator.cameras:
            raise UserError(f"unknown camera {c!r}; choose from {', '.join(simulator.cameras)}")
    if _style(style)[0]["name"] != "clean" and not simulator.styled_expert:
        raise UserError(f"demonstration styles other than clean are built for Meta-World, not {simulator.name}")
    tasks = tuple(get_suite(suite))
    cap = max_attempts if max_attempts is not None else 2 * episodes_per_task + 10
    if cap < episodes_per_task:
        raise UserError(f"--max-attempts ({cap}) must be at least --episodes-per-task ({episodes_per_task})")
    env = EnvSettings(
        cameras=cameras,
        # The simulator's own size by default (Meta-World 96, LIBERO the protocol's 256); no camera: unused.
        image_size=int(image_size or simulator.default_image_size) if cameras else 96,
        state=state or ("full" if full_state else "proprio"),
        paraphrase=paraphrase,
        max_episode_steps=max_episode_steps or None,
        render=render,
    ).check_render(simulator)
    steps = common_max_episode_steps(simulator, tasks, env)
    return CollectSettings(
        suite=suite, tasks=tasks, episodes_per_task=int(episodes_per_task), env=env.replace(max_episode_steps=steps),
        video=bool(video) and bool(cameras), seed=int(seed), style=style, max_attempts=int(cap),
        simulator=simulator.version(),
    )


def collection_params(suite: str, episodes_per_task: int, **options) -> dict:
    """Everything that decides a collection's content, as recorded in meta/resvla.json
    (`collection_settings`'s keywords)."""
    return collection_settings(suite, episodes_per_task, **options).record()


# ---- workers -------------------------------------------------------------------------------------

_ENVS: OrderedDict = OrderedDict()  # (task, env settings, style) → (env, demonstrator), per process, a few at a time
_KEEP_ENVS = 2


def _env_for(settings: CollectSettings, task: str):
    # Keyed by everything the env and demonstrator depend on: an in-process collect (workers=1)
    # may follow another with other settings in the same process.
    key = (task, settings.env, repr(settings.style))
    if key in _ENVS:
        _ENVS.move_to_end(key)
        return _ENVS[key]
    env = make_env(task, settings.env)
    _ENVS[key] = (env, _style(settings.style)[1](env))
    while len(_ENVS) > _KEEP_ENVS:
        _ENVS.popitem(last=False)[1][0].close()
    return _ENVS[key]


def _npz_bytes(**arrays) -> bytes:
    """np.savez_compressed into memory: writing it to the file directly, a full disk left numpy's ZipFile
    open on the closed file, and its __del__ printed two "Exception ignored … seek of closed file" tracebacks
    after the one-line error. An attempt is a few MB."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def run_attempt(settings: CollectSettings, task: str, k: int, path: str) -> tuple[str, int, bool, int]:
    """Attempt k of `task`: record it and stage the result at `path` (.npz or .failed)."""
    env, demo = _env_for(settings, task)
    seed = episode_seed(task, "train", k, base_seed=settings.seed)
    ep = record_episode(env, demo, seed)
    steps = len(ep["frames"]["action"])
    base = Path(path)
    if ep["success"]:
        arrays = {f"frame/{key}": v for key, v in ep["frames"].items()}
        data = _npz_bytes(**arrays, instruction=np.array(ep["instruction"]), seed=np.array(seed, np.int64))
        write_atomically(base.with_suffix(".npz"), lambda f: f.write(data))
    else:
        note = json.dumps({"seed": seed, "steps": steps}).encode()
        write_atomically(base.with_suffix(".failed"), lambda f: f.write(note))
    return task, k, ep["success"], steps


class _InlineExecutor:
    """`workers=1`: run attempts in this process (same code path, easy to debug)."""

    def submit(self, fn, *args) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as e:  # handed to the caller through the future
            fut.set_exception(e)
        return fut

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


# ---- staging, plan, dataset ----------------------------------------------------------------------


def _task_dir(staging: Path, task: str) -> Path:
    return staging / task.replace("/", "__")


def _scan(staging: Path, task: str) -> dict[int, bool]:
    """Attempts already staged for `task`: k → success (half-written temp files are dropped)."""
    folder = _task_dir(staging, task)
    done: dict[int, bool] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            if ".tmp-" in p.name:
                p.unlink(missing_ok=True)
            elif p.suffix in (".npz", ".failed") and p.stem.isdigit():
                done[int(p.stem)] = p.suffix == ".npz"
    return done


def _mismatch(have: dict, want: dict) -> str:
    keys = [k for k in want if have.get(k) != want[k]]
    return ", ".join(f"{k}: {have.get(k)!r} there, {want[k]!r} now" for k in keys)


def _prepare_staging(staging: Path, params: dict) -> None:
    marker = staging / "params.json"
    if marker.exists():
        have = json.loads(marker.read_text())
        if have != params:
            raise UserError(
                f"{staging} holds a collection with other parameters ({_mismatch(have, params)}); "
                "re-run with the same parameters to resume it, or delete that folder"
            )
        return
    staging.mkdir(parents=True, exist_ok=True)
    write_atomically(marker, lambda f: f.write(json.dumps(params, indent=1).encode()))


def _existing_dataset(out: Path, params: dict) -> bool:
    """True if `out` already holds this collection; UserError if it holds something else."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return False
    info_path = out / "meta" / "info.json"
    if not info_path.is_file():
        raise UserError(f"{out} exists and is not a dataset; choose another --out or remove it")
    from resvla.data.reader import read_resvla_meta  # meta/resvla.json, or an older info.json["resvla"]

    have = read_resvla_meta(out)
    have = {k: have.get(k) for k in params}
    if have != params:
        raise UserError(
            f"{out} holds a dataset collected with other parameters ({_mismatch(have, params)}); "
            "choose another --out or remove it"
        )
    return True


def state_layout(simulator: Simulator, settings: EnvSettings, tasks=()) -> list[str]:
    """The state names every one of `tasks` gives (one layout: one dataset). Asked of the simulator
    before anything is collected (LIBERO builds each task's env once for its privileged state), so a
    suite whose tasks differ is refused in one line at the start, not after the whole collection."""
    layouts: dict[tuple, list] = {}
    for t in tasks or [None]:
        layouts.setdefault(tuple(simulator.state_names(settings, task=t)), []).append(t)
    if len(layouts) > 1:
        groups = "; ".join(f"{len(names)}-d: {', '.join(map(str, ts[:3]))}{', …' if len(ts) > 3 else ''}"
                           for names, ts in layouts.items())
        raise UserError(f"these tasks' {settings.state} states differ (their objects differ: {groups}): collect "
                        "them into separate datasets, or use --state proprio")
    return list(next(iter(layouts)))


def features(simulator: Simulator, settings: EnvSettings, tasks=(), state_names=None) -> dict:
    """The dataset's features for envs producing `settings` (one state layout for all `tasks`;
    `state_names`: that layout, when already known)."""
    names = list(state_names) if state_names is not None else state_layout(simulator, settings, tasks)
    feats = {}
    for key in map(simulator.image_key, settings.cameras):
        s = settings.image_size
        feats[key] = {"dtype": "image", "shape": [s, s, 3], "names": ["height", "width", "channels"]}
    feats[STATE] = {"dtype": "float32", "shape": [len(names)], "names": names}
    feats["action"] = {"dtype": "float32", "shape": [len(simulator.action_names)],
                       "names": list(simulator.action_names)}
    return feats


@dataclass
class CollectPlan:
    """Where a collection stands: its staging folder and the attempts already staged there."""

    out: Path
    staging: Path
    done: dict[str, dict[int, bool]]  # task → attempt k → success

    def wins(self, task: str) -> int:
        return sum(self.done[task].values())


def plan_collection(settings: CollectSettings, out: Path) -> CollectPlan | None:
    """None when `out` already holds this collection; else the staging folder, prepared (a
    resume finds its staged attempts)."""
    params = settings.record()
    if _existing_dataset(out, params):
        return None
    staging = out.with_name(out.name + ".staging")
    _prepare_staging(staging, params)
    done = {t: _scan(staging, t) for t in settings.tasks}
    for t in settings.tasks:
        _task_dir(staging, t).mkdir(exist_ok=True)
    return CollectPlan(out, staging, done)


def run_collection(settings: CollectSettings, plan: CollectPlan, workers: int, progress: bool) -> None:
    """Run attempts (staging each) until every task has N successes or ran out of attempts."""
    n, cap, tasks, done = settings.episodes_per_task, settings.max_attempts, settings.tasks, plan.done
    next_k = dict.fromkeys(tasks, 0)
    running = dict.fromkeys(tasks, 0)
    bar = tqdm(total=n * len(tasks), initial=sum(min(n, plan.wins(t)) for t in tasks), desc="collect", unit="ep",
               disable=None if progress else True, dynamic_ncols=True)
    beat = Heartbeat(bars=progress)  # a line a minute where the bar does not show (a log file, --no-progress)
    first = sum(min(n, plan.wins(t)) for t in tasks)
    workers = max(1, int(workers))
    pool = _InlineExecutor() if workers == 1 else process_pool(workers)

    def line() -> str:
        wins = sum(min(n, plan.wins(t)) for t in tasks)
        failed = sum(len(d) - sum(d.values()) for d in done.values())
        return (f"collect: {wins}/{n * len(tasks)} episodes · {failed} failed attempts · "
                + rate_eta(wins - first, n * len(tasks) - first, beat.elapsed(), "ep"))
    pending: dict[Future, str] = {}

    def submit_more() -> None:
        # Enough attempts in flight for N successes; failures free a slot for the next seed.
        for t in tasks:
            while plan.wins(t) + running[t] < n and next_k[t] < cap and len(pending) < 2 * workers:
                k = next_k[t]
                next_k[t] += 1
                if k in done[t]:
                    continue
                path = str(_task_dir(plan.staging, t) / f"{k:06d}")
                pending[pool.submit(run_attempt, settings, t, k, path)] = t
                running[t] += 1

    try:
        submit_more()
        while pending:
            finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in finished:
                t = pending.pop(fut)
                running[t] -= 1
                task, k, success, _ = fut.result()
                done[task][k] = success
                if success:
                    bar.update(1)
                bar.set_postfix(failed=sum(len(d) - sum(d.values()) for d in done.values()), refresh=False)
            beat.tick(line)
            submit_more()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()


@dataclass(frozen=True)
class CollectOutcome:
    chosen: dict[str, list[int]]  # task → the attempts kept (the first N successes by k)
    failures: dict[str, int]  # task → failed attempts
    short: dict[str, int]  # task → successes missing after max_attempts


def summarize_collection(settings: CollectSettings, plan: CollectPlan) -> CollectOutcome:
    n, done = settings.episodes_per_task, plan.done
    chosen = {t: sorted(k for k, ok in done[t].items() if ok)[:n] for t in settings.tasks}
    failures = {t: len(done[t]) - sum(done[t].values()) for t in settings.tasks}
    short = {t: n - len(ks) for t, ks in chosen.items() if len(ks) < n}
    return CollectOutcome(chosen, failures, short)


def _assemble(settings: CollectSettings, plan: CollectPlan, outcome: CollectOutcome, state_names=None) -> None:
    # Imported here, in the parent only: pandas and pyarrow cost 0.75 s (python -X importtime), which
    # every spawned worker would pay on importing this module, and workers never write the dataset.
    from resvla.data.writer import DatasetWriter

    simulator = simulator_for(settings.suite)
    seeds = {
        t: [episode_seed(t, "train", k, base_seed=settings.seed) for k in ks] for t, ks in outcome.chosen.items()
    }
    extra = {"failed_attempts": outcome.failures, "shortfall": outcome.short}
    meta = {**settings.record(), **extra, "episode_seeds": seeds}
    writer = DatasetWriter(plan.out, fps=simulator.fps, robot_type=simulator.robot_type,
                           features=features(simulator, settings.env, settings.tasks, state_names), video=settings.video, resvla_meta=meta)
    try:
        for task, ks in outcome.chosen.items():
            for k, seed in zip(ks, seeds[task]):
                with np.load(_task_dir(plan.staging, task) / f"{k:06d}.npz", allow_pickle=False) as z:
                    if int(z["seed"]) != seed:
                        raise UserError(
                            f"staged episode {task} #{k} has seed {int(z['seed'])}, expected {seed}"
                        )
                    frames = {
                        key.removeprefix("frame/"): z[key] for key in z.files if key.startswith("frame/")
                    }
                    writer.add_episode(frames, task=str(z["instruction"]))
        writer.finalize()
    except BaseException:
        writer.abort()
        raise


def collect(
    suite: str,
    episodes_per_task: int,
    out,
    *,
    camera: str | Sequence[str] | None = DEFAULT_CAMERAS,
    image_size: int | None = None,
    full_state: bool = False,
    state: str | None = None,
    video: bool = False,
    workers: int = 2,
    seed: int = 0,
    style="clean",
    paraphrase: bool = False,
    max_attempts: int | None = None,
    max_episode_steps: int | None = None,
    render: str = "protocol",
    progress: bool = True,
) -> Path:
    """Collect `episodes_per_task` successful demonstrations of every task of `suite` into `out`."""
    out = Path(out)
    settings = collection_settings(
        suite, episodes_per_task, camera=camera, image_size=image_size, full_state=full_state, state=state,
        video=video,
        seed=seed, style=style, paraphrase=paraphrase, max_attempts=max_attempts,
        max_episode_steps=max_episode_steps, render=render,
    )
    if _existing_dataset(out, settings.record()):
        if progress:
            print(f"{out} already holds this collection ({len(settings.tasks)} tasks); nothing to do")
        return out
    # One state layout for every task, checked before the first attempt (and before staging).
    names = state_layout(simulator_for(suite), settings.env, settings.tasks)
    plan = plan_collection(settings, out)
    if plan is None:  # written meanwhile by another collect into the same --out
        return out
    # A full disk or a forbidden path (in a worker or here): one line; the staged attempts stay, so the
    # same command resumes once there is room.
    kept = (f"the attempts staged so far in {plan.staging} are kept; free space and rerun the same command "
            "to resume")
    with disk_errors(f"collecting into {out}", kept=kept):
        run_collection(settings, plan, workers, progress)
    outcome = summarize_collection(settings, plan)
    if not any(outcome.chosen.values()):
        raise UserError(f"no successful demonstration in {settings.max_attempts} attempts per task; nothing to write")
    with disk_errors(f"writing the dataset {out}", kept=f"nothing was written at {out}; {kept}"):
        _assemble(settings, plan, outcome, names)
    shutil.rmtree(plan.staging, ignore_errors=True)
    if progress:
        _report(out, outcome, settings.max_attempts)
    return out


def _report(out: Path, outcome: CollectOutcome, cap: int) -> None:
    total = sum(len(v) for v in outcome.chosen.values())
    print(f"wrote {out}: {total} episodes of {len(outcome.chosen)} tasks")
    failed = {t: f for t, f in outcome.failures.items() if f}
    if failed:
        print(
            "failed attempts (retried with the next seed): "
            + ", ".join(f"{t} {f}" for t, f in failed.items())
        )
    for t, missing in outcome.short.items():
        print(f"warning: {t}: {missing} episode(s) short after {cap} attempts", file=sys.stderr)


# ---- CLI -----------------------------------------------------------------------------------------


class _HelpWithDefaults(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults appended to every option's help, except where the help already says its default."""

    def _get_help_string(self, action):
        return action.help if "default" in (action.help or "") else super()._get_help_string(action)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = _HelpWithDefaults
    parser.add_argument(
        "--suite", default="mt10", help="a suite (mt10, mt50, mw-lang, mw-obstacle, libero_spatial|object|goal|10|90, aloha-transfer-cube, aloha-insertion), a task or a comma list"
    )
    parser.add_argument(
        "--episodes-per-task", type=int, default=50, help="successful demonstrations per task"
    )
    parser.add_argument("--out", required=True, help="dataset folder to create (LeRobotDataset v3)")
    parser.add_argument("--camera", default=DEFAULT_CAMERAS, metavar="CAM[,CAM]",
                        help="camera(s) to record; 'default' is the simulator's own (Meta-World corner2, LIBERO "
                             "agent,wrist, ALOHA top)")
    parser.add_argument("--image-size", type=int, default=None,
                        help="square image side in pixels (default: the simulator's: Meta-World 96, LIBERO 256, ALOHA 96)")
    parser.add_argument("--no-images", action="store_true", help="record no camera (state-only dataset)")
    parser.add_argument("--render", default="protocol", choices=RENDERS,
                        help="how frames are drawn: protocol (the benchmark's scene) or simplified (LIBERO only: "
                             "decimated visual meshes, docs/libero.md; recorded in meta/resvla.json)")
    parser.add_argument(
        "--full-state", action="store_true", help="record the 39-d Meta-World state (goal included)"
    )
    parser.add_argument("--state", default=None, choices=STATE_KINDS,
                        help="state kind: proprio (the robot's own sensors), full (Meta-World's 39-d), "
                             "privileged (LIBERO: robot state + object poses) (default: proprio, or full with "
                             "--full-state)")
    parser.add_argument("--video", action="store_true", help="store frames as AV1 mp4 instead of PNG")
    parser.add_argument("--workers", type=int, default=2, help="simulator processes")
    parser.add_argument("--seed", type=int, default=0, help="seed family of the training episodes")
    d = StyleConfig()
    parser.add_argument(
        "--style",
        default="clean",
        choices=STYLES,
        help="demonstration style (resvla/envs/styles.py, docs/styles.md): clean = the scripted expert; "
        "noisy = OU-perturbed actions the expert corrects; multimodal = a random via-point route per "
        "episode; mixed = both",
    )
    parser.add_argument("--style-noise-scale", type=float, default=d.noise_scale,
                        help="noisy/mixed: stationary std of the OU perturbation (action units)")
    parser.add_argument("--style-noise-tau", type=float, default=d.noise_tau,
                        help="noisy/mixed: OU time constant in control steps")
    parser.add_argument("--style-modes", type=int, default=d.modes,
                        help="multimodal/mixed: via-points to choose from (left, right, above, …)")
    parser.add_argument("--style-via-offset", type=float, default=d.via_offset,
                        help="multimodal/mixed: via-point distance from the start→object line (m)")
    parser.add_argument(
        "--paraphrase", action="store_true", help="give each episode a paraphrased instruction"
    )
    parser.add_argument(
        "--max-attempts", type=int, default=None, help="attempts per task before giving up (default 2N+10)"
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="step cap per episode (default: the env's)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _style_from_args(args):
    return style_config(args.style, noise_scale=args.style_noise_scale, noise_tau=args.style_noise_tau,
                        modes=args.style_modes, via_offset=args.style_via_offset)


def run(args) -> int:
    collect(
        args.suite,
        args.episodes_per_task,
        args.out,
        camera=None if args.no_images else args.camera,
        image_size=args.image_size,
        full_state=args.full_state,
        state=args.state,
        video=args.video,
        workers=args.workers,
        seed=args.seed,
        style=_style_from_args(args),
        paraphrase=args.paraphrase,
        max_attempts=args.max_attempts,
        max_episode_steps=args.max_steps,
        render=args.render,
        progress=not args.no_progress,
    )
    return 0
