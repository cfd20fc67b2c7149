"""`resvla` command line. Each subcommand lives in its own module, which defines
`configure(parser)` (its arguments) and `run(args) -> int`; modules are imported
only when their command runs, so `resvla --help` stays fast.

Threads: every command runs torch on one thread per process (`--threads N` before the
command changes it; without it OMP_NUM_THREADS, when set, decides). Parallelism comes from
processes (evaluation workers, data-loader workers, study jobs): on a small CPU two threads
in each of two busy processes oversubscribe the cores, and one policy call that takes 12 ms
alone took 550 ms so (docs/speed.md). OMP_NUM_THREADS / MKL_NUM_THREADS are set before torch
is first imported, so spawned workers inherit the same policy.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from resvla import __version__
from resvla.errors import UserError

COMMANDS = {
    "quickstart": ("resvla.studies.quickstart", "collect MT10 demos, train ResVLA (paper, release) and π0-style (plain, matched), evaluate, plot"),
    "collect": ("resvla.envs.collect", "scripted demonstrations (Meta-World, LIBERO, ALOHA) → a LeRobotDataset v3"),
    "convert": ("resvla.envs.libero.hdf5", "convert other datasets into a LeRobotDataset v3 (libero-hdf5: LIBERO's official demo files)"),
    "convert-v21": ("resvla.data.convert_v21", "a LeRobot v2.1 dataset (LeRobot <= 0.2) → a LeRobotDataset v3, offline, by LeRobot's converter's rules"),
    "train": ("resvla.train.trainer", "train a policy on a LeRobotDataset v3"),
    "eval": ("resvla.eval.evaluate", "closed-loop evaluation (Meta-World, LIBERO, ALOHA) with 95% Wilson intervals"),
    "compare": ("resvla.eval.compare", "evaluations side by side: success with intervals, paired differences on shared episodes"),
    "serve": ("resvla.serve.server", "serve a checkpoint over the openpi websocket protocol"),
    "experiment": ("resvla.studies.experiment", "run a paper-hypothesis preset (several seeds, report)"),
    "robustness": ("resvla.studies.robustness", "success under LIBERO-Plus's seven perturbation axes, policies side by side"),
    "robustness-seeds": ("resvla.studies.robustness_seeds", "the robustness table over training seeds, from finished robustness studies"),
    "analyze": ("resvla.analysis.analyze", "mechanism diagnostics of checkpoints: loss collapse, transport, NFE 1, DCT spectrum"),
    "mechanisms": ("resvla.studies.mechanisms", "every variant on a clean and an obstacle suite (averaging fails there), seeds, report"),
    "style-study": ("resvla.studies.style_study", "which demonstration style separates the variants (collect, train, evaluate)"),
    "bench": ("resvla.bench.policies", "latency / throughput benchmark of every variant, side by side"),
    "bench-backbones": ("resvla.bench.backbones", "training-step time per backbone side by side, or the feature-map probe"),
    "bench-serve": ("resvla.bench.serve", "policy-server latency and throughput per batching mode and client count"),
    "bench-data": ("resvla.bench.data", "the training data loader: ms per batch and its share of a training step"),
}


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


def _command_of(argv: list[str]) -> str | None:
    """The first argument that is neither an option nor the value of the global --threads."""
    skip = False
    for a in argv:
        if skip:
            skip = False
        elif a == "--threads":
            skip = True
        elif not a.startswith("-"):
            return a
    return None


def _threads_of(argv: list[str]) -> int | None:
    """--threads N given before the command (a bad value is left for argparse to report)."""
    for i, a in enumerate(argv):
        if a == _command_of(argv):
            break
        value = argv[i + 1] if a == "--threads" and i + 1 < len(argv) else a[10:] if a.startswith("--threads=") else None
        if value is not None:
            return int(value) if value.isdigit() and int(value) > 0 else None
    return None


def set_thread_policy(threads: int | None = None) -> int:
    """One torch thread per process unless told otherwise: `threads`, else OMP_NUM_THREADS when the
    user set it, else 1. Sets OMP/MKL_NUM_THREADS (children inherit them; torch reads them when first
    imported) and, if torch is already imported, torch.set_num_threads. Returns the count."""
    if threads is None:
        env = os.environ.get("OMP_NUM_THREADS", "")
        threads = int(env) if env.isdigit() and int(env) > 0 else 1
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def _is_override(text: str) -> bool:
    return bool(_OVERRIDE.match(text))


_OVERRIDE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*=", re.ASCII)  # as resvla.train.config.is_override


def _take_overrides(parser: argparse.ArgumentParser, args: argparse.Namespace, extra: list[str]) -> None:
    """KEY=VALUE overrides may stand anywhere among a command's options: argparse gives its `nargs="*"`
    positional only the first group of them (`train --dataset D seed=0 --steps 20 policy.hidden=64`
    leaves policy.hidden=64 over), so the rest are appended here, in command-line order. Anything else
    left over (an unknown option, a stray word) is refused in one line."""
    dest = getattr(args, "_overrides", None)
    bad = [a for a in extra if dest is None or not _is_override(a)]
    if bad and dest is None:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    if bad:
        parser.error(f"unrecognized argument {bad[0]!r}: not an option of this command, nor a KEY=VALUE override")
    if extra:
        setattr(args, dest, [*getattr(args, dest), *extra])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="resvla",
        description="ResVLA: anchor a generative VLA policy on a regressed low-frequency intent, "
        "then refine it with a residual flow bridge.",
    )
    parser.add_argument("--version", action="version", version=f"resvla {__version__}")
    parser.add_argument("--threads", dest="_threads", type=_positive, default=None, metavar="N",
                        help="torch threads per process (default: 1, or OMP_NUM_THREADS when set); "
                             "parallelism comes from processes")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the chosen command's module is imported (and so configured in full).
    chosen = _command_of(argv)
    set_thread_policy(_threads_of(argv))  # before the command's module imports torch
    parsers = {}
    for name, (_, help_) in COMMANDS.items():
        p = parsers[name] = sub.add_parser(name, help=help_.replace("%", "%%"), description=help_)  # %-formatted
        if name == chosen:
            mod = importlib.import_module(COMMANDS[name][0])
            mod.configure(p)
            p.set_defaults(_run=mod.run)
    args, extra = parser.parse_known_args(argv)
    if args.command is None:
        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        parser.print_help()
        return 0
    _take_overrides(parsers[args.command], args, extra)
    set_thread_policy(args._threads)  # the module imported torch: make sure it took the setting
    try:
        return int(args._run(args) or 0)
    except UserError as e:
        print(f"resvla {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nresvla {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
