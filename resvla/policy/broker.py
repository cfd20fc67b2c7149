"""The one place action chunks are executed (openpi-client's `ActionChunkBroker`, per row).

A policy plans a chunk of `chunk_size` actions and the robot executes the first
`n_action_steps` of it before asking again. With several environments in one batch,
episodes start and end at different times, so each row (an environment) keeps its
own queue; every row whose queue ran dry is planned in one batched call.
`Policy.select_action`, `RemotePolicy.select_action` and the evaluator all act
through this class.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Hashable, Sequence


class ActionChunkBroker:
    def __init__(self, n_action_steps: int):
        if n_action_steps < 1:
            raise ValueError(f"n_action_steps must be ≥ 1, got {n_action_steps}")
        self.n_action_steps = int(n_action_steps)
        self._queues: dict[Hashable, deque] = {}
        self._batch_size = 0  # rows of the batch `act_batch` last served

    def needs_chunk(self, row: Hashable) -> bool:
        return not self._queues.get(row)

    def reads_next_observation(self, row: Hashable) -> bool:
        """Whether the next `act` for `row` plans a chunk, i.e. the policy reads the observation `row`'s
        env returns next (its queued chunk ends with the action just taken, or nothing is queued). The
        evaluator lets the env skip rendering the frames in between."""
        return self.needs_chunk(row)

    def act(self, rows: Sequence[Hashable], plan: Callable[[list], Sequence]) -> list:
        """One action per row in `rows`. `plan(need)` gets the rows whose queue is empty (in the
        order of `rows`) and returns one chunk per row, (len(need), ≥ n_action_steps, D)."""
        need = [r for r in rows if self.needs_chunk(r)]
        if need:
            chunks = plan(need)
            if len(chunks) != len(need):
                raise ValueError(f"plan returned {len(chunks)} chunks for {len(need)} rows")
            for row, chunk in zip(need, chunks):
                self._queues[row] = deque(chunk[: self.n_action_steps])
        return [self._queues[r].popleft() for r in rows]

    def act_batch(self, batch_size: int, plan: Callable[[list], Sequence]) -> list:
        """`act` for a batch of environments acting in lock-step (rows 0..batch_size−1), as a policy's
        `select_action` sees them; a batch of another size starts afresh."""
        if batch_size != self._batch_size:
            self.reset()
            self._batch_size = batch_size
        return self.act(range(batch_size), plan)

    def reset(self, row: Hashable | None = None) -> None:
        """Forget the queued actions of `row` (a new episode there), or of every row."""
        if row is None:
            self._queues.clear()
        else:
            self._queues.pop(row, None)
