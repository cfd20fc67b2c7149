"""`resvla train` on real (synthetic) LeRobot datasets on disk, with a tiny policy."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from resvla import spectral
from resvla.cli import main as cli_main
from resvla.common.jsonl import read_jsonl
from resvla.config import ConfigError
from resvla.data.chunks import ChunkDataset
from resvla.data.writer import DatasetWriter
from resvla.errors import UserError
from resvla.policy.policy import Policy
from resvla.train import checkpoint as ckpt
from resvla.train import config as tc
from resvla.train.optim import WarmupCosine, param_groups
from resvla.train.runlog import EVAL_LOG, TRAIN_LOG
from resvla.train.trainer import Trainer, train

torch.set_num_threads(1)
CAM = "observation.images.cam"
REPO = Path(__file__).resolve().parents[2]


def write_dataset(root: Path, *, episodes: int = 6, length: int = 24, action_dim: int = 4, size: int = 16,
                  seed: int = 0, scale: float = 1.0) -> Path:
    """A learnable toy task: the state moves toward a goal; the action is the (clipped) step to it.
    The image shows the goal as a bright pixel; the instruction names one of two goal sets."""
    rng = np.random.default_rng(seed)
    features = {
        "observation.state": {"dtype": "float32", "shape": [4], "names": None},
        CAM: {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
    }
    w = DatasetWriter(root, fps=10, robot_type="toy", features=features)
    for e in range(episodes):
        # goal: xy seen in the image, zw named by the instruction
        goal = np.array([*rng.uniform(-1, 1, 2), *((0.5, -0.5) if e % 2 else (-0.5, 0.5))], np.float32)
        state = np.zeros((length, 4), np.float32)
        actions = np.zeros((length, action_dim), np.float32)
        s = rng.uniform(-1, 1, 4).astype(np.float32)
        for t in range(length):
            state[t] = s
            a = 0.15 * (goal - s)
            actions[t] = scale * np.resize(a, action_dim)
            s = s + a
        images = np.zeros((length, size, size, 3), np.uint8)
        gy, gx = ((goal[:2] + 1) / 2 * (size - 1)).astype(int)
        images[:, gy, gx] = 255
        w.add_episode({"observation.state": state, CAM: images, "action": actions},
                      task="reach the left goal" if e % 2 else "reach the right goal")
    w.finalize()
    return root


TINY_POLICY = [
    "policy.hidden=32", "policy.heads=2", "policy.expert_depth=1", "policy.anchor_depth=1",
    "policy.anchor_queries=2", "policy.backbone.width=32", "policy.backbone.tiny.conv_channels=[8]",
    "policy.chunk_size=4", "policy.n_action_steps=2", "policy.cutoff_k=2",
]


def config(dataset: Path, out: Path, *extra: str, variant: str = "resvla", steps: int = 20) -> tc.TrainConfig:
    return tc.build_config(None, [
        *TINY_POLICY, "batch_size=8", "num_workers=0", "optim.warmup_steps=3", "log.every=1",
        "log.tensorboard=false", "eval.suite=none", "checkpoint_every=10", *extra,
    ], variant=variant, dataset=str(dataset), out=str(out), steps=steps)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "toy")


def _params(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def _losses(run_dir: Path) -> list[float]:
    return [r["loss"] for r in read_jsonl(run_dir / TRAIN_LOG)]


# ---- parameter groups -------------------------------------------------------


def test_backbone_and_heads_get_their_own_learning_rates(dataset, tmp_path):
    trainer = Trainer(config(dataset, tmp_path / "run", "optim.lr_backbone=1e-5", "optim.lr_heads=1e-3",
                             "optim.warmup_steps=0", "optim.schedule=constant"), progress=False)
    # the tiny backbone trains from scratch: all of it at the heads' rate
    groups = {g["name"]: g for g in trainer.optimizer.param_groups}
    assert all(name.startswith("heads") and g["lr"] == 1e-3 for name, g in groups.items())
    n_params = sum(len(g["params"]) for g in groups.values())
    assert n_params == len([p for p in trainer.policy.parameters() if p.requires_grad])
    # a backbone with pretrained weights: those, and only those, get lr_backbone
    policy, optim = trainer.policy, trainer.cfg.optim
    pretrained = list(policy.backbone.text_embed.parameters())
    policy.backbone.pretrained_parameters = lambda: pretrained
    groups = {g["name"]: g for g in param_groups(policy, optim)}
    ids = {id(p) for p in pretrained}
    for name, g in groups.items():
        assert g["lr"] == (1e-5 if name.startswith("backbone") else 1e-3)
        assert all((id(p) in ids) == name.startswith("backbone") for p in g["params"])
        assert g["weight_decay"] == (0.0 if name.endswith("no_decay") else 1e-4)
    assert sum(len(g["params"]) for n, g in groups.items() if n.startswith("backbone")) == len(pretrained)


# ---- training, checkpoints, resume --------------------------------------------------------


def test_short_run_loss_falls_and_the_run_dir_loads_as_a_policy(dataset, tmp_path):
    run = tmp_path / "run"
    train(config(dataset, run, "optim.lr_heads=3e-3", "optim.lr_backbone=3e-3", "log.every=10",
                 "log.tensorboard=true", "checkpoint_every=50", steps=100), progress=False)
    losses = _losses(run)
    assert len(losses) == 10 and losses[-1] < 0.4 * losses[0], losses
    rec = read_jsonl(run / TRAIN_LOG)[-1]
    for key in ("step", "loss", "fm_loss", "anchor_loss", "grad_norm", "lr_heads", "steps_per_s",
                "data_share", "epoch"):
        assert key in rec, key
    assert "lr_backbone" not in rec  # the tiny backbone has no pretrained weights, so no such group
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000050", "000100", "last"]
    policy = Policy.from_pretrained(run)  # RUN_DIR itself
    same = Policy.from_pretrained(run / "checkpoints" / "last")
    for a, b in zip(policy.state_dict().values(), same.state_dict().values()):
        assert torch.equal(a, b)
    assert policy.config.image_keys == (CAM,) and policy.config.image_size == (16, 16)


def test_resume_after_a_kill_is_bitwise_identical(dataset, tmp_path):
    """20 straight steps == 10 steps, abandon the process state, resume, 10 more: same bits.
    Flow noise, augmentation, EMA and a data-loader worker are all in play."""
    extra = ["augment=true", "ema.enabled=true", "ema.decay=0.9"]
    straight = Trainer(config(dataset, tmp_path / "a", *extra), progress=False)
    straight.fit()

    first = Trainer(config(dataset, tmp_path / "b", *extra, "num_workers=1"), progress=False)
    first.fit(stop_at=13)  # checkpoint at 10, then 3 steps that are lost with the "killed" process
    del first
    torch.manual_seed(12345)  # whatever the RNG holds now must not matter
    resumed = Trainer(config(dataset, tmp_path / "b", *extra), resume=True, progress=False)
    assert resumed.step == 10
    resumed.fit()

    for name, (a, b) in {"policy": (straight.policy, resumed.policy),
                         "ema": (straight.ema.model, resumed.ema.model)}.items():
        pa, pb = _params(a), _params(b)
        assert pa.keys() == pb.keys()
        for k in pa:
            assert torch.equal(pa[k], pb[k]), f"{name}.{k} differs"
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")  # replayed steps 11-13 were dropped from the log
    assert [r["step"] for r in read_jsonl(tmp_path / "b" / TRAIN_LOG)] == list(range(1, 21))
    # the exported policy is the EMA
    exported = Policy.from_pretrained(tmp_path / "b")
    for k, v in exported.state_dict().items():
        assert torch.equal(v, resumed.ema.model.state_dict()[k])


def test_stats_in_the_checkpoint_are_the_ones_used_at_inference(dataset, tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(config(dataset, run, steps=10), progress=False)
    trainer.fit()
    stats = trainer.dataset.stats
    loaded = Policy.from_pretrained(run)
    norm = loaded.normalizer
    for feature in ("action", "observation.state"):
        lo, hi = norm._lo_hi(feature)
        assert torch.allclose(lo, torch.tensor(stats[feature]["mean"], dtype=torch.float32))
        assert torch.allclose(hi, torch.tensor(stats[feature]["std"], dtype=torch.float32))
    # the same raw chunks as the trained policy, from the files alone
    batch = torch.utils.data.default_collate([trainer.dataset[i] for i in (0, 7, 30)])
    trainer.policy.eval()
    a = trainer.policy.sample(batch, generator=torch.Generator().manual_seed(0))
    b = loaded.sample(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    # resuming on a dataset with other statistics keeps the checkpoint's
    other = write_dataset(tmp_path / "rescaled", scale=0.5, seed=1)
    resumed = Trainer(config(other, run, steps=12), resume=True, progress=False)
    lo, _ = resumed.policy.normalizer._lo_hi("action")
    assert torch.allclose(lo, torch.tensor(stats["action"]["mean"], dtype=torch.float32))


def test_energy_cutoff_is_resolved_from_the_data_and_recorded(dataset, tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(config(dataset, run, "policy.cutoff=energy", "policy.energy_fraction=0.9", steps=1),
                      progress=False)
    ds = trainer.dataset
    chunks = torch.from_numpy(np.stack([ds.action_chunk(i) for i in range(len(ds))]))
    mean, std = (torch.tensor(ds.stats["action"][k], dtype=torch.float32) for k in ("mean", "std"))
    expected = spectral.energy_cutoff((chunks - mean) / (std + 1e-6), 0.9)
    assert trainer.cfg.policy.cutoff_k == expected
    assert json.loads((run / "train_config.json").read_text())["policy"]["cutoff_k"] == expected


# ---- bad inputs give one clear line -----------------------------------------------------------


def test_missing_and_partial_datasets(tmp_path):
    with pytest.raises(UserError, match="nowhere"):
        Trainer(config(tmp_path / "nowhere", tmp_path / "r1"), progress=False)
    partial = write_dataset(tmp_path / "partial", episodes=2)
    next((partial / "data").rglob("*.parquet")).unlink()
    with pytest.raises(UserError):
        Trainer(config(partial, tmp_path / "r2"), progress=False)
    no_stats = write_dataset(tmp_path / "nostats", episodes=2)
    (no_stats / "meta" / "stats.json").unlink()
    with pytest.raises(UserError):
        Trainer(config(no_stats, tmp_path / "r3"), progress=False)


def _poison(root: Path, row: int) -> None:
    """Put a NaN into the stored action of dataset row `row` (the writer itself refuses NaN)."""

    path = next((root / "data").rglob("*.parquet"))
    table = pq.read_table(path)
    actions = np.stack(table.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
    actions[row, 0] = np.nan
    col = pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), actions.shape[1])
    table = table.set_column(table.schema.get_field_index("action"), table.schema.field("action"), col)
    pq.write_table(table, path)


def test_nan_in_actions_names_episode_and_frame(tmp_path):
    bad = write_dataset(tmp_path / "nan", episodes=3, length=24)
    _poison(bad, 2 * 24 + 5)
    with pytest.raises(UserError, match=r"episode 2, frame 5"):
        Trainer(config(bad, tmp_path / "run"), progress=False)


def test_unknown_config_keys_and_bad_values():
    with pytest.raises(ConfigError, match="optim.lr_head"):
        tc.build_config(None, ["optim.lr_head=1e-3"])
    with pytest.raises(ConfigError, match="hiden"):
        tc.build_config(None, ["policy.hiden=3"])
    with pytest.raises(ConfigError, match="steps"):
        tc.build_config(None, ["steps=0"])
    with pytest.raises(ConfigError, match="unknown preset"):
        tc.build_config(None, [], preset="nope")


def test_resume_with_a_different_dataset_or_policy_is_refused(dataset, tmp_path):
    run = tmp_path / "run"
    train(config(dataset, run, steps=10), progress=False)
    with pytest.raises(UserError, match="already holds a run"):
        Trainer(config(dataset, run, steps=20), progress=False)
    wider = write_dataset(tmp_path / "wider", episodes=3, action_dim=6)
    with pytest.raises(UserError, match=r"does not match the checkpoint.*action_dim is 6 in the dataset, 4"):
        Trainer(config(wider, run, steps=20), resume=True, progress=False)
    with pytest.raises(UserError, match=r"incompatible config: policy hidden=32 there, 64 here"):
        Trainer(config(dataset, run, "policy.hidden=64", steps=20), resume=True, progress=False)
    with pytest.raises(UserError, match="no checkpoint"):
        Trainer(config(dataset, tmp_path / "empty"), resume=True, progress=False)


def test_cli_prints_user_errors_without_a_traceback(dataset, tmp_path, capsys):
    code = cli_main(["train", "--dataset", str(tmp_path / "missing"), "--out", str(tmp_path / "r"), "--steps", "2"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("resvla train: error:") and "Traceback" not in err
    assert cli_main(["train", "--dataset", str(dataset), "--out", str(tmp_path / "r"), "optim.bogus=1"]) == 2
    assert "optim.bogus" in capsys.readouterr().err


def test_cli_train_then_resume_extends_the_run(dataset, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--dataset", str(dataset), "--variant", "pi0", "--steps", "6", "--batch-size", "8",
            "--out", str(run), "--no-progress", *TINY_POLICY, "num_workers=0", "eval.suite=none",
            "log.tensorboard=false", "log.every=2", "optim.warmup_steps=2"]
    assert cli_main(args) == 0
    assert cli_main(["train", "--out", str(run), "--resume", "--no-progress", "steps=10"]) == 0
    records = read_jsonl(run / TRAIN_LOG)
    assert [r["step"] for r in records] == [2, 4, 6, 8, 10]
    # steps 7-10 follow the extended schedule (cosine over 10 steps), steps 1-6 the original one (over 6)
    lr = tc.OptimConfig().lr_heads
    assert records[2]["lr_heads"] == pytest.approx(lr * WarmupCosine(2, 6, 0.1)(5))
    assert records[4]["lr_heads"] == pytest.approx(lr * WarmupCosine(2, 10, 0.1)(9))
    assert ckpt.latest(run).name == "000010"
    saved = json.loads((run / "train_config.json").read_text())
    assert saved["steps"] == 10 and saved["policy"]["variant"] == "pi0" and saved["policy"]["nfe"] == 10


# ---- several processes ---------------------------------------------------------------------


def _accelerate(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(REPO / "configs" / "accelerate" / "ddp_cpu.yaml"), "--main_process_port", str(29500 + os.getpid() % 500),
           "-m", "resvla.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)


def test_two_process_ddp_matches_one_process_with_the_combined_batch(dataset, tmp_path):
    """Global batch 8 as 2 × 4 under DDP (gloo, CPU) vs 8 on one process: same losses and weights.
    Regression with chunk 1 (no padding, no noise), so the two are equal up to float summation order.
    Some biases (a conv bias before GroupNorm, attention key biases) have an exactly zero true gradient;
    Adam blows their float-rounding noise up to full-size random steps, so the weight matrices are compared
    directly and the vectors through the policy's outputs."""
    common = [*TINY_POLICY, "policy.chunk_size=1", "policy.n_action_steps=1", "batch_size=8", "num_workers=0",
              "optim.warmup_steps=2", "log.every=1", "log.tensorboard=false", "eval.suite=none",
              "checkpoint_every=0"]
    one = tmp_path / "one"
    train(tc.build_config(None, common, variant="regression", dataset=str(dataset), out=str(one), steps=8),
          progress=False)
    proc = _accelerate("train", "--dataset", str(dataset), "--variant", "regression", "--steps", "8", "--out",
                       str(tmp_path / "two"), "--no-progress", *common)
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = json.loads((tmp_path / "two" / "checkpoints" / "last" / "training" / "state.json").read_text())
    assert state["world_size"] == 2 and len(state["rng"]) == 2
    np.testing.assert_allclose(_losses(tmp_path / "two"), _losses(one), rtol=1e-5)
    a, b = Policy.from_pretrained(one), Policy.from_pretrained(tmp_path / "two")
    items = ChunkDataset(dataset, chunk_size=1)
    batch = torch.utils.data.default_collate([items[i] for i in range(0, len(items), 9)])
    a.eval(), b.eval()
    for name, p in a.named_parameters():
        if p.ndim >= 2:  # weights; some vectors (see above) follow Adam-amplified noise
            torch.testing.assert_close(b.state_dict()[name], p.detach(), rtol=1e-4, atol=1e-5, msg=name)
    torch.testing.assert_close(b.sample(batch), a.sample(batch), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_sigkill_during_training_then_resume(dataset, tmp_path):
    """A real `resvla train` process killed with SIGKILL mid-run resumes to the same weights as a straight run."""

    common = ["--dataset", str(dataset), "--steps", "60", "--no-progress", *TINY_POLICY, "batch_size=8",
              "num_workers=0", "log.tensorboard=false", "eval.suite=none", "checkpoint_every=3", "log.every=1"]
    assert cli_main(["train", "--out", str(tmp_path / "a"), *common]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "resvla.cli", "train", "--out", str(tmp_path / "b"), *common],
                            env=env, cwd=REPO, stderr=subprocess.DEVNULL)
    while ckpt.latest(tmp_path / "b") is None or int(ckpt.latest(tmp_path / "b").name) < 20:
        time.sleep(0.05)
        assert proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert cli_main(["train", "--out", str(tmp_path / "b"), "--resume", "--no-progress"]) == 0
    a, b = Policy.from_pretrained(tmp_path / "a"), Policy.from_pretrained(tmp_path / "b")
    for k, v in a.state_dict().items():
        assert torch.equal(b.state_dict()[k], v)
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")


def test_a_run_killed_before_its_first_checkpoint_starts_again(dataset, tmp_path):
    run = tmp_path / "run"
    Trainer(config(dataset, run, steps=20), progress=False).fit(stop_at=4)  # no checkpoint yet
    assert len(read_jsonl(run / TRAIN_LOG)) == 4 and ckpt.latest(run) is None
    train(config(dataset, run, steps=2), progress=False)
    assert [r["step"] for r in read_jsonl(run / TRAIN_LOG)] == [1, 2]
    assert not (run / EVAL_LOG).exists()


def test_periodic_closed_loop_eval_writes_a_curve_and_does_not_shift_training(dataset, tmp_path):
    """Real Meta-World episodes (state-only policy, reach-v3) at steps 5 and 10; the weights equal a
    run without evaluation, bit for bit (evaluation runs with the training RNG saved and restored)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    common = ["image_keys=[]", "eval.episodes_per_task=1", "eval.workers=1", "eval.every=5"]
    with_eval = Trainer(config(dataset, tmp_path / "a", *common, "eval.suite=reach-v3", steps=10), progress=False)
    with_eval.fit()
    without = Trainer(config(dataset, tmp_path / "b", *common, "eval.suite=none", steps=10), progress=False)
    without.fit()
    curve = read_jsonl(tmp_path / "a" / EVAL_LOG)
    assert [r["step"] for r in curve] == [5, 10]
    assert all(r["episodes"] == 1 and 0.0 <= r["success"] <= 1.0 and "reach-v3" in r["per_task"] for r in curve)
    assert (tmp_path / "a" / "eval" / "000005" / "episodes.jsonl").is_file()
    for k, v in with_eval.policy.state_dict().items():
        assert torch.equal(v, without.policy.state_dict()[k]), k


@pytest.mark.slow
def test_frozen_backbone_trains_on_cached_features_and_resumes(dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("RESVLA_CACHE_DIR", str(tmp_path / "cache"))
    frozen = ["policy.backbone.name=frozen", "augment=false", "checkpoint_every=2"]
    with pytest.raises(ConfigError, match="exclude each other"):
        Trainer(config(dataset, tmp_path / "bad", *frozen, "augment=true"), progress=False)
    trainer = Trainer(config(dataset, tmp_path / "run", *frozen, steps=4), progress=False)
    item = trainer.dataset[0]
    assert CAM not in item and any(k.startswith("features.") for k in item)
    trainer.fit(stop_at=2)
    resumed = Trainer(config(dataset, tmp_path / "run", *frozen, steps=4), resume=True, progress=False)
    resumed.fit()
    # the checkpoint leaves the frozen encoders out, and still loads
    size = (tmp_path / "run" / "model.safetensors").stat().st_size
    assert size < 4e6, size  # EfficientNet-Lite0 alone is 4.65 M parameters
    assert Policy.from_pretrained(tmp_path / "run").config.backbone.name == "frozen"


# ---- hardening: one writer, validated loads, disk errors, no silent surprises ---------------------


def test_a_second_writer_into_a_run_directory_is_refused_and_names_the_holder(dataset, tmp_path):
    run = tmp_path / "run"
    first = Trainer(config(dataset, run, steps=10), progress=False)  # holds RUN_DIR/.resvla.lock
    with pytest.raises(UserError, match=rf"in use by another training run: pid {os.getpid()} on .* since "):
        Trainer(config(dataset, run, steps=10), progress=False)
    first.fit()  # the refused one touched nothing: no second writer, no duplicated lines
    assert [r["step"] for r in read_jsonl(run / TRAIN_LOG)] == list(range(1, 11))
    resumed = Trainer(config(dataset, run, steps=12), resume=True, progress=False)  # released at the end of fit
    with pytest.raises(UserError, match="in use by another training run"):
        Trainer(config(dataset, run, steps=12), resume=True, progress=False)
    resumed.fit()
    assert [r["step"] for r in read_jsonl(run / TRAIN_LOG)] == list(range(1, 13))


def test_a_run_that_fails_to_start_leaves_no_lock_and_no_empty_directory(tmp_path):
    with pytest.raises(UserError, match="no dataset"):
        Trainer(config(tmp_path / "missing", tmp_path / "run"), progress=False)
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def checkpointed(dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ckpt") / "run"
    Trainer(config(dataset, run, steps=20), progress=False).fit(stop_at=10)
    return run


def _copy_run(run: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(run, dst, symlinks=True)
    return dst


def _truncate(path: Path) -> None:
    path = path.resolve()
    os.truncate(path, path.stat().st_size // 2)


@pytest.mark.parametrize("file", ["model.safetensors", "training/optimizer.safetensors"])
def test_resume_from_a_truncated_file_is_reported_as_corrupt(dataset, checkpointed, tmp_path, file):
    run = _copy_run(checkpointed, tmp_path / "run")
    _truncate(ckpt.latest(run) / file)
    with pytest.raises(UserError, match=r"is corrupt \(header length|is corrupt \(truncated"):
        Trainer(config(dataset, run, steps=20), resume=True, progress=False)


def test_resume_from_mismatched_weights_or_optimizer_is_refused_before_loading(dataset, checkpointed, tmp_path):
    run = _copy_run(checkpointed, tmp_path / "run")
    found = ckpt.latest(run)
    weights = ckpt.load_tensors(found / "model.safetensors")
    name = next(k for k, v in weights.items() if v.ndim == 2)
    wrong = {**weights, name: torch.zeros(weights[name].shape[0] + 1, weights[name].shape[1])}
    ckpt.save_tensors(found / "model.safetensors", wrong)
    with pytest.raises(UserError, match=rf"does not match the run's policy config.*{name}"):
        Trainer(config(dataset, run, steps=20), resume=True, progress=False)
    ckpt.save_tensors(found / "model.safetensors", weights)
    opt = ckpt.load_tensors(found / ckpt.TRAINING / "optimizer.safetensors")
    key = next(k for k in opt if k.endswith("exp_avg"))
    ckpt.save_tensors(found / ckpt.TRAINING / "optimizer.safetensors", {**opt, key: torch.zeros(3, 3)})
    with pytest.raises(UserError, match=rf"does not match this run's optimizer: {key}"):
        Trainer(config(dataset, run, steps=20), resume=True, progress=False)


@pytest.mark.parametrize("text", ["[1, 2]", '{"step": "ten"}', "{not json"])
def test_resume_from_a_garbled_state_json_is_reported_as_corrupt(dataset, checkpointed, tmp_path, text, capsys):
    run = _copy_run(checkpointed, tmp_path / "run")
    (ckpt.latest(run) / ckpt.TRAINING / "state.json").write_text(text)
    assert cli_main(["train", "--out", str(run), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "is corrupt" in err and "Traceback" not in err


def test_resume_to_fewer_steps_than_done_is_refused_and_changes_nothing(dataset, checkpointed, tmp_path, capsys):
    run = _copy_run(checkpointed, tmp_path / "run")
    before = (run / "train_config.json").read_bytes()
    assert cli_main(["train", "--out", str(run), "--resume", "--no-progress", "steps=5"]) == 2
    assert "is at step 10, past steps=5" in capsys.readouterr().err
    assert (run / "train_config.json").read_bytes() == before


def test_a_feature_override_the_dataset_contradicts_is_refused(dataset, tmp_path):
    with pytest.raises(UserError, match=r"policy.action_dim=7, but the dataset .* gives 4"):
        Trainer(config(dataset, tmp_path / "run", "policy.action_dim=7"), progress=False)


def test_a_full_disk_while_saving_keeps_the_last_checkpoint(dataset, checkpointed, tmp_path, monkeypatch):
    import errno

    run = _copy_run(checkpointed, tmp_path / "run")
    trainer = Trainer(config(dataset, run, steps=20), resume=True, progress=False)

    def full(path, tensors):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ckpt, "save_tensors", full)
    with pytest.raises(UserError, match=r"No space left on device .*the last checkpoint .*000010 is intact"):
        trainer.fit()
    assert ckpt.latest(run).name == "000010" and not list((run / "checkpoints").glob(".tmp-*"))
    Policy.from_pretrained(run)  # still loads
    monkeypatch.undo()
    Trainer(config(dataset, run, steps=20), resume=True, progress=False)  # and the lock was released


def test_identical_runs_write_identical_checkpoint_bytes(dataset, tmp_path):
    for name in ("a", "b"):
        Trainer(config(dataset, tmp_path / name, "checkpoint_every=0", steps=4), progress=False).fit()
    for rel in ("model.safetensors", "training/optimizer.safetensors"):
        a, b = (ckpt.latest(tmp_path / n) / rel for n in ("a", "b"))
        assert a.read_bytes() == b.read_bytes(), rel


# ---- engines: DDP and FSDP on 2 CPU processes, accumulation, the sharded checkpoint ---------------

DRIVER = r'''
import json, os, sys
from resvla.train import config as tc
from resvla.train import engine
from resvla.train.trainer import Trainer
for job in json.loads(sys.argv[1]):
    cfg = tc.build_config(None, job["overrides"], variant=job["variant"], dataset=job["dataset"], out=job["out"],
                          steps=job["steps"])
    trainer = Trainer(cfg, resume=job["resume"], progress=False)
    trainer.fit(stop_at=job["stop_at"])  # stop_at: the rest of the run is lost, as in a kill
    with open(sys.argv[2] + "-" + os.environ.get("RANK", "0"), "a") as f:
        f.write(trainer.engine + "\n")
    del trainer
engine.close_process_group()
engine.end_launched_process(0)  # as `resvla train` ends a launched process (engine.py says why)
'''

ENGINE_COMMON = [*TINY_POLICY, "batch_size=8", "num_workers=0", "optim.warmup_steps=2", "log.every=1",
                 "log.tensorboard=false", "eval.suite=none", "checkpoint_every=4"]
EXACT = ["policy.chunk_size=1", "policy.n_action_steps=1"]  # regression on chunk 1: no noise, no padding


def _launch_jobs(config_name: str, jobs: list[dict], tmp_path: Path, timeout: int = 400) -> list[list[str]]:
    """Several runs, one after another, inside one 2-process accelerate launch (a launch costs ~10 s here)."""
    driver = tmp_path / "drive.py"
    driver.write_text(DRIVER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    jobs = [{"variant": "resvla", "resume": False, "stop_at": None, **j} for j in jobs]
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(REPO / "configs" / "accelerate" / config_name), "--main_process_port", str(29000 + os.getpid() % 900),
           str(driver), json.dumps(jobs), str(tmp_path / "engines")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return [(tmp_path / f"engines-{rank}").read_text().split() for rank in (0, 1)]  # the engine of each job


def _assert_same_policy(a: Policy, b: Policy, dataset: Path, exact: bool) -> None:
    if exact:
        for k, v in a.state_dict().items():
            assert torch.equal(b.state_dict()[k], v), k
        return
    # see test_two_process_ddp_matches_one_process_with_the_combined_batch for why vectors are not compared
    for name, p in a.named_parameters():
        if p.ndim >= 2:
            torch.testing.assert_close(b.state_dict()[name], p.detach(), rtol=1e-4, atol=1e-5, msg=name)
    items = ChunkDataset(dataset, chunk_size=a.config.chunk_size)
    batch = torch.utils.data.default_collate([items[i] for i in range(0, len(items), 9)])
    a.eval(), b.eval()
    torch.testing.assert_close(b.sample(batch), a.sample(batch), rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def one_process_reference(dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ref") / "one"
    train(tc.build_config(None, [*ENGINE_COMMON, *EXACT], variant="regression", dataset=str(dataset), out=str(run),
                          steps=8), progress=False)
    return run


@pytest.mark.parametrize("engine", ["ddp", "fsdp"])
def test_two_processes_equal_one_and_a_killed_run_resumes_to_the_same_bits(engine, dataset, one_process_reference,
                                                                           tmp_path):
    """On 2 CPU processes (gloo), per engine, in one launch:
    - regression, global batch 8 as 2 × 4, and as 2 × 2 micro-batches × 2 accumulation steps, equals one
      process with batch 8 (float tolerance: the summation order differs);
    - resvla (flow noise, augmentation): 8 straight steps == 6 steps (checkpoint at 4, steps 5-6 lost)
      + resume + 4 steps, bit for bit, weights and loss log (under FSDP through its sharded state)."""
    d = str(dataset)
    jobs = [
        {"variant": "regression", "overrides": [*ENGINE_COMMON, *EXACT], "dataset": d, "out": str(tmp_path / "reg"),
         "steps": 8},
        {"variant": "regression", "overrides": [*ENGINE_COMMON, *EXACT, "grad_accum=2"], "dataset": d,
         "out": str(tmp_path / "accum"), "steps": 8},
        {"overrides": [*ENGINE_COMMON, "augment=true"], "dataset": d, "out": str(tmp_path / "straight"), "steps": 8},
        {"overrides": [*ENGINE_COMMON, "augment=true"], "dataset": d, "out": str(tmp_path / "killed"), "steps": 8,
         "stop_at": 6},
        {"overrides": [*ENGINE_COMMON, "augment=true"], "dataset": d, "out": str(tmp_path / "killed"), "steps": 8,
         "resume": True},
    ]
    # both processes ran every job, under the engine
    assert _launch_jobs(f"{engine}_cpu.yaml", jobs, tmp_path) == [[engine] * len(jobs)] * 2
    one = Policy.from_pretrained(one_process_reference)
    for name in ("reg", "accum"):
        np.testing.assert_allclose(_losses(tmp_path / name), _losses(one_process_reference), rtol=1e-5)
        _assert_same_policy(one, Policy.from_pretrained(tmp_path / name), dataset, exact=False)
    assert _losses(tmp_path / "straight") == _losses(tmp_path / "killed")
    assert [r["step"] for r in read_jsonl(tmp_path / "killed" / TRAIN_LOG)] == list(range(1, 9))
    _assert_same_policy(Policy.from_pretrained(tmp_path / "straight"), Policy.from_pretrained(tmp_path / "killed"),
                        dataset, exact=True)
    state = json.loads((ckpt.latest(tmp_path / "killed") / ckpt.TRAINING / "state.json").read_text())
    assert state["engine"] == engine and state["world_size"] == 2
    engine_dir = ckpt.latest(tmp_path / "killed") / ckpt.TRAINING / ckpt.ENGINE
    assert engine_dir.is_dir() == (engine == "fsdp")
    if engine == "fsdp":  # each process wrote its own shard of the weights and of the optimizer
        assert len(list((engine_dir / "optimizer_0").glob("*.distcp"))) == 2
        # a sharded checkpoint resumes only under its engine and process count
        with pytest.raises(UserError, match="was written by fsdp on 2 processes; this run is single on 1"):
            Trainer(config(dataset, tmp_path / "killed", "augment=true", steps=10), resume=True, progress=False)


def test_gradient_accumulation_equals_the_whole_batch(dataset, tmp_path):
    runs = {}
    for accum in (1, 2, 4):
        run = tmp_path / f"a{accum}"
        train(tc.build_config(None, [*ENGINE_COMMON, *EXACT, f"grad_accum={accum}"], variant="regression",
                              dataset=str(dataset), out=str(run), steps=6), progress=False)
        runs[accum] = run
    for accum in (2, 4):
        np.testing.assert_allclose(_losses(runs[accum]), _losses(runs[1]), rtol=1e-5)
        _assert_same_policy(Policy.from_pretrained(runs[1]), Policy.from_pretrained(runs[accum]), dataset, exact=False)
    with pytest.raises(ConfigError, match="grad_accum=3"):
        tc.build_config(None, ["batch_size=8", "grad_accum=3"])


def test_engine_options_are_used_or_refused(dataset, tmp_path):
    with pytest.raises(ConfigError, match="gradient_checkpointing"):  # a policy.backbone.qwen key, not a train key
        config(dataset, tmp_path / "gc", "gradient_checkpointing=true")
    with pytest.raises(ConfigError, match=r"device.*'tpu'"):
        config(dataset, tmp_path / "d", "device=tpu")
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="device=cuda, but this torch sees no CUDA GPU"):
            Trainer(config(dataset, tmp_path / "cuda", "device=cuda"), progress=False)
    trainer = Trainer(config(dataset, tmp_path / "cpu", "device=cpu", steps=2), progress=False)
    assert trainer.accelerator.device.type == "cpu" and trainer.engine == "single"


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="this CPU has no bf16 instructions")
def test_bf16_on_a_bf16_cpu_trains_under_autocast(dataset, tmp_path):
    """precision=bf16 on CPU: accelerate's bf16 autocast, so the losses are close to fp32's but not equal."""
    a = Trainer(config(dataset, tmp_path / "a", "checkpoint_every=0", "device=cpu", steps=2), progress=False)
    a.fit()
    b = Trainer(config(dataset, tmp_path / "b", "checkpoint_every=0", "device=cpu", "precision=bf16", steps=2),
                progress=False)
    assert b.accelerator.mixed_precision == "bf16"
    b.fit()
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert np.all(np.isfinite(lb)) and not np.array_equal(la, lb)
    np.testing.assert_allclose(lb, la, rtol=0.05)


@pytest.mark.slow
def test_compile_trains_to_the_same_losses(dataset, tmp_path):
    """compile=true (inductor on CPU: needs a C compiler) compiles the expert and anchor in place."""
    a = Trainer(config(dataset, tmp_path / "a", "checkpoint_every=0", steps=3), progress=False)
    a.fit()
    b = Trainer(config(dataset, tmp_path / "b", "checkpoint_every=0", "compile=true", steps=3), progress=False)
    b.fit()
    np.testing.assert_allclose(_losses(tmp_path / "b"), _losses(tmp_path / "a"), rtol=1e-4)
    assert set(b.policy.state_dict()) == set(a.policy.state_dict())


# ---- the command line: overrides anywhere, every key listed, norm stats beside the checkpoint -----


def _printed_config(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert cli_main(["train", *argv, "--print-config"]) == 0
    return json.loads(capsys.readouterr().out)


def test_overrides_are_taken_anywhere_among_the_options(capsys):
    cfg = _printed_config(capsys, "--dataset", "D", "seed=3", "--steps", "20", "policy.hidden=64", "--batch-size",
                          "16", "optim.eps=1e-6", "policy.heads=2")
    assert (cfg["dataset"], cfg["seed"], cfg["steps"], cfg["batch_size"]) == ("D", 3, 20, 16)
    assert (cfg["policy"]["hidden"], cfg["policy"]["heads"], cfg["optim"]["eps"]) == (64, 2, 1e-6)
    # command-line order decides between repeated keys, whichever group they stand in
    assert _printed_config(capsys, "seed=1", "--steps", "5", "seed=2")["seed"] == 2
    assert _printed_config(capsys, "--steps", "5", "seed=1", "--out", "o", "seed=2", "seed=4")["seed"] == 4


def test_a_stray_argument_is_one_line_that_names_it(capsys):
    for argv, word in [(["--dataset", "D", "seed=0", "--stepz", "20", "policy.hidden=64"], "--stepz"),
                       (["--steps", "2", "seed=0", "--out", "o", "oops"], "oops")]:
        with pytest.raises(SystemExit) as e:
            cli_main(["train", *argv, "--print-config"])
        lines = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and lines[-1].startswith("resvla train: error:") and repr(word) in lines[-1]
    # a bare word in the first group (argparse's own positional) is refused the same way, as a UserError
    assert cli_main(["train", "--steps", "2", "oops", "--print-config"]) == 2
    assert "'oops' is neither an option of resvla train nor a KEY=VALUE override" in capsys.readouterr().err
    # a policy key without its section says which name it needs
    assert cli_main(["train", "hidden=64", "--print-config"]) == 2
    assert "the policy's settings are policy.hidden=" in capsys.readouterr().err


def _leaf_keys(obj, prefix: str = "") -> list[str]:
    import dataclasses
    out = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        out += _leaf_keys(value, f"{prefix}{f.name}.") if dataclasses.is_dataclass(value) else [prefix + f.name]
    return out


def test_list_keys_shows_every_key_with_type_default_and_meaning(capsys):
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    assert "resvla train --list-keys" in capsys.readouterr().out
    assert cli_main(["train", "--list-keys"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["KEY", "TYPE", "DEFAULT", "MEANING"]
    rows = {line.split()[0]: line for line in lines[1:]}
    keys = _leaf_keys(tc.TrainConfig())
    assert len(keys) > 70 and set(rows) == set(keys)  # every key, nothing else
    for info in tc.config_keys():
        assert info.type and info.default and info.meaning, info
    assert rows["optim.lr_heads"].split()[1:3] == ["float", "0.0003"]
    assert rows["policy.cutoff"].split()[1] == "fixed|energy|learned"
    assert rows["image_keys"].split()[1:5] == ["list[str]", "|", "null", "null"]
    # the values shown are those the other options resolve to
    assert cli_main(["train", "--variant", "pi0", "policy.hidden=64", "--list-keys"]) == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["policy.nfe"][2] == "10" and rows["policy.hidden"][2] == "64"


def test_norm_stats_json_beside_each_checkpoint_equals_the_policy_buffers(dataset, tmp_path):
    run = tmp_path / "run"
    modes = '{"observation.state":"mean_std","action":"quantile"}'
    train(config(dataset, run, f"policy.normalization={modes}", "checkpoint_every=2", "ema.enabled=true",
                 steps=4), progress=False)
    dirs = sorted(p for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert [p.name for p in dirs] == ["000002", "000004"]
    for d in dirs:
        stats = json.loads((d / ckpt.STATS_FILE).read_text())
        normalizer = Policy.from_pretrained(d).normalizer
        assert set(stats) == {"observation.state", "action"}
        assert set(stats["observation.state"]) == {"mean", "std"} and set(stats["action"]) == {"q01", "q99"}
        for feature, (lo, hi) in (("observation.state", ("mean", "std")), ("action", ("q01", "q99"))):
            buf_lo, buf_hi = normalizer._lo_hi(feature)
            assert torch.equal(torch.tensor(stats[feature][lo]), buf_lo)
            assert torch.equal(torch.tensor(stats[feature][hi]), buf_hi)
    # ... which are the dataset's own statistics
    data = ChunkDataset(dataset, chunk_size=4).stats
    np.testing.assert_allclose(stats["action"]["q01"], np.asarray(data["action"]["q01"]).reshape(-1), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"],
                               np.asarray(data["observation.state"]["std"]).reshape(-1), rtol=1e-6)


def test_print_config_shows_what_the_dataset_decides(capsys, dataset):
    # the dims and cameras come from the dataset at train time; --print-config once printed the defaults (4-D)
    wider = write_dataset(dataset.parent / "wider6", episodes=2, action_dim=6)
    cfg = _printed_config(capsys, "--dataset", str(wider))
    assert cfg["policy"]["action_dim"] == 6 and cfg["policy"]["image_keys"] != []
