"""The trainer's state ⇄ a checkpoint directory: what `save` writes at a step and what `--resume`
restores from it, so that a resumed run continues exactly.

Exact resume: every source of randomness is either restored from the checkpoint (python/numpy/torch RNG
per process, optimizer, scheduler, EMA) or a pure function of (seed, step): the order of the data and each
sample's augmentation (batches.py). Single-process and DDP checkpoints hold plain files (the policy, the
optimizer's tensors, training/state.json); under the sharded engines (fsdp, deepspeed) training/engine/
holds the engine's own shards (accelerate `save_state` / `load_state`) and the policy is still exported
whole. The file formats themselves are checkpoint.py's; this module decides what goes in them.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from resvla.common.diskerrors import disk_errors
from resvla.config import ConfigError, from_dict, to_dict
from resvla.errors import UserError
from resvla.policy.config import PolicyConfig
from resvla.train import checkpoint as ckpt
from resvla.train.engine import SHARDED, full_tensor, gather

if TYPE_CHECKING:
    from resvla.train.trainer import Trainer


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def kept(run_dir: Path) -> str:
    """What a run that stopped on a disk error still has (the end of its one-line error)."""
    found = ckpt.latest(run_dir)
    if found is None:
        return "no checkpoint was written yet; free space and start again"
    return f"the last checkpoint {found} is intact; free space and continue with --resume"


# ---- resume ---------------------------------------------------------------------------------


def _policy_diff(saved: PolicyConfig, given: PolicyConfig) -> list[str]:
    """Policy fields that differ (an energy cutoff's k was resolved from data: not a difference)."""
    a, b = to_dict(saved), to_dict(given)
    diff = [k for k in a if a[k] != b.get(k) and k != "preset"]
    if saved.cutoff == "energy" and given.cutoff == "energy" and "cutoff_k" in diff:
        diff.remove("cutoff_k")
    return diff


def resumable_policy(state: dict, features: dict, given: PolicyConfig, found: Path, dataset: str) -> PolicyConfig:
    """The checkpoint's policy config, if this dataset and this config can continue it (else UserError)."""
    try:
        saved = from_dict(PolicyConfig, state["config"]["policy"])
    except (ConfigError, KeyError, TypeError) as e:
        raise UserError(f"{found}: checkpoint from an incompatible config: {e}") from e
    wrong = [k for k, v in features.items() if getattr(saved, k) != v]
    if wrong:
        raise UserError(f"dataset {dataset} does not match the checkpoint {found}: " + "; ".join(
            f"{k} is {features[k]} in the dataset, {getattr(saved, k)} in the checkpoint" for k in wrong))
    diff = _policy_diff(saved, given)
    if diff:
        raise UserError(f"checkpoint {found} is from an incompatible config: policy "
                        + ", ".join(f"{k}={getattr(saved, k)!r} there, {getattr(given, k)!r} here" for k in diff)
                        + "; start a new run to change the policy")
    return saved


def check_resume_engine(state: dict, engine: str, world: int, found: Path) -> None:
    """A sharded checkpoint resumes under the same engine and process count; single/DDP ones under either."""
    saved = state.get("engine", "ddp" if state.get("world_size", 1) > 1 else "single")
    if saved not in SHARDED and engine not in SHARDED:
        return
    if saved != engine or state.get("world_size") != world:
        raise UserError(f"checkpoint {found} was written by {saved} on {state.get('world_size')} processes; this run is "
                        f"{engine} on {world}: resume with the same accelerate config (the optimizer state is "
                        "stored in that engine's own shards)")


def load_weights(policy, found: Path) -> None:
    """The training weights of checkpoint `found` into `policy` (single/DDP checkpoints)."""
    raw = found / ckpt.TRAINING / "weights.safetensors"  # present when model.safetensors holds the EMA
    # Header checked against this run's policy first: a truncated file is reported as corrupt,
    # another config's weights as a mismatch, before any tensor is read.
    weights = ckpt.load_tensors(raw if raw.is_file() else found / "model.safetensors",
                                expected=policy.state_dict(), what=f"the run's policy config ({found})")
    policy.load_state_dict(weights, strict=True)


def restore(t: Trainer, found: Path, state: dict) -> int:
    """Optimizer (single/DDP: from the files; sharded: already loaded by the engine), schedule, EMA and
    this process's RNG from checkpoint `found`; returns the step it was written at."""
    acc, optimizer, scheduler = t.accelerator, t.optimizer, t.scheduler
    settings = [{k: v for k, v in g.items() if k != "params"} for g in optimizer.param_groups]
    if t.engine not in SHARDED:
        opt_path = found / ckpt.TRAINING / "optimizer.safetensors"
        ckpt.check_optimizer_tensors(opt_path, [p for g in optimizer.param_groups for p in g["params"]])
        tensors = ckpt.load_tensors(opt_path)
    try:
        if t.engine not in SHARDED:
            optimizer.load_state_dict(ckpt.optimizer_from_files(tensors, state["optimizer"]))
        saved_schedule = {k: v for k, v in state["scheduler"].items() if k not in ("lr_lambdas", "base_lrs")}
        scheduler.load_state_dict({**scheduler.state_dict(), **saved_schedule})
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise UserError(f"{found}: checkpoint from an incompatible config or corrupt "
                        f"(optimizer state: {type(e).__name__}: {e})") from e
    # The moments and the step count come from the checkpoint; the hyperparameters and the
    # schedule from this run's config (the same values unless the resume changed them, e.g. steps).
    for group, mine, base in zip(optimizer.param_groups, settings, scheduler.base_lrs):
        group.update({**mine, "lr": base * scheduler.lr_lambdas[0](scheduler.last_epoch)})
    if t.ema is not None:
        t.ema.model.load_state_dict(ckpt.load_tensors(
            found / "model.safetensors", expected=t.ema.model.state_dict(),
            what=f"the run's policy config ({found})"), strict=True)
    step = int(state["step"])
    rngs = state["rng"]
    if len(rngs) == acc.num_processes:
        try:
            ckpt.set_rng_state(rngs[acc.process_index])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise UserError(f"{found / ckpt.TRAINING / 'state.json'} is corrupt: bad RNG state ({e})") from e
    else:
        acc.print(f"note: the checkpoint was written by {len(rngs)} processes, this run has "
                  f"{acc.num_processes}: the data order is unchanged, the random draws are not")
        seed_all(t.cfg.seed + 1000 * step + acc.process_index)
    return step


# ---- save -----------------------------------------------------------------------------------


def save(t: Trainer) -> Path:
    """Write checkpoints/<step> atomically, then point `last` at it (collective: call on every process)."""
    acc = t.accelerator
    rngs = gather(acc, ckpt.rng_state())
    final = ckpt.checkpoint_root(t.run_dir) / ckpt.step_name(t.step)
    if t.engine in SHARDED:
        return _save_sharded(t, final, rngs)
    if acc.is_main_process:
        with disk_errors(f"saving checkpoint {final}", kept=lambda: kept(t.run_dir)):
            _save_files(t, final, rngs)
    acc.wait_for_everyone()
    return final


def _save_files(t: Trainer, final: Path, rngs: list) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    ckpt.prune(t.run_dir, 0)  # leftovers of a killed save
    with ckpt.atomic_directory(final) as tmp:
        t.export_policy.save_pretrained(tmp)
        ckpt.write_norm_stats(tmp, t.export_policy.config.normalization, t.export_policy.state_dict())
        train_dir = tmp / ckpt.TRAINING
        train_dir.mkdir()
        if t.ema is not None:
            ckpt.save_tensors(train_dir / "weights.safetensors", t.policy.state_dict())
        tensors, meta = ckpt.optimizer_to_files(t.optimizer.state_dict())
        ckpt.save_tensors(train_dir / "optimizer.safetensors", tensors)
        _write_state(t, train_dir, rngs, meta)
    _publish(t, final)


def _write_state(t: Trainer, train_dir: Path, rngs: list, optimizer_meta: dict) -> None:
    ckpt.write_json(train_dir / "state.json", {
        "step": t.step, "epoch": t.sampler.epoch_of(t.step), "world_size": t.accelerator.num_processes,
        "engine": t.engine,
        "sampler": {"seed": t.cfg.seed, "batch_size": t.cfg.batch_size, "next_step": t.step},
        "config": to_dict(t.cfg), "optimizer": optimizer_meta,
        "scheduler": _jsonable(t.scheduler.state_dict()), "rng": rngs,
    })


def _publish(t: Trainer, final: Path) -> None:
    ckpt.point(final.parent / ckpt.LAST, final.name)
    ckpt.link_run_dir(t.run_dir)
    ckpt.prune(t.run_dir, t.cfg.keep_checkpoints)


def _save_sharded(t: Trainer, final: Path, rngs: list) -> Path:
    """FSDP / DeepSpeed: every process writes its shards (accelerate save_state) into the staging
    directory; the main process adds the whole policy (gathered), state.json, and renames it in place."""
    acc = t.accelerator
    tmp = ckpt.staging_path(final)
    if acc.is_main_process:
        with disk_errors(f"saving checkpoint {final}", kept=lambda: kept(t.run_dir)):
            final.parent.mkdir(parents=True, exist_ok=True)
            ckpt.prune(t.run_dir, 0)  # leftovers of a killed save
            (ckpt.begin_staging(final) / ckpt.TRAINING).mkdir()
    acc.wait_for_everyone()
    acc.save_state(str(tmp / ckpt.TRAINING / ckpt.ENGINE))  # collective: the sharded weights and optimizer
    weights = full_state_dict(t)  # collective too; the main process gets the tensors
    if acc.is_main_process:
        with disk_errors(f"saving checkpoint {final}", kept=lambda: kept(t.run_dir)):
            ckpt.save_policy_files(tmp, to_dict(t.cfg.policy), weights)
            ckpt.write_norm_stats(tmp, t.cfg.policy.normalization, weights)
            groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items() if k != "params"}
                      for g in t.optimizer.param_groups]
            _write_state(t, tmp / ckpt.TRAINING, rngs, {"param_groups": _jsonable(groups), "in": ckpt.ENGINE})
            ckpt.commit_staging(tmp, final)
            _publish(t, final)
    acc.wait_for_everyone()
    return final


def full_state_dict(t: Trainer) -> dict[str, torch.Tensor] | None:
    """The policy's whole state dict on the main process (None elsewhere), in the dtypes the policy
    had before the engine wrapped it. Collective under the sharded engines: call it on every process."""
    acc = t.accelerator
    if t.engine not in SHARDED:
        return t.policy.state_dict() if acc.is_main_process else None
    gathered = acc.get_state_dict(t.model, unwrap=True)
    if not acc.is_main_process:
        return None
    out = {}
    for name, tensor in gathered.items():
        name = name.removeprefix("policy.")
        if name in t.export_dtypes:
            out[name] = full_tensor(tensor).detach().to("cpu", t.export_dtypes[name])
    missing = sorted(set(t.export_dtypes) - set(out))
    if missing:
        raise RuntimeError(f"the {t.engine} engine's state dict lacks {missing[:5]}")
    return out


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    return obj
