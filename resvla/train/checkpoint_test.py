import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from resvla.errors import UserError
from resvla.train import checkpoint as ckpt

torch.set_num_threads(1)


def _toy_step(model, opt, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(16, 8, generator=g)
    loss = model(x).pow(2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def test_optimizer_state_round_trips_through_safetensors_and_json(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 3))
    opt = torch.optim.AdamW([{"params": model[0].parameters(), "lr": 1e-2},
                             {"params": model[2].parameters(), "lr": 3e-3, "weight_decay": 0.0}], betas=(0.9, 0.95))
    for s in range(3):
        _toy_step(model, opt, s)
    tensors, meta = ckpt.optimizer_to_files(opt.state_dict())
    ckpt.save_tensors(tmp_path / "opt.safetensors", tensors)
    ckpt.write_json(tmp_path / "opt.json", meta)

    clone = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 3))
    clone.load_state_dict(model.state_dict())
    opt2 = torch.optim.AdamW([{"params": clone[0].parameters(), "lr": 1.0},
                              {"params": clone[2].parameters(), "lr": 1.0}])
    opt2.load_state_dict(ckpt.optimizer_from_files(ckpt.load_tensors(tmp_path / "opt.safetensors"),
                                                   ckpt.read_json(tmp_path / "opt.json")))
    assert opt2.param_groups[0]["betas"] == (0.9, 0.95) and opt2.param_groups[1]["lr"] == 3e-3
    for s in range(3, 6):
        _toy_step(model, opt, s)
        _toy_step(clone, opt2, s)
    for a, b in zip(model.parameters(), clone.parameters()):
        assert torch.equal(a, b)


def test_rng_state_round_trips_through_json():
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    torch.randn(5)
    state = json.loads(json.dumps(ckpt.rng_state()))
    first = (random.random(), np.random.rand(), torch.randn(3))
    ckpt.set_rng_state(state)
    again = (random.random(), np.random.rand(), torch.randn(3))
    assert first[0] == again[0] and first[1] == again[1] and torch.equal(first[2], again[2])


def test_preserved_rng_leaves_the_streams_where_they_were():
    torch.manual_seed(0)
    expected = torch.randn(4)
    torch.manual_seed(0)
    with ckpt.preserved_rng():
        torch.randn(100), np.random.rand(7), random.random()
    assert torch.equal(torch.randn(4), expected)


def _write(root: Path, step: int, value: float) -> None:
    final = root / ckpt.CHECKPOINTS / ckpt.step_name(step)
    final.parent.mkdir(parents=True, exist_ok=True)
    with ckpt.atomic_directory(final) as tmp:
        ckpt.save_tensors(tmp / "model.safetensors", {"w": torch.full((4,), value)})
        (tmp / "config.json").write_text(json.dumps({"value": value}))
        (tmp / ckpt.TRAINING).mkdir()
        ckpt.write_json(tmp / ckpt.TRAINING / "state.json", {"step": step})
    ckpt.point(final.parent / ckpt.LAST, final.name)


def test_a_failed_save_leaves_the_previous_checkpoint(tmp_path):
    _write(tmp_path, 1, 1.0)
    final = tmp_path / ckpt.CHECKPOINTS / ckpt.step_name(2)
    with pytest.raises(RuntimeError), ckpt.atomic_directory(final) as tmp:
        ckpt.save_tensors(tmp / "model.safetensors", {"w": torch.zeros(4)})
        raise RuntimeError("disk full")
    assert not final.exists()
    assert not list((tmp_path / ckpt.CHECKPOINTS).glob(".tmp-*"))
    found = ckpt.latest(tmp_path)
    assert found.name == ckpt.step_name(1)
    assert ckpt.load_tensors(found / "model.safetensors")["w"][0].item() == 1.0


def test_policy_dir_resolves_from_run_dir_last_and_step(tmp_path):
    for s in (5, 10):
        _write(tmp_path, s, float(s))
    ckpt.link_run_dir(tmp_path)
    step10 = (tmp_path / ckpt.CHECKPOINTS / ckpt.step_name(10)).resolve()
    for path in (tmp_path, tmp_path / ckpt.CHECKPOINTS, tmp_path / ckpt.CHECKPOINTS / ckpt.LAST, step10):
        assert ckpt.resolve_policy_dir(path) == step10
    # RUN_DIR itself holds the policy files (symlinks through `last`)
    assert json.loads((tmp_path / "config.json").read_text()) == {"value": 10.0}
    with pytest.raises(UserError, match="no policy checkpoint"):
        ckpt.resolve_policy_dir(tmp_path / "nowhere")


def test_prune_keeps_the_newest(tmp_path):
    for s in (1, 2, 3, 4):
        _write(tmp_path, s, float(s))
    ckpt.prune(tmp_path, keep=2)
    names = sorted(p.name for p in (tmp_path / ckpt.CHECKPOINTS).iterdir())
    assert names == [ckpt.step_name(3), ckpt.step_name(4), ckpt.LAST]


WRITER = textwrap.dedent("""
    import json, sys, torch
    from pathlib import Path
    from resvla.train import checkpoint as ckpt
    root = Path(sys.argv[1])
    big = torch.zeros(2_000_000)  # 8 MB per file: a save takes long enough to be hit mid-way
    step = int(sys.argv[2])
    while True:
        step += 1
        final = root / ckpt.CHECKPOINTS / ckpt.step_name(step)
        final.parent.mkdir(parents=True, exist_ok=True)
        with ckpt.atomic_directory(final) as tmp:
            ckpt.save_tensors(tmp / "model.safetensors", {"w": big.fill_(step)})
            (tmp / "config.json").write_text(json.dumps({"step": step}))
            (tmp / ckpt.TRAINING).mkdir()
            ckpt.save_tensors(tmp / ckpt.TRAINING / "optimizer.safetensors", {"m": big.fill_(-step)})
            ckpt.write_json(tmp / ckpt.TRAINING / "state.json", {"step": step})
        ckpt.point(final.parent / ckpt.LAST, final.name)
        print(step, flush=True)
""")


def test_sigkill_at_any_moment_leaves_a_loadable_checkpoint(tmp_path):
    """A real writer process is killed with SIGKILL at random moments, over and over."""
    rng = random.Random(0)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    step, hit_mid_save = 0, 0
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), str(step)], stdout=subprocess.PIPE,
                                text=True, env=env)
        assert proc.stdout.readline().strip()  # at least one checkpoint is complete
        time.sleep(rng.uniform(0.0, 0.2))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        hit_mid_save += any((tmp_path / ckpt.CHECKPOINTS).glob(".tmp-*"))
        found = ckpt.latest(tmp_path)
        step = int(found.name)
        assert json.loads((found / "config.json").read_text()) == {"step": step}
        assert torch.all(ckpt.load_tensors(found / "model.safetensors")["w"] == step)
        assert torch.all(ckpt.load_tensors(found / ckpt.TRAINING / "optimizer.safetensors")["m"] == -step)
        assert ckpt.read_json(found / ckpt.TRAINING / "state.json") == {"step": step}
        assert (tmp_path / ckpt.CHECKPOINTS / ckpt.LAST).resolve() == found
        ckpt.prune(tmp_path, keep=1)
    assert hit_mid_save >= 1, "no kill landed inside a save; the test did not test anything"


def test_policy_files_from_a_state_dict_are_the_bytes_save_pretrained_writes(tmp_path):
    from resvla.config import to_dict
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    torch.manual_seed(0)
    policy = Policy(make_config("resvla", "paper", hidden=32, heads=2, expert_depth=1, anchor_depth=1,
                                backbone={"width": 32}, image_keys=(), state_dim=4, action_dim=3))
    policy.save_pretrained(tmp_path / "a")
    ckpt.save_policy_files(tmp_path / "b", to_dict(policy.config), policy.state_dict())
    for name in ("config.json", "model.safetensors"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_a_staged_checkpoint_is_invisible_until_committed(tmp_path):
    final = tmp_path / "checkpoints" / "000004"
    tmp = ckpt.begin_staging(final)
    (tmp / "f").write_text("x")
    assert not final.exists() and ckpt.staging_path(final) == tmp
    ckpt.commit_staging(tmp, final)
    assert (final / "f").read_text() == "x" and not tmp.exists()


def test_norm_stats_are_lerobot_shaped_and_skip_identity_and_absent_features():
    sd = {"normalizer.action__lo": torch.tensor([0.5, -1.0]), "normalizer.action__hi": torch.tensor([2.0, 3.0]),
          "normalizer.observation_state__lo": torch.tensor([1.0]), "normalizer.observation_state__hi": torch.tensor([4.0])}
    got = ckpt.norm_stats({"action": "quantile", "observation.state": "mean_std", "x": "mean_std"}, sd)
    assert got == {"action": {"q01": [0.5, -1.0], "q99": [2.0, 3.0]}, "observation.state": {"mean": [1.0], "std": [4.0]}}
    assert ckpt.norm_stats({"action": "identity"}, sd) == {}
