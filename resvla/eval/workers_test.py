"""Episodes in worker processes: a killed evaluation resumes (its orphaned workers stop), any worker count
runs the same episodes, a worker's one-line error is the evaluation's, and policy_in="main" loads the policy
once, in the main process, the workers only stepping simulators."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from resvla import cli
from resvla.envs import episode_seed
from resvla.eval.controllers import policy_loads
from resvla.eval.evaluate import evaluate
from resvla.eval.evaluate_test import REPO, TIMING, episode_lines, outcomes, tiny_policy
from resvla.eval.options import EnvOptions, RunOptions
from resvla.eval.plan import EPISODES_FILE


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def test_killed_eval_resumes_without_duplicates_or_loss(tmp_path):
    out = tmp_path / "ev"
    argv = ["eval", "--policy", "expert", "--suite", "reach-v3,push-v3", "--episodes-per-task", "4",
            "--workers", "2", "--envs-per-worker", "1", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "resvla.cli", *argv], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    log = out / EPISODES_FILE
    deadline = time.time() + 120
    while time.time() < deadline and (not log.exists() or log.read_text().count("\n") < 2):
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.05)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)  # no chance to clean up
    proc.wait()
    proc.stderr.close()
    before = log.read_text().splitlines()
    assert 2 <= len(before) < 8
    # The orphaned workers notice their parent is gone and exit.
    deadline = time.time() + 30
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() and
                                         "Z" not in Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1][:3]
                                         for w in workers):
        time.sleep(0.2)
    assert not [w for w in workers if Path(f"/proc/{w}").exists() and
                "Z" not in Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1][:3]]
    with open(log, "a") as f:
        f.write('{"task": "push-v3", "episo')  # a line cut off mid-write
    argv[argv.index("--workers") + 1] = "1"  # resume in-process (any worker count resumes the same)
    assert cli.main(argv) == 0
    after = episode_lines(out)
    assert [json.dumps(r) for r in after[: len(before)]] == [json.dumps(json.loads(x)) for x in before]
    keys = [(r["task"], r["seed"]) for r in after]
    assert len(keys) == 8 and len(set(keys)) == 8
    assert set(keys) == {(t, episode_seed(t, "eval", i)) for t in ("reach-v3", "push-v3") for i in range(4)}
    assert json.loads((out / "summary.json").read_text())["overall"]["n"] == 8


@pytest.mark.slow
def test_same_command_gives_the_same_episodes(tmp_path):
    """Fixed worker shares and per-worker noise seeds: a rerun into a fresh directory repeats itself."""
    ckpt = tmp_path / "ckpt"
    tiny_policy().save_pretrained(ckpt)
    common = ["--policy", str(ckpt), "--suite", "reach-v3,push-v3", "--episodes-per-task", "3", "--workers", "2",
              "--envs-per-worker", "2", "--max-steps", "40", "--no-progress"]
    for name in ("a", "b"):
        assert cli.main(["eval", *common, "--out", str(tmp_path / name)]) == 0
    assert outcomes(tmp_path / "a") == outcomes(tmp_path / "b")


def test_any_worker_count_gives_the_same_episodes(tmp_path):
    """Flow noise is drawn per episode from its seed: 1 worker × 3 envs and 2 workers × 1 env (other
    slots, other neighbours in a batch, other processes) give identical records, timing aside."""
    ckpt = tmp_path / "ckpt"
    tiny_policy().save_pretrained(ckpt)
    common = ["eval", "--policy", str(ckpt), "--suite", "reach-v3,push-v3", "--episodes-per-task", "2",
              "--max-steps", "24", "--no-progress"]
    assert cli.main([*common, "--workers", "1", "--envs-per-worker", "3", "--out", str(tmp_path / "one")]) == 0
    assert cli.main([*common, "--workers", "2", "--envs-per-worker", "1", "--out", str(tmp_path / "two")]) == 0

    def records(name):
        rows = [{k: v for k, v in r.items() if k not in TIMING} for r in episode_lines(tmp_path / name)]
        return sorted(rows, key=lambda r: (r["task"], r["seed"]))

    one, two = records("one"), records("two")
    assert len(one) == 4 and one == two
    assert len({r["return"] for r in one}) > 1  # the episodes differ from each other: a real check


def _broken_checkpoints(tmp_path: Path) -> dict[str, Path]:
    good = tmp_path / "good"
    tiny_policy().save_pretrained(good)
    out = {}
    import shutil

    truncated = tmp_path / "truncated"
    shutil.copytree(good, truncated)
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    out["truncated"] = truncated
    mismatched = tmp_path / "mismatched"
    shutil.copytree(good, mismatched)
    cfg = json.loads((mismatched / "config.json").read_text())
    cfg["hidden"] = 64
    (mismatched / "config.json").write_text(json.dumps(cfg))
    out["mismatched"] = mismatched
    return out


@pytest.mark.parametrize("workers", ["1", "2"])
def test_truncated_or_mismatched_checkpoints_are_one_line_errors(tmp_path, capsys, workers):
    for kind, path in _broken_checkpoints(tmp_path).items():
        code = cli.main(["eval", "--policy", str(path), "--suite", "reach-v3", "--episodes-per-task", "2",
                         "--workers", workers, "--max-steps", "5", "--out", str(tmp_path / f"ev-{kind}"),
                         "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err, err
        assert ("is corrupt" if kind == "truncated" else "does not match its config") in err, err


# ---- policy_in="main": one policy copy, in the main process ------------------------------------------


def _state_policy():
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    cfg = make_config("resvla", "paper", action_dim=4, state_dim=39, image_keys=(), hidden=32, heads=2,
                      expert_depth=1, anchor_depth=1, backbone={"width": 32}, chunk_size=8, n_action_steps=4, nfe=2)
    torch.manual_seed(0)
    return Policy(cfg)


def _sorted_records(out: Path) -> list[dict]:
    rows = [{k: v for k, v in json.loads(line).items() if k not in TIMING}
            for line in (out / EPISODES_FILE).read_text().splitlines()]
    return sorted(rows, key=lambda r: (r["task"], r["seed"]))


def test_main_process_policy_is_loaded_once_and_runs_the_same_episodes(tmp_path):
    """2 env workers: policy_in=workers loads 2 copies, policy_in=main 1 (in the main process, none in the
    workers), an in-memory policy 0; the episodes are identical, timing aside."""
    ckpt = tmp_path / "ckpt"
    _state_policy().save_pretrained(ckpt)
    common = ["eval", "--policy", str(ckpt), "--suite", "reach-v3,push-v3", "--episodes-per-task", "2",
              "--max-steps", "24", "--workers", "2", "--envs-per-worker", "1", "--no-progress"]
    loads = {}
    for mode in ("workers", "main"):
        before = policy_loads()
        assert cli.main([*common, "--policy-in", mode, "--out", str(tmp_path / mode)]) == 0
        loads[mode] = policy_loads() - before
    assert loads == {"workers": 2, "main": 1}
    one_copy = _sorted_records(tmp_path / "main")
    assert len(one_copy) == 4 and one_copy == _sorted_records(tmp_path / "workers")
    assert len({r["return"] for r in one_copy}) > 1
    # a policy object (the training loop's) is served as it is: no copy at all
    policy = _state_policy().train()
    before = policy_loads()
    summary = evaluate(policy, "reach-v3,push-v3", 2, env=EnvOptions(max_episode_steps=24),
                       run=RunOptions(workers=2, envs_per_worker=1, progress=False, policy_in="main",
                                      out_dir=tmp_path / "mem"))
    assert policy_loads() == before and policy.training and summary["overall"]["n"] == 4
    assert [{k: v for k, v in r.items() if k != "policy"} for r in _sorted_records(tmp_path / "mem")] == \
        [{k: v for k, v in r.items() if k != "policy"} for r in one_copy]
