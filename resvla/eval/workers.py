"""Running an evaluation's pending episodes: in this process (one worker: no spawn cost, an in-memory
policy as it is) or in spawned worker processes, each with a fixed share of the episodes. Records come
back over a queue and are logged as they arrive; a worker's one-line error is the evaluation's, any
other failure carries its traceback, and orphaned workers stop when their parent dies.

With policy_in="main" the policy runs once, in this process, and the workers send it their
observations (`_MainProcessPolicy`): one model copy however many simulators step."""

from __future__ import annotations

import collections
import dataclasses
import multiprocessing as mp
import os
import queue as queue_lib
import sys
import traceback
from collections.abc import Callable

from tqdm.auto import tqdm

from resvla.common.heartbeat import Heartbeat, rate_eta
from resvla.common.processes import die_with_parent
from resvla.errors import UserError
from resvla.eval.controllers import count_loads, policy_loads
from resvla.eval.plan import EPISODES_FILE, Episode, EpisodeLog, EvalPlan
from resvla.eval.rollout import WorkerSpec, run_episodes, spec_policy


def run_plan(spec: WorkerSpec, plan: EvalPlan, workers: int, *, progress: bool = True,
             in_memory_policy=None) -> None:
    """Run `plan`'s pending episodes; each record is logged (with an output directory) and
    appended to `plan.records` as it finishes."""
    log = EpisodeLog(plan.out / EPISODES_FILE if plan.out is not None else None)
    was_training = in_memory_policy.training if in_memory_policy is not None else False
    if in_memory_policy is not None:
        in_memory_policy.eval()  # no dropout while acting; the training loop gets its mode back below
    try:
        _run(spec, plan.pending, workers, log, plan.records, progress, in_memory_policy)
    finally:
        log.close()
        if in_memory_policy is not None:
            in_memory_policy.train(was_training)


def _run(spec: WorkerSpec, pending: list[Episode], workers: int, log: EpisodeLog, records: list,
         progress: bool, in_memory_policy) -> None:
    if not pending:
        return
    bar = tqdm(total=len(pending), desc="eval", unit="ep", disable=None if progress else True, dynamic_ncols=True,
               mininterval=0.1 if sys.stderr.isatty() else 10.0)  # a log file gets a line per 10 s
    tally = collections.Counter()
    beat = Heartbeat(bars=progress)  # a line a minute where the bar does not show (a log file, --no-progress)

    def record(rec: dict) -> None:
        log.write(rec)
        records.append(rec)
        tally.update(done=1, wins=bool(rec["success"]))
        bar.set_postfix(success=f"{tally['wins'] / tally['done']:.2f}", task=rec["task"], refresh=False)
        bar.update(1)
        beat.tick(lambda: f"eval: {tally['done']}/{len(pending)} episodes · success {tally['wins'] / tally['done']:.2f}"
                          f" · {rate_eta(tally['done'], len(pending), beat.elapsed(), 'ep')}")

    try:
        workers = min(workers, len(pending))
        if workers == 1:  # in this process: no spawn cost, and an in-memory policy as it is
            it = iter(pending)
            run_episodes(spec, lambda: next(it, None), record, policy=in_memory_policy)
        elif spec.served_config is not None:  # policy_in="main": one copy, here; the workers step envs
            served = in_memory_policy
            if served is None:
                served = spec_policy(spec)
                served.eval()
            _run_pool(dataclasses.replace(spec, device="cpu"), pending, workers, record, served=served)
        else:
            _run_pool(spec, pending, workers, record)
    finally:
        bar.close()


def _run_pool(spec: WorkerSpec, pending: list[Episode], workers: int, record: Callable[[dict], None],
              served=None) -> None:
    """Episodes in `workers` spawned processes; with `served` (a policy in this process) they send it their
    observations and it answers with the chunks (`_MainProcessPolicy`)."""
    ctx = mp.get_context("spawn")  # fork after torch/mujoco/EGL state is unsafe
    results_q = ctx.Queue()
    replies = [ctx.Queue() for _ in range(workers)] if served is not None else None
    # A fixed share per worker (not a shared queue) and a noise seed per worker: the same
    # command gives the same batches, so the same noise and the same episodes.
    procs = [ctx.Process(target=_worker_main, daemon=True,
                         args=(spec, pending[w::workers], results_q, os.getpid(), w, None if replies is None else replies[w]))
             for w in range(workers)]
    for p in procs:
        p.start()
    finished = 0
    try:
        while finished < workers:
            try:
                kind, payload = results_q.get(timeout=2.0)
            except queue_lib.Empty:
                if any(p.exitcode not in (None, 0) for p in procs):
                    codes = [p.exitcode for p in procs]
                    raise RuntimeError(f"an evaluation worker died (exit codes {codes})") from None
                continue
            if kind == "sample":
                _serve_request(served, payload, replies)
            elif kind == "episode":
                record(payload)
            elif kind == "done":
                finished += 1
                count_loads(payload or 0)  # the copies that worker loaded
            elif kind == "user_error":
                raise UserError(payload)
            else:
                raise RuntimeError(f"an evaluation worker failed:\n{payload}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)


def _worker_main(spec: WorkerSpec, episodes: list[Episode], results_q, parent_pid: int, worker: int = 0,
                 replies=None) -> None:
    """Entry point of a spawned worker: runs `episodes`, sends records to `results_q`. With `replies`
    (policy_in="main") it loads no policy: its chunks come from the main process."""
    die_with_parent(parent_pid)
    if spec.policy_dir is not None or spec.server is not None or replies is not None:  # the expert needs no torch
        import torch

        torch.set_num_threads(1)  # two workers on two cores: one thread each
    it = iter(episodes)
    policy = None if replies is None else _MainProcessPolicy(spec.served_config, worker, results_q, replies)
    try:
        run_episodes(spec, lambda: next(it, None), lambda rec: results_q.put(("episode", rec)), policy=policy,
                     should_stop=lambda: os.getppid() != parent_pid)  # the parent was killed: stop
        results_q.put(("done", policy_loads()))
    except UserError as e:  # e.g. a checkpoint that does not fit the env: one line, no traceback
        results_q.put(("user_error", str(e)))
    except BaseException:  # noqa: BLE001 — hand every failure to the parent
        results_q.put(("error", traceback.format_exc()))


class _MainProcessPolicy:
    """policy_in="main", inside a worker: the policy runs in the main process, which is asked over queues.

    A call carries its episode's generator state there and back, so the noise (and so the episode) is the
    one the worker would have drawn itself; observations travel as numpy arrays."""

    def __init__(self, config, worker: int, requests, replies):
        self.config, self.worker, self.requests, self.replies = config, worker, requests, replies

    def sample(self, batch: dict, nfe: int | None = None, generator=None):
        import torch

        arrays = {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        self.requests.put(("sample", (self.worker, arrays, nfe, None if generator is None else generator.get_state())))
        kind, payload = self.replies.get()
        if kind != "chunk":
            raise UserError(payload) if kind == "user_error" else RuntimeError(f"the policy process failed:\n{payload}")
        chunk, state = payload
        if generator is not None:
            generator.set_state(state)
        return torch.from_numpy(chunk)


def _serve_request(policy, payload, replies: list) -> None:
    """The main process's side of `_MainProcessPolicy.sample`: one call, answered on that worker's queue."""
    import torch

    worker, arrays, nfe, state = payload
    try:
        batch = {k: torch.from_numpy(v) if hasattr(v, "dtype") and hasattr(v, "shape") else v for k, v in arrays.items()}
        generator = None
        if state is not None:
            generator = torch.Generator()
            generator.set_state(state)
        with torch.inference_mode():
            chunk = policy.sample(batch, nfe=nfe, generator=generator)
        replies[worker].put(("chunk", (chunk.float().cpu().numpy(), None if generator is None else generator.get_state())))
    except UserError as e:
        replies[worker].put(("user_error", str(e)))
        raise
    except BaseException:
        replies[worker].put(("error", traceback.format_exc()))
        raise
