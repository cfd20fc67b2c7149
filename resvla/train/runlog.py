"""The run log: train.jsonl and eval.jsonl in the run directory (always), TensorBoard and wandb (when
asked), and the console lines that say the same — what one logged step and one evaluation record hold.

Only the main process writes. A resumed run first drops the lines from after its checkpoint, since it
replays those steps.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from resvla.common.heartbeat import rate_eta
from resvla.common.jsonl import append_jsonl, read_jsonl
from resvla.config import to_dict
from resvla.errors import UserError
from resvla.train import config as tc

TRAIN_LOG, EVAL_LOG = "train.jsonl", "eval.jsonl"


class RunLog:
    """train.jsonl / eval.jsonl (always), TensorBoard and wandb (when asked). Main process only."""

    def __init__(self, run_dir: Path, cfg: tc.TrainConfig, start_step: int, enabled: bool):
        self.enabled, self.run_dir = enabled, run_dir
        self.tb = self.wandb = None
        if not enabled:
            return
        # Lines from after the checkpoint we resume from are replayed: drop them (all of them when a
        # run killed before its first checkpoint starts again).
        for name in (TRAIN_LOG, EVAL_LOG):
            _truncate_jsonl(run_dir / name, start_step)
        if cfg.log.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step + 1 if start_step else None)
        if cfg.log.wandb:
            try:
                import wandb
            except ImportError as e:
                raise UserError("log.wandb=true needs wandb: pip install wandb") from e
            id_file = run_dir / "wandb_id.txt"
            run_id = id_file.read_text().strip() if id_file.exists() else wandb.util.generate_id()
            id_file.write_text(run_id)
            self.wandb = wandb.init(project=cfg.log.wandb_project, dir=str(run_dir), id=run_id, resume="allow",
                                    config=to_dict(cfg), name=run_dir.name)

    def write(self, name: str, record: dict, prefix: str) -> None:
        if not self.enabled:
            return
        append_jsonl(self.run_dir / name, record)
        step = record["step"]
        scalars = {k: v for k, v in record.items() if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool)}
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(f"{prefix}/{k}", v, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log({f"{prefix}/{k}": v for k, v in scalars.items()}, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def _truncate_jsonl(path: Path, max_step: int) -> None:
    if not path.exists():
        return
    keep = [r for r in read_jsonl(path) if r["step"] <= max_step]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
    os.replace(tmp, path)


class MetricWindow:
    """The steps since the last train.jsonl line: their metrics, their wall time and the part of it
    spent waiting for data."""

    def __init__(self):
        self.values: dict[str, list[float]] = {}
        self.start, self.data_s = time.perf_counter(), 0.0

    def add(self, metrics: dict[str, float], data_s: float) -> None:
        self.data_s += data_s
        for k, v in metrics.items():
            self.values.setdefault(k, []).append(v)

    def record(self, step: int, epoch: int, reduce) -> dict:
        """One train.jsonl line: the metrics' means (`reduce`d over the processes), the last learning
        rates, steps/s and the data-time share."""
        elapsed = time.perf_counter() - self.start
        n = len(self.values["loss"])
        return {"step": step, "epoch": epoch,
                **reduce({k: sum(v) / len(v) for k, v in self.values.items()}),
                **{k: v[-1] for k, v in self.values.items() if k.startswith("lr_")},
                "steps_per_s": n / elapsed, "data_share": self.data_s / elapsed}


def train_line(step: int, steps: int, first: int, last_record: dict, elapsed: float) -> str:
    """The heartbeat's console line where no progress bar shows (`first`: the step this process began at)."""
    loss = f" · loss {last_record['loss']:.4f}" if "loss" in last_record else ""
    return f"train: step {step}/{steps}{loss} · " + rate_eta(step - first, steps - first, elapsed, "step")


def eval_record(step: int, summary: dict, wall_s: float) -> dict:
    """One eval.jsonl line from `resvla.eval.evaluate`'s summary."""
    overall = summary["overall"]
    return {"step": step, "success": summary["success_rate"], "ci_low": overall["ci_low"],
            "ci_high": overall["ci_high"], "episodes": overall["n"], "nfe": summary.get("nfe"),
            "wall_s": round(wall_s, 1), "per_task": {t: v["rate"] for t, v in summary["per_task"].items()}}


def eval_line(record: dict) -> str:
    return (f"step {record['step']}: success {record['success']:.3f} "
            f"[{record['ci_low']:.3f}, {record['ci_high']:.3f}] over {record['episodes']} episodes")
