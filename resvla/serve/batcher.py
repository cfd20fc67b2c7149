"""Micro-batching for `resvla serve`: concurrent requests share one `policy.sample` call.

Apart from the server because it knows nothing of sockets: it takes prepared `Request`s
(resvla/serve/requests.py) and answers each with its own rows of one batched call, on a single
inference thread so the event loop stays free.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from resvla.errors import UserError
from resvla.serve.requests import Request, stack

log = logging.getLogger("resvla.serve.batcher")


@dataclass
class Result:
    actions: np.ndarray  # (rows, T, D) float32
    policy_timing: dict
    rng_state: np.ndarray | None = None


class Batcher:
    """Queues requests; one worker runs them through `policy.sample` on a single inference
    thread (so the event loop stays free). After the first request arrives it takes
    whatever else is queued, and waits up to `window_ms` for more, up to `max_batch`
    observations. `max_batch=1` turns batching off. Seeded requests are sampled alone,
    so their noise does not depend on who else asked at the same time."""

    def __init__(self, policy, nfe: int | None = None, max_batch: int = 16, window_ms: float = 2.0):
        self.policy, self.nfe = policy, nfe
        self.max_batch, self.window = max(1, int(max_batch)), max(0.0, window_ms) / 1000
        self._queue: asyncio.Queue[tuple[Request, asyncio.Future]] = asyncio.Queue()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="resvla-infer")
        self._task: asyncio.Task | None = None
        self._held: tuple[Request, asyncio.Future] | None = None  # taken, but did not fit the last batch
        self.batch_sizes: list[int] = []  # observations per policy call (tests, benchmark)

    async def submit(self, request: Request) -> Result:
        loop = asyncio.get_running_loop()
        if self._task is None:
            self._task = loop.create_task(self._work())
        future = loop.create_future()
        await self._queue.put((request, future))
        return await future

    async def _next(self, timeout: float | None):
        if self._held is not None:
            item, self._held = self._held, None
            return item
        if timeout is None:
            return await self._queue.get()
        if not self._queue.empty():
            return self._queue.get_nowait()
        if timeout <= 0:
            return None
        try:
            return await asyncio.wait_for(self._queue.get(), timeout)
        except TimeoutError:
            return None

    async def _collect(self) -> list[tuple[Request, asyncio.Future]]:
        items = [await self._next(None)]
        if not items[0][0].batchable:
            return items
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.window
        rows = len(items[0][0].rows)
        while rows < self.max_batch:
            item = await self._next(deadline - loop.time())
            if item is None:
                break
            if not item[0].batchable or rows + len(item[0].rows) > self.max_batch:
                self._held = item  # first in line for the next call
                break
            items.append(item)
            rows += len(item[0].rows)
        return items

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            items = await self._collect()
            requests = [r for r, _ in items]
            try:
                results = await loop.run_in_executor(self._executor, self._infer, requests)
            except Exception as e:  # a failure inside the policy answers only this call's requests
                if not isinstance(e, UserError):
                    log.exception("inference failed")
                for _, fut in items:
                    if not fut.done():
                        fut.set_exception(e)
                continue
            for (_, fut), res in zip(items, results):
                if not fut.done():
                    fut.set_result(res)

    def _infer(self, requests: list[Request]) -> list[Result]:
        rows = [row for r in requests for row in r.rows]
        first = requests[0]
        generator = None
        if first.seed is not None:
            generator = torch.Generator().manual_seed(first.seed)
        elif first.rng_state is not None:
            generator = torch.Generator()
            generator.set_state(first.rng_state)
        start = time.monotonic()
        with torch.inference_mode():
            actions = self.policy.sample(stack(rows, self.policy.config), nfe=self.nfe, generator=generator)
        timing = {"infer_ms": (time.monotonic() - start) * 1000, "batch_size": len(rows)}
        self.batch_sizes.append(len(rows))
        actions = actions.detach().to("cpu", torch.float32).numpy()
        rng_state = generator.get_state().numpy() if first.rng_state is not None else None
        results, offset = [], 0
        for r in requests:
            results.append(Result(actions[offset: offset + len(r.rows)], timing, rng_state))
            offset += len(r.rows)
        return results

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        self._executor.shutdown(wait=False, cancel_futures=True)

