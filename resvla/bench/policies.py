"""`resvla bench`: latency and throughput of every variant, side by side, in one run.

    resvla bench                       # state + instruction policies, 1 thread
    resvla bench --image-size 96 --json runs/bench.json policy.hidden=64

It measures, on the same machine and settings:
  * latency per action chunk (`policy.sample`) for resvla paper/release, the release's single-stack
    architecture (`--single-stack`, see ARMS), pi0 and regression at each NFE, at batch 1 and batch 32:
    median over repeats after warm-up;
  * a real training step (`resvla.train.train` on a `ChunkDataset`): step time,
    samples/s, the share of the step spent waiting for data, and the loss on that one fixed batch
    at the first step and over the last 10.
The data is a small synthetic LeRobot dataset built with the real writer (or --dataset).
This is a benchmark, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from resvla.common.tables import markdown_table, number
from resvla.data.chunks import ChunkDataset
from resvla.data.writer import DatasetWriter
from resvla.errors import UserError
from resvla.policy import COMPILE_BACKENDS
from resvla.policy.policy import Policy
from resvla.train import config as tc
from resvla.train.dataset import policy_features

# (variant, preset[, anchor fraction]). With a third item the arm is the release's single stack
# (policy.architecture=single_stack, nn/single_stack.py) with that anchor_fraction, its stack as deep as
# the other arms' anchor and expert together (expert_depth + anchor_depth blocks): the same blocks, one stack.
ARMS = (("resvla", "paper"), ("resvla", "release"), ("resvla", "release", 0.85), ("pi0", "default"),
        ("regression", "default"))
CAMERA = "observation.images.corner2"


def arm_name(variant: str, preset: str, fraction: float | None = None) -> str:
    name = variant if preset == "default" else f"{variant}-{preset}"
    return name if fraction is None else f"{name}-single{fraction:g}"


def with_single_stack(arms, fractions) -> tuple:
    """`arms` with their single-stack arms replaced by one (resvla, release, f) per fraction, after resvla-release."""
    base = [a for a in arms if len(a) == 2]
    at = next((i + 1 for i, a in enumerate(base) if a == ("resvla", "release")), len(base))
    return (*base[:at], *(("resvla", "release", f) for f in fractions), *base[at:])


# ---- a small dataset written with the real LeRobot writer -------------------------------------


def build_dataset(root: str | Path, episodes: int = 12, length: int = 80, state_dim: int = 39,
                  image_size: int = 0, seed: int = 0) -> Path:
    """Smooth random trajectories (4-d actions, `state_dim` state, optional camera) as a LeRobot v3 dataset."""

    rng = np.random.default_rng(seed)
    features = {
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
    }
    if image_size:
        features[CAMERA] = {"dtype": "image", "shape": [image_size, image_size, 3]}
    tasks = ["reach the goal", "push the puck to the goal", "open the drawer", "press the button"]
    t = np.linspace(0, 1, length, dtype=np.float32)[:, None]
    with DatasetWriter(root, fps=80, robot_type="sawyer", features=features,
                       resvla_meta={"synthetic": "bench"}) as w:
        for e in range(episodes):
            freq, phase = rng.uniform(0.5, 2, 4), rng.uniform(0, 6.3, 4)
            action = np.tanh(np.sin(2 * np.pi * freq * t + phase)).astype(np.float32)
            state = np.cumsum(np.pad(action, ((0, 0), (0, max(0, state_dim - 4))))[:, :state_dim], 0) * 0.01
            frames = {"observation.state": state.astype(np.float32), "action": action}
            if image_size:
                frames[CAMERA] = rng.integers(0, 256, (length, image_size, image_size, 3), dtype=np.uint8)
            w.add_episode(frames, task=tasks[e % len(tasks)])
    return Path(root)


# ---- measurements -----------------------------------------------------------------------------


BENCH_RESERVED = {"policy.variant": "the arms choose the variant", "policy.preset": "the arms choose the preset"}


def policy_overrides(items) -> list[str]:
    """The policy overrides of every arm in `resvla train`'s names (policy.hidden=64), checked through the
    config loader; the old short names (hidden=64) are read as policy.* with a deprecation note."""
    return tc.dotted_overrides(list(items), "bench", policy_only=True, reserved=BENCH_RESERVED)


def _train_config(variant: str, preset: str, dataset: Path, out: Path, overrides: list[str], **fields):
    return tc.build_config(None, [*policy_overrides(overrides), *fields.pop("extra", [])],
                           variant=variant, preset=preset, dataset=str(dataset), out=str(out), **fields)


def make_policy(variant: str, preset: str, dataset, overrides: list[str], fraction: float | None = None):
    """The policy `resvla train` would build for this dataset (features and stats from it), untrained;
    with `fraction`, the single stack of the same blocks (see ARMS)."""

    cfg = _train_config(variant, preset, Path(dataset.root), Path("unused"), overrides)
    policy_cfg = dataclasses.replace(cfg.policy, **policy_features(cfg, dataset))
    if fraction is not None:
        policy_cfg = dataclasses.replace(policy_cfg, architecture="single_stack", anchor_fraction=fraction,
                                         expert_depth=policy_cfg.expert_depth + policy_cfg.anchor_depth)
    return Policy(policy_cfg, dataset.stats).eval()


def first_batch(dataset, size: int) -> dict:
    items = [dataset[i % len(dataset)] for i in range(size)]
    return torch.utils.data.default_collate(items)


def time_calls(fn, repeats: int, warmup: int) -> list[float]:
    """Wall seconds of `repeats` calls of fn() after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def sample_times(policy, batch: dict, nfe: int | None, repeats: int, warmup: int) -> list[float]:
    """Wall seconds of `policy.sample(batch, nfe)` calls (fixed noise seed), after warm-up."""

    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        return time_calls(lambda: policy.sample(batch, nfe=nfe, generator=gen), repeats, warmup)


def latency_rows(policy, name: str, dataset, nfes: list[int], batches: list[int], repeats: int,
                 warmup: int) -> list[dict]:
    rows = []
    variant, flows = policy.config.variant, policy.variant.flow
    for nfe in (nfes if flows else [1]):  # a row without a flow has no integration steps: benched once
        for b in batches:
            times = sample_times(policy, first_batch(dataset, b), nfe, repeats, warmup)
            med = statistics.median(times) * 1000
            rows.append({"policy": name, "variant": variant, "nfe": nfe if flows else None,
                         "batch": b, "ms_median": med, "ms_p90": float(np.quantile(times, 0.9)) * 1000,
                         "ms_per_chunk": med / b, "repeats": repeats})
    return rows


def matmul_peak(n: int = 512, calls: int = 3) -> float:
    """GFLOP/s of the best of `calls` (n × n) @ (n × n) fp32 matmuls on the current threads: the
    machine's measured matmul peak, sampled between the other measurements so that it sees the same load."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = min(time_calls(lambda: a @ b, calls, 1))
    return 2 * n**3 / best / 1e9


def count_flops(fn) -> int:
    """FLOPs of one fn() call as torch's FlopCounterMode counts them (matmuls, convolutions, attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def interleaved(fns: dict, repeats: int, warmup: int, between=None) -> dict[str, list[float]]:
    """Wall seconds of each fn, called in turn (a, b, c, a, b, c, …) so that load hits every arm alike;
    `between()` runs once per round, untimed (e.g. a peak sample)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
        if between is not None:
            between()
    return out


def _train_step(policy, optimizer, batch: dict):
    """One training step on `batch`; `step.losses` collects every step's loss."""
    def step():
        loss, _ = policy.loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step.losses.append(loss.item())
    step.losses = []
    return step


def _ratios(rows: list[dict], key: str, group: tuple[str, ...], base: str) -> None:
    """Adds `key`_ratio: each row's value over the `base` arm's in the same group."""
    for r in rows:
        ref = next((x for x in rows if x["policy"] == base and all(x[g] == r[g] for g in group)), None)
        r[f"{key}_ratio"] = r[key] / ref[key] if ref else None


def run_bench(dataset_root: Path | None = None, work: Path | None = None, *, overrides: list[str] = (),
              nfes: list[int] = (1, 2, 4, 10), batches: list[int] = (1, 32), repeats: int = 20, warmup: int = 10,
              train_batch: int = 64, train_window: int = 10, train_windows: int = 3, num_workers: int = 0,
              threads: int = 1, image_size: int = 0, arms=ARMS, progress: bool = True,
              compile: tuple[str, ...] = (), train_compile: bool = False) -> dict:
    """Every measurement, as one JSON-ready dict. The arms are interleaved call by call (latency) and
    step by step (training); the matmul peak is sampled between rounds of the training steps.
    `train_window × train_windows` timed training steps per arm follow `train_window` warm-up steps;
    `num_workers` is kept for the record (the steps run on one pre-collated batch; data loading is
    timed on its own). With `compile` (backends of policy/compiled.py: "trace", "inductor"), every arm
    also runs as `NAME+BACKEND` (a copy with `Policy.compile_inference(backend=BACKEND)`), interleaved
    with the eager arms in the latency rounds; a graph is built in the warm-up calls. With
    `train_compile`, every arm also trains as `NAME+compile` (a copy with `resvla train compile=true`'s
    torch.compile of the expert and anchor, compiled in the warm-up steps)."""
    import copy

    from resvla.train.engine import compile_heads
    from resvla.train.optim import make_adamw

    torch.set_num_threads(threads)
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="resvla-bench-")
        work = Path(tmp.name)
    try:
        built = dataset_root is None
        if built:
            dataset_root = build_dataset(work / "dataset", image_size=image_size)
        dataset = ChunkDataset(dataset_root, 16)
        overrides = policy_overrides(overrides)
        result: dict = {
            "threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version(),
            "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "dataset": {"root": None if built else str(dataset_root), "synthetic": built,
                        "frames": len(dataset), "cameras": dataset.image_keys,
                        "state_dim": int(dataset.states.shape[1]) if dataset.states is not None else 0},
            "policy_overrides": overrides, "repeats": repeats, "warmup": warmup,
            "latency": [], "train": [], "interleaved": True, "compile": list(compile),
            "train_compile": bool(train_compile),
        }
        names = [arm_name(*arm) for arm in arms]
        policies = {arm_name(*arm): make_policy(*arm[:2], dataset, overrides, *arm[2:]) for arm in arms}
        result["params"] = {n: sum(p.numel() for p in pol.parameters()) for n, pol in policies.items()}
        result["trainable_params"] = {n: sum(p.numel() for p in pol.parameters() if p.requires_grad)
                                      for n, pol in policies.items()}
        timed = dict(policies)
        for backend in compile:
            for n, pol in policies.items():
                timed[f"{n}+{backend}"] = copy.deepcopy(pol).compile_inference(backend=backend)
        cases = [(nfe, b) for nfe in nfes for b in batches]
        bar = tqdm(total=len(cases) + 1, desc="bench", unit="job", disable=None if progress else True, dynamic_ncols=True)
        gen = torch.Generator().manual_seed(0)
        for nfe, b in cases:
            bar.set_postfix(now=f"latency nfe {nfe} batch {b}")
            batch = first_batch(dataset, b)
            todo = {n: pol for n, pol in timed.items() if pol.variant.flow or nfe == nfes[0]}
            with torch.inference_mode():
                calls = {n: (lambda pol=pol, batch=batch, nfe=nfe: pol.sample(batch, nfe=nfe, generator=gen))
                         for n, pol in todo.items()}
                times = interleaved(calls, repeats, warmup)
                # a compiled graph runs outside Python's dispatch, where FlopCounterMode counts: the eager arm's
                flops = {n: count_flops(fn) for n, fn in calls.items() if not timed[n].inference_compiled}
                flops.update({n: flops[n.split("+")[0]] for n in calls if n not in flops})
            for n, ts in times.items():
                med = statistics.median(ts) * 1000
                flow_ = timed[n].variant.flow
                result["latency"].append({
                    "policy": n, "variant": timed[n].config.variant, "nfe": nfe if flow_ else None, "batch": b,
                    "ms_median": med, "ms_p90": float(np.quantile(ts, 0.9)) * 1000, "ms_per_chunk": med / b,
                    "repeats": repeats, "flops": flops[n], "compiled": timed[n].inference_compiled})
            bar.update(1)
        _ratios(result["latency"], "ms_median", ("batch", "nfe"), names[-2] if len(names) > 1 else names[0])

        bar.set_postfix(now="training steps")
        steps = train_window * train_windows
        train_batch_ = first_batch(dataset, train_batch)
        fns, flops, trained = {}, {}, dict(policies)
        if train_compile:
            for n, pol in policies.items():
                trained[f"{n}+compile"] = copy.deepcopy(pol)
                compile_heads(trained[f"{n}+compile"])
        for n, pol in trained.items():
            pol.train()
            opt = make_adamw([{"params": [p for p in pol.parameters() if p.requires_grad]}], lr=1e-4)
            fns[n] = _train_step(pol, opt, train_batch_)
            fns[n]()  # the optimizer's state exists (and a compiled arm is compiled) before timing
            # compiled kernels run outside Python's dispatch, where FlopCounterMode counts: the eager arm's
            flops[n] = count_flops(fns[n]) if n in policies else flops[n.removesuffix("+compile")]
        peaks: list[float] = []
        times = interleaved(fns, steps, train_window, between=lambda: peaks.append(matmul_peak()))
        data_s = time_calls(lambda: first_batch(dataset, train_batch), max(3, min(steps, 10)), 1)
        for pol in trained.values():
            pol.eval()
        peak = statistics.median(peaks)
        data_med = statistics.median(data_s)
        result["matmul_peak_gflops"] = peak
        for n, ts in times.items():
            step_s = statistics.median(ts)
            result["train"].append({
                "policy": n, "variant": trained[n].config.variant, "batch_size": train_batch,
                "compiled": n not in policies,
                "step_ms": step_s * 1000, "step_ms_p90": float(np.quantile(ts, 0.9)) * 1000,
                "samples_per_s": train_batch / step_s, "data_ms": data_med * 1000,
                "data_share": data_med / (data_med + step_s), "num_workers": num_workers, "steps_timed": steps,
                "flops": flops[n], "gflops_per_s": flops[n] / step_s / 1e9,
                "peak_fraction": flops[n] / step_s / 1e9 / peak,
                "params": result["params"][n.split("+")[0]],
                "trainable_params": result["trainable_params"][n.split("+")[0]],
                # the same fixed batch every step: the first step's loss, the mean of the last `train_window`
                "steps_total": len(fns[n].losses), "loss_first": fns[n].losses[0],
                "loss_last": statistics.fmean(fns[n].losses[-train_window:]),
                "architecture": trained[n].config.architecture})
        _ratios(result["train"], "step_ms", (), names[-2] if len(names) > 1 else names[0])
        result["load_avg_1min_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        bar.update(1)
        bar.close()
        return result
    finally:
        if tmp is not None:
            tmp.cleanup()


def markdown(result: dict) -> str:
    batches = sorted({r["batch"] for r in result["latency"]})
    keys = list(dict.fromkeys((r["policy"], r["nfe"]) for r in result["latency"]))
    base = next((r["policy"] for r in result["latency"] if r.get("ms_median_ratio") == 1.0), None)
    rows = []
    for name, nfe in keys:
        cells = [name, "–" if nfe is None else nfe]
        for b in batches:
            r = next(x for x in result["latency"] if (x["policy"], x["nfe"], x["batch"]) == (name, nfe, b))
            cell = number(r["ms_median"], ".2f") + (f" ({number(r['ms_per_chunk'], '.2f')}/chunk)" if b > 1 else "")
            if r.get("ms_median_ratio") is not None:
                cell += f" · ×{r['ms_median_ratio']:.2f}"
            cells.append(cell)
        rows.append(cells)
    load = number(result.get("load_avg_1min"), ".1f")
    if result.get("load_avg_1min_end") is not None:
        load += f"→{number(result['load_avg_1min_end'], '.1f')}"
    head = [f"torch {result['torch']} · {result['threads']} thread(s) · {result['cpu_count']} CPUs · "
            f"load {load} · median of {result['repeats']} after {result['warmup']} warm-up, arms interleaved · "
            f"policy overrides: {' '.join(result['policy_overrides']) or 'none'}"
            + (f" · measured fp32 matmul peak {result['matmul_peak_gflops']:.0f} GFLOP/s"
               if result.get("matmul_peak_gflops") else ""), ""]
    lat = markdown_table(["policy", "NFE", *(f"batch {b}: ms per call" + (f" · ratio to {base}" if base else "")
                                             for b in batches)], rows, "lr" + "r" * len(batches))
    train = markdown_table(
        ["policy", "trainable params", "batch", "step (ms)", "ratio", "GFLOP/step", "GFLOP/s", "of peak",
         "samples/s", "data-loading share", "loss: step 1 → last 10 (fixed batch)"],
        [[r["policy"], f"{r['trainable_params']:,}", r["batch_size"], number(r["step_ms"], ".1f"),
          f"×{r['step_ms_ratio']:.2f}" if r.get("step_ms_ratio") is not None else "–",
          number(r.get("flops", 0) / 1e9, ".3f"), number(r.get("gflops_per_s"), ".1f"),
          f"{100 * r['peak_fraction']:.0f} %" if r.get("peak_fraction") is not None else "–",
          number(r["samples_per_s"], ".0f"), f"{100 * r['data_share']:.1f} %",
          f"{number(r.get('loss_first'), '.3f')} → {number(r.get('loss_last'), '.3f')} ({r.get('steps_total', '?')} steps)"]
         for r in result["train"]], "lrrrrrrrrrr")
    return "\n".join(head) + "\n**Latency per action chunk** (`policy.sample`)\n\n" + lat + \
        "\n**Training step** (forward, backward, fused AdamW on one collated batch; arms interleaved)\n\n" + train


# ---- CLI --------------------------------------------------------------------------------------


def _ints(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from e
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _fractions(text: str) -> list[float]:
    """Comma list of single-stack anchor fractions in (0, 1); 'none' or '' for no single-stack arm."""
    if text.strip().lower() in ("", "none"):
        return []
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a comma list of fractions, got {text!r}") from e
    if not all(0 < v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"anchor fractions must be in (0, 1), got {text!r}")
    return values


def _backends(text: str) -> list[str]:
    values = [x.strip() for x in text.split(",") if x.strip()]
    if "=" in text:  # `--compile policy.hidden=64`: the optional value took an override
        raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(COMPILE_BACKENDS)}, got the override "
                                         f"{text!r}: write the backend (--compile trace {text}) or the overrides first")
    if not values or any(v not in COMPILE_BACKENDS for v in values):
        raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(COMPILE_BACKENDS)}, got {text!r}")
    return list(dict.fromkeys(values))


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON here")
    parser.add_argument("--markdown", default=None, metavar="FILE", help="also write the tables as markdown here")
    parser.add_argument("--dataset", default=None,
                        help="a LeRobotDataset v3 to load (default: build a small synthetic one in a temp dir)")
    parser.add_argument("--image-size", type=int, default=0,
                        help="the synthetic dataset gets a camera of this size (default: 0, state + instruction)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, fixed for the whole run (default: 1)")
    parser.add_argument("--nfe", type=_ints, default=[1, 2, 4, 10], help="NFE values (default: 1,2,4,10)")
    parser.add_argument("--batch", type=_ints, default=[1, 32], help="inference batch sizes (default: 1,32)")
    parser.add_argument("--single-stack", type=_fractions, default=[0.85], metavar="FRACTIONS",
                        help="anchor fractions of the single-stack arms (resvla release preset, "
                             "policy.architecture=single_stack, as many blocks as the other arms' anchor + "
                             "expert); 'none' for none (default: 0.85)")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per measurement (default: 20)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed calls first (default: 10)")
    parser.add_argument("--train-batch", type=int, default=64, help="training batch size (default: 64)")
    parser.add_argument("--train-steps", type=int, default=30,
                        help="timed training steps per variant, after 10 warm-up steps (default: 30)")
    parser.add_argument("--num-workers", type=int, default=0,
                        help="data-loader worker processes in the training step (default: 0)")
    tc.add_overrides_argument(parser, "policy config overrides for every variant, in resvla train's names "
                                      "(resvla train --list-keys), e.g. policy.hidden=64 policy.expert_depth=3")
    parser.add_argument("--compile", type=_backends, nargs="?", const=["trace"], default=[], metavar="BACKENDS",
                        help="also time every arm's compiled inference path (Policy.compile_inference) as "
                             "NAME+BACKEND, interleaved with the eager arms: a comma list of trace (torch.jit "
                             "trace+freeze, ≈0.1–1 s a shape) and inductor (AOTInductor, C++; ≈10–40 s a shape); "
                             "--compile alone is trace")
    parser.add_argument("--train-compile", action="store_true",
                        help="also time every arm's training step with `resvla train compile=true` (torch.compile "
                             "of the expert and anchor; ≈1 min to compile an arm on 2 cores) as NAME+compile")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.threads < 1 or args.repeats < 1 or args.warmup < 0 or args.train_steps < 1:
        raise UserError("--threads, --repeats and --train-steps must be ≥ 1, --warmup ≥ 0")
    args.overrides = policy_overrides(args.overrides)  # before any work
    window = 10
    result = run_bench(Path(args.dataset) if args.dataset else None, overrides=args.overrides, nfes=args.nfe,
                       batches=args.batch, repeats=args.repeats, warmup=args.warmup, train_batch=args.train_batch,
                       train_window=window, train_windows=max(1, -(-args.train_steps // window)),
                       num_workers=args.num_workers, threads=args.threads, image_size=args.image_size,
                       arms=with_single_stack(ARMS, args.single_stack),
                       progress=not args.no_progress, compile=tuple(args.compile),
                       train_compile=args.train_compile)
    text = markdown(result)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"json: {args.json}", file=sys.stderr)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(text)
    return 0
