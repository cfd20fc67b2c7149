"""`resvla train`: train a policy on a LeRobotDataset v3, on one process or many (accelerate: DDP,
FSDP, DeepSpeed ZeRO-2/3).

    resvla train --dataset data/mt10 --variant resvla --preset paper --steps 5000 --out runs/mt10
    resvla train --out runs/mt10 --resume steps=10000          # continue (exactly) and extend
    accelerate launch --config_file configs/accelerate/ddp_cpu.yaml -m resvla.cli train ...
    accelerate launch --config_file configs/accelerate/fsdp_gpu.yaml -m resvla.cli train ...   # sharded

This module is the run itself — `Trainer` builds (or resumes) a run and `fit` is the loop, read top to
bottom — and the command line. The parts it puts together, one concept each:
    engine.py     the Accelerator: device, precision, single/DDP/FSDP/DeepSpeed and what differs between them
    dataset.py    the dataset and what it decides (policy features, energy cutoff, eval.suite=auto's tasks)
    batches.py    the batch stream: step s's batch as a pure function of (seed, s)
    optim.py      AdamW's parameter groups, the learning-rate schedule, the EMA
    runlog.py     train.jsonl / eval.jsonl, TensorBoard, wandb and the console lines
    runstate.py   saving a checkpoint and resuming from one, exactly
    checkpoint.py the checkpoint's files; features.py the frozen-feature cache; config.py the config

What a run writes (RUN_DIR):
    train_config.json           the resolved config
    train.jsonl                 step, loss and the policy's metrics, lr, grad norm, steps/s, data-time share
    eval.jsonl                  closed-loop success vs step (eval/<step>/ holds the episodes)
    tensorboard/                the same scalars
    checkpoints/<step>/, last   see resvla/train/checkpoint.py; RUN_DIR itself loads as a policy

Evaluation runs with the RNG states saved and restored, so it does not shift training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from functools import partial
from pathlib import Path

import torch
from tqdm.auto import tqdm

from resvla.common.diskerrors import describe as describe_os_error
from resvla.common.diskerrors import disk_errors, is_disk_error
from resvla.common.heartbeat import Heartbeat
from resvla.common.lock import LOCK_FILE, DirLock
from resvla.config import from_dict, to_dict
from resvla.errors import UserError
from resvla.policy.policy import Policy
from resvla.policy.variants import VARIANTS
from resvla.train import checkpoint as ckpt
from resvla.train import config as tc
from resvla.train import engine, runlog, runstate
from resvla.train.batches import make_loader, split_batch, to_device
from resvla.train.dataset import (
    open_dataset,
    policy_features,
    refuse_overridden_features,
    resolve_energy_cutoff,
    resolve_eval_suite,
    training_items,
    with_values,
)
from resvla.train.optim import EMA, make_optimizer

# Simulators (resvla.envs, and resvla.eval which steps them) are imported inside the functions that
# use them: Meta-World and LIBERO are optional extras, and training on a dataset needs neither.

TRAIN_CONFIG = "train_config.json"


class Trainer:
    """Builds (or resumes) everything a run needs; `fit()` trains to `cfg.steps`."""

    def __init__(self, cfg: tc.TrainConfig, resume: bool = False, progress: bool = True):
        if not cfg.out:
            raise UserError("no run directory: pass --out RUN_DIR")
        # One writer per run directory, from before it is read until fit() ends (or this fails):
        # the main process holds RUN_DIR/.resvla.lock (the other DDP ranks write nothing there).
        run_dir = Path(cfg.out)
        created = not run_dir.exists()
        self._lock = DirLock(run_dir, "training run") if engine.is_main_rank() else None
        if self._lock is not None:
            self._lock.acquire()
        try:
            self._setup(cfg, resume, progress)
        except BaseException:
            self.release_lock()
            if created and run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {LOCK_FILE}:
                shutil.rmtree(run_dir, ignore_errors=True)  # nothing was written: leave no empty run behind
            raise

    def release_lock(self) -> None:
        if self._lock is not None:
            self._lock.release()

    def _setup(self, cfg: tc.TrainConfig, resume: bool, progress: bool) -> None:
        self.run_dir = run_dir = Path(cfg.out)
        found = ckpt.latest(run_dir)
        if resume and found is None:
            raise UserError(f"--resume: {run_dir} holds no checkpoint to resume from")
        if not resume and found is not None:
            raise UserError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
        self.accelerator = acc = engine.make_accelerator(cfg)
        self.progress = progress and acc.is_main_process
        self.engine = kind = engine.engine_of(acc)
        if kind in engine.SHARDED and cfg.ema.enabled:
            raise UserError(f"ema.enabled=true is not supported under {kind} yet (the EMA copy would be a whole, "
                            "unsharded model on every process); train with ema.enabled=false or under DDP")
        per_process = cfg.batch_size // acc.num_processes if cfg.batch_size % acc.num_processes == 0 else 0
        if not per_process or per_process % cfg.grad_accum:
            raise UserError(f"batch_size {cfg.batch_size} must divide evenly over {acc.num_processes} processes × "
                            f"grad_accum={cfg.grad_accum} micro-batches")

        # The dataset decides the policy's features; a resumed run must see the same ones.
        dataset = open_dataset(cfg, ())  # metadata, stats and actions only
        features = policy_features(cfg, dataset)
        refuse_overridden_features(cfg.policy, features, cfg.dataset)
        policy_cfg = with_values(cfg.policy, **features)
        state = None
        if resume:
            state = ckpt.read_state(found)
            runstate.check_resume_engine(state, kind, acc.num_processes, found)
            if cfg.steps < state["step"]:
                raise UserError(f"--resume: the run in {run_dir} is at step {state['step']}, past steps={cfg.steps}; "
                                f"pass steps > {state['step']} to extend it (nothing was changed)")
            if cfg.steps == state["step"]:
                acc.print(f"note: the run in {run_dir} is already at step {cfg.steps} = steps; nothing to train "
                          "(pass a larger steps= to extend it)")
            policy_cfg = runstate.resumable_policy(state, features, policy_cfg, found, cfg.dataset)
        elif VARIANTS[policy_cfg.variant].anchor and policy_cfg.cutoff == "energy":
            k = resolve_energy_cutoff(policy_cfg, dataset, dataset.stats, cfg.seed)
            policy_cfg = with_values(policy_cfg, cutoff_k=k)
            acc.print(f"energy cutoff: k={k} modes hold {policy_cfg.energy_fraction:.0%} of the action energy")
        self.cfg = cfg = dataclasses.replace(cfg, policy=policy_cfg)
        if policy_cfg.backbone.name == "qwen-vl":
            # The user's own config names this model, so the evaluation workers (which load the policy
            # through Policy.from_pretrained, spawned with this environment) may load it too.
            allowed = [m for m in os.environ.get("RESVLA_ALLOW_BACKBONE", "").split(",") if m]
            os.environ["RESVLA_ALLOW_BACKBONE"] = ",".join(dict.fromkeys([*allowed, policy_cfg.backbone.qwen.model]))

        # Identical initial weights on every process (DDP also broadcasts them); a resume
        # takes the stats from the checkpoint, i.e. those the policy was trained with.
        torch.manual_seed(cfg.seed)
        self.policy = Policy(policy_cfg, None if resume else dataset.stats)
        if resume and kind not in engine.SHARDED:  # a sharded engine loads its own shards (load_state, below)
            runstate.load_weights(self.policy, found)
        # What the exported model.safetensors holds, name → dtype, before an engine wraps (or casts) it.
        self.export_dtypes = {k: v.dtype for k, v in self.policy.state_dict().items()}
        self.policy.to(acc.device).train()
        if cfg.compile:
            engine.compile_heads(self.policy)
        with acc.main_process_first():  # one process builds a feature cache, the others then load it
            self.dataset = dataset = training_items(cfg, self.policy, self.progress)
        self.optimizer, self.scheduler = make_optimizer(self.policy, cfg)
        self.ema = EMA(self.policy, cfg.ema.decay) if cfg.ema.enabled else None
        self.step, self.evaluated_step = 0, None
        if resume and kind not in engine.SHARDED:
            self.step = runstate.restore(self, found, state)
        elif not resume:
            runstate.seed_all(cfg.seed + acc.process_index)  # one RNG stream per process

        if kind == "ddp" and engine.has_unused_parameters(self.policy, dataset):
            # DDP must be told when some parameters get no gradient (e.g. a camera-free tiny backbone).
            acc.ddp_handler.find_unused_parameters = True
        engine.check_engine_settings(acc, kind, cfg, per_process // cfg.grad_accum)
        self.model, self.optimizer = acc.prepare(engine.LossModule(self.policy), self.optimizer)
        if resume and kind in engine.SHARDED:
            acc.load_state(str(found / ckpt.TRAINING / ckpt.ENGINE))  # the shards of weights and optimizer
            self.step = runstate.restore(self, found, state)
        self.sampler, self.loader = make_loader(dataset, cfg, self.step, acc)

        self.eval_tasks = resolve_eval_suite(cfg, dataset) if acc.is_main_process else None
        self._evaluates = any(engine.gather(acc, bool(self.eval_tasks)))  # every process must know (collectives)
        with disk_errors(f"writing {run_dir}", kept=lambda: runstate.kept(run_dir)):
            if acc.is_main_process:
                run_dir.mkdir(parents=True, exist_ok=True)
                tc.save(cfg, run_dir / TRAIN_CONFIG)
            acc.wait_for_everyone()
            self.log = runlog.RunLog(run_dir, cfg, self.step, acc.is_main_process)

    # -- the loop

    def fit(self, stop_at: int | None = None) -> dict:
        """Train to `cfg.steps`, then evaluate and checkpoint. `stop_at` ends the loop early at that
        step and skips the end-of-run work, as a kill would (tests, time-boxed jobs)."""
        cfg, acc = self.cfg, self.accelerator
        until = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
        if self._lock is not None:
            self._lock.acquire()  # held from the constructor; taken again for a second fit()

        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", unit="step", disable=None if self.progress else True,
                   dynamic_ncols=True)
        window = runlog.MetricWindow()
        it = iter(self.loader)
        last_record: dict = {}
        beat, first = Heartbeat(bars=self.progress), self.step  # a line a minute where the bar does not show
        beat.enabled &= acc.is_main_process

        def line() -> str:
            return runlog.train_line(self.step, cfg.steps, first, last_record, beat.elapsed())
        try:
            while self.step < until:
                t0 = time.perf_counter()
                batch = next(it)
                data_s = time.perf_counter() - t0
                window.add(self.train_step(batch), data_s)
                if self.step % cfg.log.every == 0 or self.step == cfg.steps:
                    record = window.record(self.step, self.sampler.epoch_of(self.step - 1),
                                           reduce=partial(engine.mean_across, acc))
                    self.log.write(runlog.TRAIN_LOG, record, "train")
                    bar.set_postfix(loss=f"{record['loss']:.4f}", lr=f"{record.get('lr_heads', 0):.1e}",
                                    it_s=f"{record['steps_per_s']:.1f}")
                    last_record = record
                    window = runlog.MetricWindow()
                bar.update(1)
                beat.tick(line)
                # evaluate, then checkpoint: a kill during an evaluation repeats it on resume
                if cfg.eval.every and self.step % cfg.eval.every == 0:
                    self.evaluate()
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0 and self.step < cfg.steps:
                    runstate.save(self)
            if self.step < cfg.steps:
                return last_record
            if cfg.eval.at_end and self.evaluated_step != self.step:
                self.evaluate()
            latest = ckpt.latest(self.run_dir)
            if latest is None or latest.name != ckpt.step_name(self.step):
                runstate.save(self)
        except OSError as e:
            if not is_disk_error(e):
                raise
            raise UserError(f"training {self.run_dir} stopped at step {self.step}: {describe_os_error(e)}; "
                            f"{runstate.kept(self.run_dir)}") from e
        finally:
            bar.close()
            self.log.close()
            self.release_lock()
        return last_record

    def train_step(self, batch: dict) -> dict[str, float]:
        """One optimizer step on this process's share of the global batch, in `grad_accum` micro-batches
        (accelerate's `accumulate`: gradients synchronize on the last one; the loss is divided by grad_accum)."""
        cfg, acc = self.cfg, self.accelerator
        micro = split_batch(batch, cfg.grad_accum)
        sums: dict[str, float] = {}
        for part in micro:
            with acc.accumulate(self.model):
                loss, metrics = self.model(to_device(part, acc.device))
                acc.backward(loss)  # under DeepSpeed the engine also steps (and clips) here, on the last one
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) / len(micro)
        grad_norm = engine.clip_gradients(acc, self.engine, self.model, self.optimizer, cfg.optim.grad_clip)
        # The gradient is averaged over the processes, so every process sees a bad one and stops together.
        if not engine.finite_step(self.engine, grad_norm, sums["loss"]):
            raise UserError(f"the loss became {sums['loss']} (gradient norm {float(grad_norm)}) at step "
                            f"{self.step + 1}; lower optim.lr_heads / optim.lr_backbone or check the data "
                            "(the last checkpoint is intact)")
        lrs = {f"lr_{g['name']}": g["lr"] for g in self.optimizer.param_groups if "no_decay" not in g["name"]}
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        if self.ema is not None:
            self.ema.update(self.policy, self.step)
        return {**sums, "grad_norm": float(grad_norm), **lrs}

    # -- the policy others see: EMA weights when EMA is on

    @property
    def export_policy(self):
        return self.ema.model if self.ema is not None else self.policy

    def evaluate(self) -> dict | None:
        """Closed-loop success of the current (EMA) policy; one line in eval.jsonl."""
        acc = self.accelerator
        summary, self.evaluated_step = None, self.step
        policy = self.export_policy
        if self.engine in engine.SHARDED and self._evaluates:
            # The sharded module cannot run on the main process alone: a whole copy, for the evaluation only.
            weights = runstate.full_state_dict(self)  # collective
            if acc.is_main_process and self.eval_tasks:
                policy = Policy(self.cfg.policy)
                policy.load_state_dict(weights, strict=True)
                policy.to(acc.device)
        if acc.is_main_process and self.eval_tasks:
            from resvla.eval.evaluate import evaluate
            from resvla.eval.options import RunOptions

            cfg = self.cfg.eval
            run = RunOptions(workers=cfg.workers, out_dir=self.run_dir / "eval" / ckpt.step_name(self.step),
                             progress=self.progress, device=str(acc.device))
            t0 = time.perf_counter()
            with ckpt.preserved_rng():
                summary = evaluate(policy, self.eval_tasks, cfg.episodes_per_task, nfe=cfg.nfe, run=run)
            self.policy.train()
            record = runlog.eval_record(self.step, summary, time.perf_counter() - t0)
            self.log.write(runlog.EVAL_LOG, record, "eval")
            acc.print(runlog.eval_line(record))
        acc.wait_for_everyone()
        return summary


def train(cfg: tc.TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train (or resume) a run; returns the last train.jsonl record."""
    try:
        return Trainer(cfg, resume=resume, progress=progress).fit()
    finally:
        engine.close_process_group()


# ---- CLI --------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    from resvla.train import recipes

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "overrides: KEY=VALUE pairs for any config field, anywhere among the options, values parsed as JSON, e.g.\n"
        "  optim.lr_heads=3e-4 batch_size=128 ema.enabled=true policy.hidden=256\n"
        "  policy.backbone.name=frozen eval.suite=mt10 eval.every=1000 image_keys=[]\n"
        "every key with its type, default and meaning: resvla train --list-keys\n"
        "recipes (--recipe NAME: applied before the flags and overrides, which win over it):\n"
        f"{recipes.describe()}\n"
        "multi-process: accelerate launch --config_file configs/accelerate/ddp_cpu.yaml -m resvla.cli train ...\n"
        "see docs/training.md")
    parser.add_argument("--dataset", default=None, help="LeRobotDataset v3 root directory")
    parser.add_argument("--variant", default=None, choices=list(VARIANTS),
                        help="policy variant (default: resvla)")
    parser.add_argument("--preset", default=None,
                        help="policy preset: resvla: paper | release; pi0, regression: default")
    parser.add_argument("--recipe", default=None, metavar="NAME",
                        help=f"a named set of overrides: {', '.join(recipes.RECIPES)} (see below)")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: 10000)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="global batch size, split over processes (default: 64)")
    parser.add_argument("--out", default=None, help="run directory (checkpoints, logs)")
    parser.add_argument("--config", default=None, metavar="FILE", help="a JSON training config (see docs/training.md)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (overrides may extend steps)")
    parser.add_argument("--device", default=None, choices=["auto", "cpu", "cuda"],
                        help="where to train (default: auto, CUDA when there is a GPU)")
    parser.add_argument("--match-params", default=None, metavar="VARIANT[:PRESET]|none",
                        help="size the expert (depth, then width) so that the trainable parameters are within 2 %% of "
                             "this reference's on the same network and dataset (policy/match.py), e.g. resvla:paper; "
                             "a recipe does so by default for variants without an anchor (pi0, regression, mip); "
                             "none: keep the network as given")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config (matched, with --dataset counted on its features) and exit")
    parser.add_argument("--list-keys", action="store_true",
                        help="list every config key with its type, its value (the defaults, or what the other "
                             "options given resolve to) and its meaning, and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    tc.add_overrides_argument(parser, "config overrides (anywhere on the line; see --list-keys)")


def match_reference(option: str | None, recipe: str | None, cfg: tc.TrainConfig) -> tuple[str, str | None] | None:
    """(variant, preset) to size `cfg`'s expert to: `--match-params`, else the recipe's default for a
    variant policy/match.py matches by default; None: no matching."""
    from resvla.policy.match import matched_by_default, parse_reference
    from resvla.train.recipes import RECIPES

    if option is None:
        option = RECIPES[recipe].match if recipe and matched_by_default(cfg.policy.variant) else None
    return None if option in (None, "none") else parse_reference(option)


def matched_config(cfg: tc.TrainConfig, ref: tc.TrainConfig) -> tc.TrainConfig:
    """`cfg` with its expert sized to `ref`'s trainable parameters (policy/match.py), both counted with the
    dataset's features when there is a dataset; both counts and the change printed to stderr."""
    from resvla.policy.match import match_to

    features = policy_features(cfg, open_dataset(cfg, ())) if cfg.dataset else {}
    m = match_to(cfg.policy, ref.policy, features)
    where = f"on {cfg.dataset}'s features" if features else "on the config's own features (no --dataset)"
    print("match: " + m.describe(f"{cfg.policy.variant}/{cfg.policy.preset}", f"{ref.policy.variant}/"
                                 f"{ref.policy.preset}") + f", {where}", file=sys.stderr)
    return tc.apply_overrides(cfg, [f"policy.expert_depth={m.after[0]}", f"policy.hidden={m.after[1]}"])


def run(args: argparse.Namespace) -> int:
    from resvla.train.recipes import recipe_overrides

    tc.check_override_syntax(args.overrides)
    fields = dict(dataset=args.dataset, out=args.out, steps=args.steps, batch_size=args.batch_size,
                  device=getattr(args, "device", None))
    recipe = recipe_overrides(getattr(args, "recipe", None))
    base = None
    if args.resume:
        if not args.out:
            raise UserError("--resume needs --out RUN_DIR")
        found = ckpt.latest(args.out)
        if found is None:
            raise UserError(f"--resume: {args.out} holds no checkpoint to resume from")
        # The run's own config is the base; flags and overrides may change e.g. steps or eval.
        base = from_dict(tc.TrainConfig, ckpt.read_state(found)["config"])
    cfg = tc.build_config(args.config, args.overrides, variant=args.variant, preset=args.preset, base=base,
                          recipe=recipe, **fields)
    reference = match_reference(getattr(args, "match_params", None), getattr(args, "recipe", None), cfg)
    if base is None and reference is not None:  # a resumed run keeps the config it was matched with
        ref_variant, ref_preset = reference
        ref = tc.build_config(args.config, args.overrides, variant=ref_variant, preset=ref_preset, recipe=recipe,
                              **fields)
        cfg = matched_config(cfg, ref)
    if getattr(args, "list_keys", False):
        print(tc.format_keys(tc.config_keys(cfg)), end="")
        return 0
    if args.print_config:
        if cfg.dataset and Path(cfg.dataset).is_dir():  # show what the dataset decides, as train() will use it
            features = policy_features(cfg, open_dataset(cfg, ()))
            refuse_overridden_features(cfg.policy, features, cfg.dataset)
            cfg = dataclasses.replace(cfg, policy=with_values(cfg.policy, **features))
        print(json.dumps(to_dict(cfg), indent=2))
        return 0
    record = train(cfg, resume=args.resume, progress=not args.no_progress)
    if record and engine.is_main_rank():
        print(f"step {record['step']}: loss {record['loss']:.4f}  ·  policy: {Path(cfg.out) / 'checkpoints' / 'last'}",
              file=sys.stderr)
    engine.end_launched_process(0)
    return 0
