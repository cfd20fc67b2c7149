"""The batch stream: which samples make up the batch at each step, on each process, and how they
reach the device.

The batch at step s is a pure function of (seed, s) — its indices and each sample's augmentation seed —
so the data is the same on any number of processes and after a resume; that is what makes a resumed
run (see runstate.py) continue exactly.
"""

from __future__ import annotations

import numpy as np
import torch

from resvla.errors import UserError
from resvla.train import config as tc


class StepBatches(torch.utils.data.Sampler):
    """An endless batch sampler whose batch at step s is a pure function of (seed, s).

    Global batch s is slice s of a per-epoch permutation (drop-last); process r takes
    its share. Each index travels with a seed for its augmentation, so a sample is
    augmented the same way on any number of processes and after a resume."""

    def __init__(self, n: int, batch_size: int, seed: int, start_step: int, rank: int = 0, world: int = 1):
        if batch_size % world:
            raise UserError(f"batch_size {batch_size} must divide evenly over {world} processes")
        if n < batch_size:
            raise UserError(f"the dataset has {n} samples, fewer than batch_size={batch_size}")
        self.n, self.batch_size, self.seed, self.start = n, batch_size, seed, start_step
        self.per_rank, self.rank = batch_size // world, rank
        self.per_epoch = n // batch_size

    def epoch_of(self, step: int) -> int:
        return step // self.per_epoch

    def __iter__(self):
        step, epoch, perm = self.start, None, None
        while True:
            e, pos = divmod(step, self.per_epoch)
            if e != epoch:
                epoch, perm = e, np.random.default_rng([self.seed, e]).permutation(self.n)
            seeds = np.random.SeedSequence([self.seed, step]).generate_state(self.batch_size, dtype=np.uint64)
            mine = slice(self.rank * self.per_rank, (self.rank + 1) * self.per_rank)
            indices = perm[pos * self.batch_size: (pos + 1) * self.batch_size][mine]
            yield [(int(i), int(s)) for i, s in zip(indices, seeds[mine])]
            step += 1


class SeededItems(torch.utils.data.Dataset):
    """Looks up (index, seed) keys; the item's randomness (augmentation, drawn from torch's
    generator) comes from its seed only."""

    def __init__(self, base):
        self.base = base

    def __len__(self):
        return len(self.base)

    def __getitem__(self, key):
        index, seed = key
        # The CPU generator directly: torch.manual_seed also queues CUDA seeding (ms per call).
        state = torch.get_rng_state()
        torch.default_generator.manual_seed(seed)
        try:
            return self.base[index]
        finally:
            torch.set_rng_state(state)


def _worker_init(_):
    torch.set_num_threads(1)


def make_loader(dataset, cfg: tc.TrainConfig, start_step: int, acc) -> tuple[StepBatches, torch.utils.data.DataLoader]:
    """This process's sampler (from `start_step` on) and the endless loader that draws through it."""
    sampler = StepBatches(len(dataset), cfg.batch_size, cfg.seed, start_step, acc.process_index, acc.num_processes)
    loader = torch.utils.data.DataLoader(
        SeededItems(dataset), batch_sampler=sampler, num_workers=cfg.num_workers,
        pin_memory=acc.device.type == "cuda", worker_init_fn=_worker_init,
        persistent_workers=cfg.num_workers > 0, generator=torch.Generator().manual_seed(cfg.seed))
    return sampler, loader


def split_batch(batch: dict, parts: int) -> list[dict]:
    """A collated batch → `parts` equal micro-batches, in order (tensors along dim 0, lists sliced)."""
    if parts == 1:
        return [batch]
    n = len(next(v for v in batch.values() if isinstance(v, (torch.Tensor, list, tuple))))
    size = n // parts
    out = []
    for i in range(parts):
        sl = slice(i * size, (i + 1) * size)
        out.append({k: v[sl] if isinstance(v, (torch.Tensor, list, tuple)) else v for k, v in batch.items()})
    return out


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
