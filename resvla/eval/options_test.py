"""The options of an evaluation check themselves when built: one line each, before anything runs."""

import pytest

from resvla import cli
from resvla.errors import UserError
from resvla.eval.options import EnvOptions, RunOptions


@pytest.mark.parametrize("make, message", [
    (lambda: EnvOptions(seed_offset=-5), "seed offset must be ≥ 0"),
    (lambda: EnvOptions(max_episode_steps=0), "max episode steps must be ≥ 1, got 0"),
    (lambda: RunOptions(workers=0), "workers and envs per worker must be ≥ 1"),
    (lambda: RunOptions(envs_per_worker=0), "workers and envs per worker must be ≥ 1"),
    (lambda: RunOptions(policy_in="gpu"), "policy_in must be auto, main or workers, got 'gpu'"),
    (lambda: RunOptions(videos=1), "videos need an output directory"),
])
def test_bad_options_are_one_line_errors(make, message):
    with pytest.raises(UserError, match=message) as e:
        make()
    assert "\n" not in str(e.value)


def test_where_the_policy_runs():
    assert RunOptions(device="cuda:0").policy_home == "main" and RunOptions().policy_home == "workers"
    assert RunOptions(device="cuda", policy_in="workers").policy_home == "workers"
    assert RunOptions(out_dir="a/b").out.parts == ("a", "b") and RunOptions().out is None


def test_the_cli_refuses_a_negative_seed_offset_in_one_line(tmp_path, capsys):
    out = tmp_path / "ev"
    code = cli.main(["eval", "--policy", "expert", "--suite", "reach-v3", "--seed-offset", "-1", "--out", str(out),
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "seed offset must be ≥ 0" in err and not out.exists()
