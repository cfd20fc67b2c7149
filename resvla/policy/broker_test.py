import numpy as np
import pytest

from resvla.policy.broker import ActionChunkBroker


class Planner:
    """Chunk rows with values 100·call + 10·row + step, so every action says where it came from."""

    def __init__(self):
        self.calls = []

    def __call__(self, need):
        self.calls.append(list(need))
        c = len(self.calls)
        return np.array([[[100 * c + 10 * r + s] for s in range(6)] for r in need], dtype=float)


def test_each_row_executes_n_steps_then_replans_in_one_batched_call():
    broker, plan = ActionChunkBroker(3), Planner()
    got = [broker.act([0, 1], plan) for _ in range(4)]
    assert plan.calls == [[0, 1], [0, 1]]  # steps 0 and 3
    assert [a[0][0] for a in got] == [100, 101, 102, 200]
    assert [a[1][0] for a in got] == [110, 111, 112, 210]


def test_rows_out_of_step_are_planned_together_when_they_need_it():
    broker, plan = ActionChunkBroker(2), Planner()
    broker.act([0, 1], plan)
    broker.reset(1)  # row 1 starts a new episode
    a = broker.act([0, 1], plan)
    assert plan.calls[-1] == [1] and a[0][0] == 101 and a[1][0] == 210
    broker.act([0, 1], plan)
    assert plan.calls[-1] == [0]  # row 0's chunk ran out first


def test_bad_arguments():
    with pytest.raises(ValueError):
        ActionChunkBroker(0)
    with pytest.raises(ValueError, match="chunks for"):
        ActionChunkBroker(2).act([0, 1], lambda need: np.zeros((1, 4, 2)))


def test_act_batch_starts_afresh_when_the_batch_size_changes():
    broker, plan = ActionChunkBroker(3), Planner()
    broker.act_batch(2, plan)
    broker.act_batch(2, plan)
    assert plan.calls == [[0, 1]]  # the second step comes from the queue
    a = broker.act_batch(3, plan)  # another batch of environments
    assert plan.calls[-1] == [0, 1, 2] and a[0][0] == 200


def test_reads_next_observation_at_the_end_of_each_chunk():
    broker, plan = ActionChunkBroker(3), Planner()
    assert broker.reads_next_observation(0)  # nothing queued: the first act plans from the reset frame
    reads = []
    for _ in range(7):
        broker.act([0], plan)
        reads.append(broker.reads_next_observation(0))
    assert reads == [False, False, True] * 2 + [False]  # the observation after a chunk's last action
    assert len(plan.calls) == 3
    broker.reset(0)
    assert broker.reads_next_observation(0)  # a new episode plans afresh
