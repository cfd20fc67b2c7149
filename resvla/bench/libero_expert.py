"""Measure the scripted LIBERO expert (success per task over official init states) or the step/render cost.

python -m resvla.bench.libero_expert --suite libero_spatial --episodes 10 --workers 2
python -m resvla.bench.libero_expert --timing
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def _task_job(job: tuple[str, list[int]]) -> list[tuple[str, int, bool, int, int, str]]:
    """All episodes of one task in one env (built once): (task, init state, success, steps, retries, note)."""
    task_id, inits = job
    from resvla.envs.libero.env import LiberoEnv
    from resvla.errors import UserError

    try:
        env = LiberoEnv(task_id, cameras=None)
    except UserError as e:  # a scene that cannot be built (LIBERO-PRO assets not shipped): every episode says why
        return [(task_id, init, False, 0, 0, str(e)) for init in inits]
    out = []
    try:
        for init in inits:
            try:
                env.reset(options={"init_state": init})
                info = {"success": False}
                for _ in range(env.max_episode_steps):
                    _, _, term, trunc, info = env.step(env.expert_action())
                    if term or trunc:
                        break
                out.append((task_id, init, bool(info["success"]), env.steps, env._expert.retries, ""))
            except Exception as e:  # noqa: BLE001 - an unsupported task or a sim error: report, don't hide
                out.append((task_id, init, False, env.steps, 0, str(e).splitlines()[0]))
    finally:
        env.close()
    return out


def measure_expert(
    suite: str, episodes: int, workers: int, tasks: list[int] | None = None, start: int = 0
) -> int:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    from resvla.envs.libero.suites import suite_tasks

    all_tasks = suite_tasks(suite)
    chosen = [all_tasks[i] for i in tasks] if tasks else list(all_tasks)
    inits = list(range(start, start + episodes))
    t0 = time.time()
    results: dict[str, list] = {}
    pending = [t.id for t in chosen]
    for _attempt in range(3):  # a worker that dies (EGL, OOM) loses only its task, which is run again
        if not pending:
            break
        with ProcessPoolExecutor(max(1, workers), mp_context=get_context("spawn")) as pool:
            futs = {pool.submit(_task_job, (tid, inits)): tid for tid in pending}
            for f in as_completed(futs):
                try:
                    results[futs[f]] = f.result()
                    ok = sum(r[2] for r in results[futs[f]])
                    print(
                        f"  {futs[f]}: {ok}/{len(inits)} ({time.time() - t0:.0f} s)",
                        file=sys.stderr,
                        flush=True,
                    )
                except BrokenProcessPool:
                    pass
        pending = [tid for tid in pending if tid not in results]
    print("| task | success | mean steps (successes) | retries | notes |")
    print("|---|---|---|---|---|")
    total = n = 0
    for t in chosen:
        rs = results.get(t.id, [])
        ok = [r for r in rs if r[2]]
        total, n = total + len(ok), n + len(rs)
        steps = sum(r[3] for r in ok) / max(1, len(ok))
        notes = sorted({r[5] for r in rs if r[5]})
        failed = [r[1] for r in rs if not r[2]]
        note = "; ".join(notes) + (f" failed init states {failed}" if failed else "")
        if not rs:
            note = "worker died 3 times"
        print(
            f"| {t.index} {t.name} | {len(ok)}/{len(rs)} | {steps:.0f} | {sum(r[4] for r in rs)} | {note} |"
        )
    print(
        f"\n{suite}: {total}/{n} = {total / max(1, n):.3f} over init states {start}..{start + episodes - 1}, "
        f"{time.time() - t0:.0f} s with {workers} workers",
        flush=True,
    )
    return 0


def measure_timing(task: str = "libero_spatial/0", n: int = 20) -> int:
    """Per-step wall time: physics only, each camera, both, shadows off, image sizes (robosuite's renderer)."""
    from resvla.envs.libero.env import NUM_WAIT_STEPS, WAIT_ACTION, LiberoEnv

    rows = []

    def run(label, **kw):
        env = LiberoEnv(task, **kw)
        t0 = time.perf_counter()
        env.reset(seed=0)
        t_reset = time.perf_counter() - t0
        for _ in range(3):
            env.step(WAIT_ACTION)  # warm-up
        t0 = time.perf_counter()
        for _ in range(n):
            env.step(WAIT_ACTION)
        ms = (time.perf_counter() - t0) / n * 1000
        env.close()
        rows.append((label, ms, t_reset))
        print(f"| {label} | {ms:.0f} | {t_reset:.1f} |", flush=True)

    print(f"task {task}, {n} steps each after {NUM_WAIT_STEPS} wait + 3 warm-up steps, 1 process")
    print("| setting | ms / step | reset s (incl. 10 wait steps) |")
    print("|---|---|---|")
    run("physics only (cameras=None, no GL context)", cameras=None)
    run("physics only, privileged state", cameras=None, observation="privileged")
    for size in (128, 256):
        run(f"agent camera {size}px", cameras=("agent",), image_size=size)
        run(f"wrist camera {size}px", cameras=("wrist",), image_size=size)
        run(f"both cameras {size}px", cameras=("agent", "wrist"), image_size=size)
    run("both cameras 256px, shadows+reflections off", cameras=("agent", "wrist"), fast_render=True)
    run("both cameras 224px", cameras=("agent", "wrist"), image_size=224)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m resvla.bench.libero_expert", description=__doc__.splitlines()[0]
    )
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--episodes", type=int, default=10, help="official init states per task, from --start")
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timing", action="store_true", help="measure step/render time instead")
    p.add_argument("--task", default="libero_spatial/0", help="task for --timing")
    a = p.parse_args(argv)
    from resvla.errors import UserError

    try:
        if a.timing:
            return measure_timing(a.task)
        tasks = [int(x) for x in a.tasks.split(",") if x.strip()] or None
        return measure_expert(a.suite, a.episodes, a.workers, tasks, a.start)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
