"""Closed-loop evaluation on the real simulator (Meta-World), small: `resvla eval` and `evaluate()` end to end.
The helpers here (a tiny policy, the records of an output directory) serve the other eval tests too."""

import json
import subprocess
import sys
import time
from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch

from resvla import cli
from resvla.envs import episode_seed
from resvla.eval.evaluate import evaluate
from resvla.eval.options import EnvOptions, RunOptions
from resvla.eval.plan import EPISODES_FILE

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]


def episode_lines(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / EPISODES_FILE).read_text().splitlines()]


def tiny_policy():
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    cfg = make_config("resvla", image_keys=("observation.images.corner2",), image_size=(32, 32),
                      backbone={"name": "tiny", "width": 32, "tiny": {"conv_channels": [8, 16]}},
                      hidden=32, heads=2, expert_depth=1, anchor_depth=1, anchor_queries=2, chunk_size=8,
                      n_action_steps=4, nfe=2)
    torch.manual_seed(0)
    return Policy(cfg)


def outcomes(out: Path) -> list[tuple]:
    return sorted((r["task"], r["seed"], r["success"], r["steps"], r["return"], r["policy"], r["nfe"])
                  for r in episode_lines(out))


TIMING = ("wall_s", "policy_s", "policy_s_amortized")


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("resvla eval: error:") and "Traceback" not in err, err
    return err


def test_expert_succeeds_on_reach_through_cli(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["eval", "--policy", "expert", "--suite", "reach-v3", "--episodes-per-task", "3",
            "--workers", "1", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    row = summary["per_task"]["reach-v3"]
    assert row["n"] == 3 and row["rate"] == 1.0 and row["ci_high"] == 1.0 and 0.0 < row["ci_low"] < 1.0
    assert summary["policy"] == "expert" and summary["nfe"] is None
    recs = episode_lines(out)
    assert sorted((r["episode"], r["seed"]) for r in recs) == [(i, episode_seed("reach-v3", "eval", i))
                                                                for i in range(3)]
    assert all(r["success"] and 1 <= r["steps"] < 250 for r in recs)
    assert "| reach-v3 | 1.00 |" in capsys.readouterr().out
    assert "| reach-v3 | 1.00 |" in (out / "summary.md").read_text()
    # A second run finds everything done: nothing is re-run or duplicated.
    assert cli.main(argv) == 0
    assert episode_lines(out) == recs


def test_eval_seeds_are_disjoint_from_training_seeds(tmp_path):
    tasks = ["reach-v3", "push-v3"]
    s = evaluate("expert", tasks, 2, env=EnvOptions(seed_offset=5), run=RunOptions(workers=1, out_dir=tmp_path, progress=False))
    seeds = {r["seed"] for r in episode_lines(tmp_path)}
    assert len(seeds) == 4 and s["seed_offset"] == 5
    train = {episode_seed(t, "train", i) for t in tasks for i in range(20000)}
    assert not seeds & train
    assert seeds == {episode_seed(t, "eval", 5 + i) for t in tasks for i in range(2)}


@pytest.mark.parametrize("name", ["mt11", "reach-v9", "reach-v3,nope"])
def test_bad_suite_is_a_clear_error(tmp_path, capsys, name):
    code = cli.main(["eval", "--policy", "expert", "--suite", name, "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "error" in err and "Traceback" not in err


def test_bad_policy_path_is_a_clear_error(tmp_path, capsys):
    code = cli.main(["eval", "--policy", str(tmp_path / "nothing"), "--suite", "reach-v3", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "no such directory" in err and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    code = cli.main(["eval", "--policy", str(tmp_path / "empty"), "--suite", "reach-v3", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "no policy checkpoint" in err and "Traceback" not in err


def test_tiny_policy_checkpoint_end_to_end_with_workers_and_videos(tmp_path):
    ckpt = tmp_path / "ckpt"
    tiny_policy().save_pretrained(ckpt)
    out = tmp_path / "ev"
    argv = ["eval", "--policy", str(ckpt), "--suite", "reach-v3", "--episodes-per-task", "2", "--nfe", "1",
            "--workers", "2", "--envs-per-worker", "1", "--videos", "1", "--max-steps", "30", "--out", str(out),
            "--no-progress"]
    assert cli.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("policy", "nfe", "success_rate", "overall", "per_task", "policy_ms_per_call",
                "policy_ms_per_chunk", "episodes_per_task", "tasks"):
        assert key in s
    assert s["nfe"] == 1 and s["policy"].startswith("ckpt@") and s["camera"] == "corner2"
    assert s["per_task"]["reach-v3"]["n"] == 2 and s["policy_ms_per_call"] > 0
    recs = episode_lines(out)
    # Paired with every other policy: the expert's seeds.
    assert sorted(r["seed"] for r in recs) == [episode_seed("reach-v3", "eval", i) for i in range(2)]
    # An untrained policy runs to the step limit, re-planning every n_action_steps (4) steps.
    assert all(r["steps"] == 30 and r["policy_calls"] == 8 and not r["success"] for r in recs)
    video = out / "videos" / "reach-v3_ep000.mp4"
    frames = imageio.mimread(video)
    ep0 = next(r for r in recs if r["episode"] == 0)
    assert len(frames) == ep0["steps"] + 1 and frames[0].shape == (32, 32, 3)
    assert not (out / "videos" / "reach-v3_ep001.mp4").exists()
    # Another policy into the same directory would mix two evaluations: refused.
    code = cli.main(["eval", "--policy", "expert", "--suite", "reach-v3", "--out", str(out), "--no-progress"])
    assert code == 2


def test_in_memory_policy_api_keeps_training_mode():
    policy = tiny_policy().train()
    s = evaluate(policy, "reach-v3", 2, env=EnvOptions(max_episode_steps=20),
                 run=RunOptions(workers=1, progress=False, envs_per_worker=2))
    assert policy.training
    assert s["per_task"]["reach-v3"]["n"] == 2 and s["policy"].startswith("in-memory@")
    assert s["overall"]["n"] == 2 and s["overall"]["mean_steps"] == 20 and s["max_steps"] == 20


def test_served_policy_gives_the_same_episodes_as_its_checkpoint(tmp_path):
    from resvla.common.digest import short_digest
    from resvla.policy.policy import Policy
    from resvla.serve.server import PolicyServer, ServerThread

    ckpt = tmp_path / "ckpt"
    tiny_policy().save_pretrained(ckpt)
    common = ["--suite", "reach-v3", "--episodes-per-task", "2", "--workers", "1", "--envs-per-worker", "2",
              "--max-steps", "24", "--no-progress"]
    assert cli.main(["eval", "--policy", str(ckpt), "--out", str(tmp_path / "local"), *common]) == 0
    policy_id = f"ckpt@{short_digest(ckpt / 'model.safetensors')}"
    server = PolicyServer(Policy.from_pretrained(ckpt), token="s3cret", policy_id=policy_id)
    with ServerThread(server) as s:
        argv = ["eval", "--server", s.url, "--token", "s3cret", "--out", str(tmp_path / "remote"), *common]
        assert cli.main(argv) == 0
    assert outcomes(tmp_path / "remote") == outcomes(tmp_path / "local")


def test_policy_xor_server(capsys):
    assert cli.main(["eval", "--policy", "expert", "--server", "ws://localhost:8000", "--no-progress"]) == 2
    assert cli.main(["eval", "--no-progress"]) == 2
    assert capsys.readouterr().err.count("either --policy") == 2


@pytest.mark.slow
def test_expert_mt10(tmp_path):
    s = evaluate("expert", "mt10", 5, run=RunOptions(out_dir=tmp_path, progress=False))
    assert s["success_rate"] > 0.9


def test_a_second_eval_into_the_same_out_is_refused_while_the_first_runs(tmp_path, capsys):
    from resvla.common.lock import read_holder

    out = tmp_path / "ev"
    argv = ["eval", "--policy", "expert", "--suite", "reach-v3", "--episodes-per-task", "3", "--workers", "1",
            "--out", str(out), "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "resvla.cli", *argv], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and read_holder(out).get("pid") != proc.pid and proc.poll() is None:
            time.sleep(0.02)
        assert read_holder(out).get("pid") == proc.pid, "the first eval never took the lock"
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert f"in use by another evaluation: pid {proc.pid}" in err and "Traceback" not in err
        assert proc.wait(timeout=180) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert len(episode_lines(out)) == 3  # not 6: the second one wrote nothing
    assert cli.main(argv) == 0 and len(episode_lines(out)) == 3  # once free, a rerun resumes (nothing left to do)


def test_a_refused_evaluation_creates_no_output_folder(tmp_path, capsys):
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    Policy(make_config("regression", image_keys=("observation.images.wrist",))).save_pretrained(tmp_path / "c")
    out = tmp_path / "deep" / "ev"
    code = cli.main(["eval", "--policy", str(tmp_path / "c"), "--suite", "reach-v3", "--out", str(out),
                     "--no-progress"])
    assert code == 2 and "camera 'wrist'" in one_error_line(capsys)
    assert not (tmp_path / "deep").exists()
