"""The training engine: accelerate's Accelerator for this run (device, precision, processes) and what
differs between the engines it runs — single process, DDP, FSDP, DeepSpeed ZeRO-2/3.

Everything that asks "which engine?" lives here, so that the training loop (trainer.py) reads the same
under all of them: the engine's config checks, the loss wrapper DDP synchronizes through, gradient
clipping, and the collectives (mean over processes, gather, whole tensors out of FSDP2's DTensors).
"""

from __future__ import annotations

import math
import os
import sys
from datetime import timedelta

import torch
from torch import nn

from resvla.errors import UserError
from resvla.train import checkpoint as ckpt
from resvla.train import config as tc
from resvla.train.batches import to_device

# accelerate's distributed type → the engine a checkpoint records; the sharded ones save through the engine.
ENGINES = {"NO": "single", "MULTI_CPU": "ddp", "MULTI_GPU": "ddp", "FSDP": "fsdp", "DEEPSPEED": "deepspeed"}
SHARDED = ("fsdp", "deepspeed")


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "false").lower() == "true"


def is_main_rank() -> bool:
    """The main process of a (possibly distributed) launch, known before accelerate starts."""
    return int(os.environ.get("RANK", "0")) == 0


def is_launched() -> bool:
    """One of several processes of a launch (accelerate launch / torchrun), known before accelerate starts."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def close_process_group() -> None:
    """A multi-process run (accelerate launch) tears its process group down itself: left to interpreter exit,
    gloo's threads were destroyed while joinable and one rank aborted ("terminate called without an active
    exception", exit -6) after a finished run, seen once in CI on a loaded machine (2026-12-22). Destroying
    the group did not end those aborts; `end_launched_process` does (it skips the teardown)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def end_launched_process(code: int) -> None:
    """In a process of a multi-process launch (accelerate launch), end it now with `code`, skipping the
    interpreter's teardown; a no-op in a single process. Measured (2026-12-25, 1 in 20 two-process CPU runs on a
    loaded machine): after a finished run and `close_process_group`, rank 1 still aborted during that teardown
    ("terminate called without an active exception", exit -6: a C++ thread destroyed while joinable), which
    turned a finished run into a failed launch. Everything the run writes is closed by then."""
    if is_launched():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def _allow_precision(mixed_precision: str) -> None:
    """accelerate keeps one AcceleratorState per process and refuses a second Accelerator with another
    precision; a single process that trains again (a notebook, a study's next arm) may ask for one."""
    from accelerate.state import AcceleratorState

    held = AcceleratorState._shared_state.get("_mixed_precision")
    if held is not None and held != mixed_precision and not is_launched():
        AcceleratorState._reset_state()


def make_accelerator(cfg: tc.TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, InitProcessGroupKwargs

    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UserError("device=cuda, but this torch sees no CUDA GPU (torch.cuda.is_available() is False)")
    cuda = torch.cuda.is_available() and cfg.device != "cpu"
    if cfg.precision == "bf16" and cuda and not torch.cuda.is_bf16_supported():
        raise UserError("precision=bf16: this CUDA GPU has no bf16; use precision=auto or fp32")
    if cfg.precision == "bf16" and not cuda and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise UserError("precision=bf16 on CPU needs bf16 instructions (AVX512-BF16 or AMX), which this CPU lacks; "
                        "use precision=auto or fp32")
    # auto stays fp32 on CPU: on a 2-core AVX512-BF16 CPU (no AMX) bf16 autocast made the default network's
    # step 1.09-1.13x faster but the quickstart network's 1.6-1.8x slower (casts around small ops; docs/speed.md)
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and cuda and torch.cuda.is_bf16_supported())
    if _env_flag("ACCELERATE_USE_DEEPSPEED") and not cuda:
        raise UserError("the DeepSpeed config needs CUDA GPUs (accelerate only selects DeepSpeed on CUDA); "
                        "on CPU processes use configs/accelerate/ddp_cpu.yaml or fsdp_cpu.yaml")
    fsdp_plugin = None
    if _env_flag("ACCELERATE_USE_FSDP") and not cuda:
        fsdp_plugin = _cpu_fsdp_plugin()
    _allow_precision("bf16" if bf16 else "no")
    # cpu=True on a machine without a GPU: otherwise accelerate would not form a gloo group.
    acc = Accelerator(cpu=not cuda, mixed_precision="bf16" if bf16 else "no", fsdp_plugin=fsdp_plugin,
                      gradient_accumulation_steps=cfg.grad_accum,
                      # the other processes wait at a barrier while the main one evaluates: allow hours
                      kwargs_handlers=[DistributedDataParallelKwargs(), InitProcessGroupKwargs(timeout=timedelta(hours=3))])
    if fsdp_plugin is not None:
        _force_fsdp(acc, fsdp_plugin)
    return acc


def _cpu_fsdp_plugin():
    from accelerate.utils import FullyShardedDataParallelPlugin

    plugin = FullyShardedDataParallelPlugin()  # from the FSDP_* variables accelerate launch sets
    if plugin.fsdp_version != 2:
        # accelerate 1.16 hands FSDP1 device_id=cpu:0 for a module on cpu, which FSDP1 refuses
        # ("Inconsistent compute device and `device_id`"); FSDP2 (fully_shard) runs on gloo.
        raise UserError("FSDP on CPU processes runs with fsdp_version: 2 only (configs/accelerate/fsdp_cpu.yaml)")
    return plugin


def _force_fsdp(acc, plugin) -> None:
    """accelerate (1.16) turns an FSDP config into plain MULTI_CPU data parallel on CPU processes, silently.
    torch's FSDP2 runs on gloo, so the state is switched to FSDP before anything is prepared: the CPU
    processes then run accelerate's own FSDP2 code (prepare, clipping, save_state/load_state,
    get_state_dict) — what the tests check on this machine."""
    from accelerate.state import AcceleratorState, PartialState
    from accelerate.utils import DistributedType

    if acc.num_processes < 2:
        return  # one process: nothing to shard
    state = AcceleratorState()
    state.distributed_type = DistributedType.FSDP
    PartialState._shared_state["distributed_type"] = DistributedType.FSDP
    state.fsdp_plugin = plugin


def engine_of(acc) -> str:
    """single, ddp, fsdp or deepspeed (UserError for what resvla train does not run)."""
    kind = acc.distributed_type.value
    if kind not in ENGINES:
        raise UserError(f"resvla train runs single-process, DDP, FSDP or DeepSpeed; not {kind}")
    return ENGINES[kind]


def check_engine_settings(acc, engine: str, cfg: tc.TrainConfig, micro_batch: int) -> None:
    """What the engine's own config must agree on with the training config (before prepare)."""
    if engine == "fsdp":
        plugin = acc.state.fsdp_plugin
        if plugin.fsdp_version == 1 and not plugin.use_orig_params:
            raise UserError("FSDP1 needs fsdp_use_orig_params: true in the accelerate config: the optimizer keeps "
                            "two learning rates (optim.lr_backbone vs optim.lr_heads) in separate param groups")
    if engine == "deepspeed":
        ds = acc.state.deepspeed_plugin.deepspeed_config
        clip = ds.get("gradient_clipping", "auto")
        if clip != "auto" and float(clip) != float(cfg.optim.grad_clip):
            raise UserError(f"the DeepSpeed config clips at {clip}, optim.grad_clip is {cfg.optim.grad_clip}: "
                            "DeepSpeed clips inside the engine, so set them equal")
        ds["gradient_clipping"] = float(cfg.optim.grad_clip)
        if acc.gradient_accumulation_steps != cfg.grad_accum:
            raise UserError(f"the DeepSpeed config accumulates {acc.gradient_accumulation_steps} micro-batches, "
                            f"grad_accum is {cfg.grad_accum}: set gradient_accumulation_steps to it (or auto)")
        # No data loader goes through prepare (the sampler is resvla's), so the batch sizes are set here.
        ds["train_micro_batch_size_per_gpu"] = micro_batch
        ds["train_batch_size"] = micro_batch * cfg.grad_accum * acc.num_processes


class LossModule(nn.Module):
    """DDP synchronizes gradients only through `forward`; this routes `policy.loss` through it."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict):
        return self.policy.loss(batch)


def has_unused_parameters(policy: nn.Module, dataset) -> bool:
    """One probe backward on a real batch: does any trainable parameter get no gradient?"""
    with ckpt.preserved_rng():
        items = [dataset[i] for i in range(min(2, len(dataset)))]
        batch = to_device(torch.utils.data.default_collate(items), policy.device)
        loss, _ = policy.loss(batch)
        loss.backward()
    unused = any(p.grad is None for p in policy.parameters() if p.requires_grad)
    policy.zero_grad(set_to_none=True)
    return unused


def compile_heads(policy: nn.Module) -> None:
    """`compile=true`: torch.compile the flow expert and the anchor in place (nn.Module.compile keeps
    the state-dict keys, so checkpoints are unchanged)."""
    for module in (policy.expert, policy.anchor):
        if module is not None:
            module.compile()


def clip_gradients(acc, engine: str, model, optimizer, grad_clip: float) -> torch.Tensor:
    """Clip the accumulated gradient at `grad_clip` (0: no clipping) and return its norm before clipping,
    a whole tensor; NaN under DeepSpeed before the engine's first step (it clips inside the engine)."""
    if engine == "fsdp":
        params = list(model.parameters())  # accelerate's FSDP clipping wants the model's own list
    else:
        params = [p for g in optimizer.param_groups for p in g["params"]]
    if engine == "deepspeed":
        grad_norm = acc.clip_grad_norm_(params, grad_clip)  # the engine's norm (None before a step)
        grad_norm = torch.tensor(float("nan") if grad_norm is None else float(grad_norm))
    elif grad_clip > 0:
        grad_norm = acc.clip_grad_norm_(params, grad_clip)
    else:
        grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
    return full_tensor(grad_norm)


def finite_step(engine: str, grad_norm: torch.Tensor, loss: float) -> bool:
    """Whether the step's loss and gradient norm are finite (DeepSpeed's NaN norm before its first step is)."""
    norm_ok = bool(torch.isfinite(grad_norm)) or (engine == "deepspeed" and torch.isnan(grad_norm))
    return norm_ok and math.isfinite(loss)


def full_tensor(t):
    """A DTensor (FSDP2) → its whole tensor; anything else as it is."""
    return t.full_tensor() if hasattr(t, "full_tensor") else t


def mean_across(acc, values: dict[str, float]) -> dict[str, float]:
    """Each value's mean over the processes (the same dict on one process)."""
    if acc.num_processes == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=acc.device)
    t = acc.reduce(t, reduction="mean")
    return dict(zip(keys, t.tolist()))


def gather(acc, obj) -> list:
    """`obj` from every process, in process order (collective)."""
    if acc.num_processes == 1:
        return [obj]
    from accelerate.utils import gather_object

    return gather_object([obj])
