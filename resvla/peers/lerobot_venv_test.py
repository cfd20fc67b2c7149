"""A real LeRobot 0.6.1 policy, end to end: trained a few steps by `lerobot-train` on a tiny Meta-World
dataset that our writer made (`resvla collect`), served by the adapter from the LeRobot venv (a subprocess),
evaluated by `resvla eval --policy ws://…`; and the adapter's chunk checked against LeRobot's own
`select_action` queue. Then the state-only path the peer tables use: `split_state.py` on a 39-d dataset,
`lerobot_fit.py` (LeRobot's policies in our batch loop, checked against LeRobotDataset at its start), served
and evaluated the same way; and `lerobot_fit.py` on an ALOHA dataset with a camera (its pixels checked too).
Runs only with -m slow and a LeRobot venv made by scripts/setup-lerobot.sh: its
interpreter $RESVLA_LEROBOT_PYTHON, else .venv-lerobot/bin/python (as resvla/data/lerobot_check_test.py)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from resvla.cli import main
from resvla.common.jsonl import read_jsonl

ROOT = Path(__file__).resolve().parents[2]
PYTHON = os.environ.get("RESVLA_LEROBOT_PYTHON") or str(ROOT / ".venv-lerobot" / "bin" / "python")
TRAIN = Path(PYTHON).parent / "lerobot-train"  # the venv's console script

pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(3600),  # lerobot-train's start (imports, dataset) takes minutes on a loaded CPU
    pytest.mark.skipif(not TRAIN.is_file(), reason=f"no LeRobot 0.6.1 venv at {Path(PYTHON).parent.parent} "
                       "(scripts/setup-lerobot.sh DIR, then RESVLA_LEROBOT_PYTHON=DIR/bin/python)"),
]

# Tiny models: seconds a step on a CPU. No pretrained backbone (nothing is downloaded). Diffusion's backbone
# with GroupNorm (use_group_norm, off by default in 0.6.1): its BatchNorm cannot build on 32 px images, whose
# 1×1 ResNet feature map LeRobot's one-image dry run (get_output_shape) normalises over a single value.
POLICIES = {
    "act": ["--policy.type=act", "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.dim_model=32",
            "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1", "--policy.latent_dim=8"],
    "diffusion": ["--policy.type=diffusion", "--policy.horizon=16", "--policy.n_action_steps=8",
                  "--policy.down_dims=[32,64]", "--policy.crop_shape=null", "--policy.use_group_norm=true",
                  "--policy.num_train_timesteps=10", "--policy.spatial_softmax_num_keypoints=8",
                  "--policy.diffusion_step_embed_dim=16"],
}

# Run in the LeRobot venv: the adapter's chunk against n_action_steps calls of LeRobot's select_action, each
# post-processed, as lerobot-eval's rollout makes them (same observation, same noise seed).
SAME_AS_SELECT_ACTION = r"""
import json, sys
import numpy as np, torch
from resvla.peers.lerobot_server import STATE, load
chunks, meta = load(sys.argv[1], "cpu", repeat_obs=True)
rng = np.random.default_rng(0)
row = {k: rng.integers(0, 256, (h, w, c), dtype=np.uint8) for k, (c, h, w) in chunks.images.items()}
row.update({STATE: rng.standard_normal(chunks.state_dim).astype(np.float32), "task": "reach"})
got = chunks([row], torch.Generator().manual_seed(1))[0]
g = torch.Generator().manual_seed(1)
torch.manual_seed(int(torch.randint(0, 2**63 - 1, (1,), generator=g)))
policy = chunks.policy
policy.reset()
want = []
with torch.inference_mode():
    for _ in range(chunks.n_steps):
        want.append(chunks.postprocessor(policy.select_action(chunks.preprocessor(chunks.batch([row]))))[0])
want = torch.stack(want).numpy()
assert got.shape == want.shape, (got.shape, want.shape)
assert np.allclose(got, want, atol=1e-5), np.abs(got - want).max()
print(json.dumps(meta))
"""


def _venv_env() -> dict:
    # Offline: a dataset LeRobot cannot read locally must fail here, not send it to the hub for another copy.
    return {**os.environ, "PYTHONPATH": str(ROOT), "CUDA_VISIBLE_DEVICES": "", "HF_HUB_OFFLINE": "1"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "reach"
    assert main(["collect", "--suite", "reach-v3", "--episodes-per-task", "2", "--image-size", "32", "--workers", "1",
                 "--out", str(out), "--no-progress"]) == 0
    return out


def _train(kind: str, dataset: Path, out: Path) -> Path:
    cmd = [str(TRAIN), f"--dataset.repo_id=resvla/{dataset.name}",
           f"--dataset.root={dataset}", *POLICIES[kind], "--policy.device=cpu", "--policy.push_to_hub=false",
           "--policy.pretrained_backbone_weights=null", "--steps=2", "--batch_size=2", "--save_freq=2",
           "--log_freq=1", "--num_workers=0", f"--output_dir={out}", "--wandb.enable=false"]
    done = subprocess.run(cmd, env=_venv_env(), capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    return ckpt


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _serving(ckpt: Path, cwd: Path, *extra: str):
    """The adapter from the LeRobot venv on a free port; yields the port once /healthz answers."""
    port = _free_port()
    cmd = [PYTHON, "-m", "resvla.peers.lerobot_server", "--policy", str(ckpt), "--port", str(port), "--device", "cpu",
           *extra]
    server = subprocess.Popen(cmd, env=_venv_env(), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 900  # importing LeRobot and torch: seconds idle, minutes on a loaded CPU
        while True:  # /healthz answers once the policy is loaded and the port open
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2).read()
                break
            except OSError:
                assert server.poll() is None, server.stdout.read()
                assert time.monotonic() < deadline, "the adapter did not start within 900 s"
                time.sleep(1)
        yield port
    finally:
        server.terminate()
        server.wait(30)


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_a_lerobot_policy_evaluated_through_the_adapter(kind, dataset, tmp_path):
    ckpt = _train(kind, dataset, tmp_path / "train")
    check = subprocess.run([PYTHON, "-c", SAME_AS_SELECT_ACTION, str(ckpt)], env=_venv_env(), capture_output=True,
                           text=True, timeout=600)
    assert check.returncode == 0, check.stderr[-3000:]
    meta = json.loads(check.stdout.strip().splitlines()[-1])
    assert meta["variant"] == f"lerobot-{kind}" and meta["chunk_size"] == (10 if kind == "act" else 8)

    out = tmp_path / "eval"
    with _serving(ckpt, tmp_path, *(["--repeat-obs"] if kind == "diffusion" else [])) as port:  # diffusion: n_obs_steps 2
        assert main(["eval", "--policy", f"ws://127.0.0.1:{port}", "--suite", "reach-v3", "--episodes-per-task", "2",
                     "--workers", "1", "--max-steps", "30", "--out", str(out), "--no-progress"]) == 0
    records = read_jsonl(out / "episodes.jsonl")
    assert len(records) == 2 and {r["policy"] for r in records} == {meta["policy_id"]}
    assert all(r["policy_calls"] >= 1 for r in records), records


FIT = {"act": ["chunk_size=8", "n_action_steps=4", "dim_model=32", "n_heads=2", "dim_feedforward=64",
               "n_encoder_layers=1", "n_vae_encoder_layers=1", "latent_dim=8"],
       "diffusion": ["horizon=8", "n_action_steps=4", "n_obs_steps=1", "down_dims=[16,32]", "num_train_timesteps=10",
                     "diffusion_step_embed_dim=16"]}


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_state_only_peer_split_fitted_served_and_evaluated(kind, tmp_path):
    import pyarrow.parquet as pq

    src = tmp_path / "state"
    assert main(["collect", "--suite", "reach-v3", "--episodes-per-task", "2", "--no-images", "--full-state",
                 "--workers", "1", "--out", str(src), "--no-progress"]) == 0
    split = tmp_path / "split"
    done = subprocess.run([PYTHON, "-m", "resvla.peers.split_state", str(src), str(split), "--robot-dims", "4"],
                          env=_venv_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    a = pq.read_table(sorted((src / "data").rglob("*.parquet"))).to_pydict()
    b = pq.read_table(sorted((split / "data").rglob("*.parquet"))).to_pydict()
    assert [r[:4] for r in a["observation.state"]] == b["observation.state"]  # the same frames, cut after the hand
    assert [r[4:] for r in a["observation.state"]] == b["observation.environment_state"]
    assert a["action"] == b["action"] and a["episode_index"] == b["episode_index"]

    fit = tmp_path / "fit"
    done = subprocess.run([PYTHON, "-m", "resvla.peers.lerobot_fit", kind, *FIT[kind], "--dataset", str(split),
                           "--out", str(fit), "--steps", "3", "--batch-size", "4", "--lr", "1e-3", "--warmup", "1"],
                          env=_venv_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "batch check against LeRobotDataset passed" in done.stdout
    assert json.loads((fit / "fit.json").read_text())["steps"] == 3
    out = tmp_path / "eval"
    with _serving(fit / "pretrained_model", tmp_path) as port:
        assert main(["eval", "--policy", f"ws://127.0.0.1:{port}", "--suite", "reach-v3", "--episodes-per-task", "2",
                     "--workers", "1", "--max-steps", "20", "--out", str(out), "--no-progress"]) == 0
    records = read_jsonl(out / "episodes.jsonl")
    assert len(records) == 2 and all(r["policy_calls"] >= 5 for r in records), records  # 20 steps, chunks of 4


def test_act_fitted_on_camera_images(tmp_path):
    """lerobot_fit on a dataset with a camera: its images decoded once, checked bit for bit against LeRobotDataset."""
    src = tmp_path / "aloha"
    assert main(["collect", "--suite", "aloha-transfer-cube", "--episodes-per-task", "2", "--workers", "1",
                 "--camera", "top", "--image-size", "32", "--out", str(src), "--no-progress"]) == 0
    fit = tmp_path / "fit"
    done = subprocess.run([PYTHON, "-m", "resvla.peers.lerobot_fit", "act", *FIT["act"],
                           "pretrained_backbone_weights=null", "--dataset", str(src), "--out", str(fit),
                           "--steps", "2", "--batch-size", "2"],
                          env=_venv_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    checked = next(line for line in done.stdout.splitlines() if "batch check against LeRobotDataset passed" in line)
    assert "observation.images.top" in checked, checked
    assert (fit / "pretrained_model" / "model.safetensors").is_file()
    assert math.isfinite(json.loads((fit / "fit.json").read_text())["final_loss"])

    refused = subprocess.run([PYTHON, "-m", "resvla.peers.lerobot_fit", "act", *FIT["act"],
                              "pretrained_backbone_weights=ResNet18_Weights.IMAGENET1K_V1", "--dataset", str(src),
                              "--out", str(tmp_path / "refused"), "--steps", "1"],
                             env={**_venv_env(), "TORCH_HOME": str(tmp_path / "torch")}, capture_output=True,
                             text=True, timeout=900)
    assert refused.returncode == 2 and "pretrained_backbone_weights=null" in refused.stderr, refused.stderr[-3000:]
    assert "Traceback" not in refused.stderr and not (tmp_path / "refused").exists()
