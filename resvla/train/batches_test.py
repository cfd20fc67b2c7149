"""The batch stream: the same batches on any number of processes and after a resume."""

import pytest
import torch

from resvla.errors import UserError
from resvla.train.batches import StepBatches, split_batch


def test_batches_are_the_same_on_any_number_of_processes():
    one = iter(StepBatches(100, 8, seed=3, start_step=0))
    two = [iter(StepBatches(100, 8, seed=3, start_step=0, rank=r, world=2)) for r in range(2)]
    later = iter(StepBatches(100, 8, seed=3, start_step=20))
    batches = [next(one) for _ in range(25)]
    for b in batches:
        assert next(two[0]) + next(two[1]) == b
    assert next(later) == batches[20]
    epoch = [i for b in batches[:12] for i, _ in b]  # 100 // 8 = 12 batches per epoch: no repeats
    assert len(set(epoch)) == 96
    assert [i for i, _ in batches[12]] != [i for i, _ in batches[0]]  # a new permutation each epoch
    with pytest.raises(UserError, match="divide"):
        StepBatches(100, 9, 0, 0, rank=0, world=2)


def test_micro_batches_put_back_together_are_the_batch():
    batch = {"x": torch.arange(12).reshape(6, 2), "task": [f"t{i}" for i in range(6)], "n": 3}
    parts = split_batch(batch, 3)
    assert [len(p["task"]) for p in parts] == [2, 2, 2] and all(p["n"] == 3 for p in parts)
    assert torch.equal(torch.cat([p["x"] for p in parts]), batch["x"])
    assert sum((p["task"] for p in parts), []) == batch["task"]
    assert split_batch(batch, 1) == [batch]
