"""The robustness study's bookkeeping, with a stand-in for `evaluate` (no policy, no simulator)."""

import argparse
import json

import pytest

from resvla.errors import UserError
from resvla.eval.metrics import rate_summary
from resvla.eval.options import EnvOptions, RunOptions
from resvla.studies import robustness as rb

TASKS = ["reach-v3", "push-v3"]


def fake_evaluate(calls, rates):
    """An `evaluate` whose success rate depends on (policy, perturb spec) only."""
    def evaluate(policy, suite, episodes, *, nfe=None, env, run):
        calls.append({"policy": policy, "perturb": env.perturb, "out": run.out_dir,
                      "instructions": env.perturb_instructions, "env": env, "run": run})
        k = round(rates[(policy, env.perturb or "")] * episodes)
        per_task = {t: {**rate_summary(k, episodes), "mean_steps": 10.0} for t in TASKS}
        return {"policy": f"{policy}@x", "overall": rate_summary(k * len(TASKS), episodes * len(TASKS)),
                "success_rate": k / episodes, "per_task": per_task, "policy_path": policy}
    return evaluate


def test_conditions():
    from resvla.envs.perturb import AXES, STUDY_AXES

    assert rb.conditions("camera=2,light") == [("none", ""), ("light=3", "light=3"), ("camera=2", "camera=2")]
    everything = rb.conditions(None)  # the seven at LIBERO-Plus's scale, not the mild variants
    assert [c for c, _ in everything] == ["none"] + [f"{a}={AXES[a].default}" for a in STUDY_AXES]
    assert len(STUDY_AXES) == 7 and "camera_mild" in AXES
    assert [c for c, _ in rb.conditions("camera", [1, 3])] == ["none", "camera=1", "camera=3"]
    with pytest.raises(UserError, match="out of range"):
        rb.conditions("camera", [7])
    with pytest.raises(UserError, match="unknown perturbation axis"):
        rb.conditions("colour")
    with pytest.raises(UserError, match="no perturbed condition"):
        rb.conditions("camera=0")


def test_study_runs_baseline_and_axes_on_the_same_seeds_and_writes_table_json_plot(tmp_path):
    calls = []
    rates = {("runs/resvla", ""): 0.9, ("runs/resvla", "camera=3"): 0.5, ("runs/resvla", "light=3"): 0.8,
             ("runs/pi0", ""): 0.7, ("runs/pi0", "camera=3"): 0.2, ("runs/pi0", "light=3"): 0.7}
    conds = rb.conditions("camera,light")
    results = rb.run_study(["runs/resvla", "runs/pi0"], "reach-v3,push-v3", 10, conds, tmp_path,
                           evaluate=fake_evaluate(calls, rates), reads_images=lambda p: True,
                           env=EnvOptions(seed_offset=3), run=RunOptions(workers=1))
    assert [(c["policy"], c["perturb"]) for c in calls] == [
        ("runs/resvla", None), ("runs/resvla", "light=3"), ("runs/resvla", "camera=3"),
        ("runs/pi0", None), ("runs/pi0", "light=3"), ("runs/pi0", "camera=3")]
    assert all(c["env"].seed_offset == 3 and c["run"].workers == 1 for c in calls)  # one seed set for all
    assert len({str(c["out"]) for c in calls}) == 6
    r = results["results"]["resvla"]["camera=3"]
    assert r["drop"]["delta"] == pytest.approx(-0.4) and r["drop"]["ci_low"] < -0.4 < r["drop"]["ci_high"]
    assert r["per_task_delta"]["push-v3"] == pytest.approx(-0.4)
    saved = json.loads((tmp_path / rb.RESULTS_FILE).read_text())
    assert saved["results"]["pi0"]["camera=3"]["overall"]["rate"] == pytest.approx(0.2)
    table = (tmp_path / rb.TABLE_FILE).read_text()
    assert "| **unperturbed** | 0.900 [" in table and "| camera=3 | 0.500 [" in table and "-40.0 [" in table
    assert "resvla success" in table and "pi0 success" in table and "## pi0: per task" in table
    assert "| push-v3 | 0.70 | 0.70 (+0) | 0.20 (-50) |" in table
    assert (tmp_path / rb.PLOT_FILE).stat().st_size > 1000


def test_instructions_go_to_the_language_condition_only(tmp_path):
    calls = []
    rates = {("runs/x", ""): 1.0, ("runs/x", "language=2"): 1.0, ("runs/x", "camera=3"): 1.0}
    rb.run_study(["runs/x"], "reach-v3", 2, rb.conditions("language,camera"), tmp_path,
                 instructions="mine.json", evaluate=fake_evaluate(calls, rates), reads_images=lambda p: True)
    assert {c["perturb"]: c["instructions"] for c in calls} == {None: None, "language=2": "mine.json",
                                                               "camera=3": None}


def test_image_only_axes_are_na_for_a_policy_that_reads_no_image(tmp_path):
    calls = []
    rates = {("runs/img", s): r for s, r in (("", 0.9), ("camera=3", 0.5), ("light=3", 0.8), ("robot=3", 0.6),
                                             ("camera=3,robot=3", 0.4))}
    rates |= {("expert", s): r for s, r in (("", 1.0), ("robot=3", 0.9), ("camera=3,robot=3", 0.9))}
    conds = rb.conditions("camera,light,robot") + [("camera=3,robot=3", "camera=3,robot=3")]
    results = rb.run_study(["runs/img", "expert"], "reach-v3,push-v3", 10, conds, tmp_path,
                           evaluate=fake_evaluate(calls, rates), reads_images=lambda p: p != "expert")
    # The expert reads no image: camera and light are not run for it (they are for the image policy);
    # a condition that also moves the robot is.
    assert [(c["policy"], c["perturb"]) for c in calls if c["policy"] == "expert"] == [
        ("expert", None), ("expert", "robot=3"), ("expert", "camera=3,robot=3")]
    assert len([c for c in calls if c["policy"] == "runs/img"]) == 5
    by = results["results"]["expert"]
    assert by["camera=3"] == {"na": rb.NO_IMAGE} and by["light=3"] == {"na": rb.NO_IMAGE}
    assert by["robot=3"]["drop"]["delta"] == pytest.approx(-0.1)
    table = (tmp_path / rb.TABLE_FILE).read_text()
    assert "| camera=3 | 0.500 [" in table and "| n/a (policy reads no image) | – |" in table
    assert "| **mean over perturbed** | **0.575** | -32.5 | **0.900** | -10.0 |" in table  # over the runs only
    assert "| reach-v3 | 1.00 | 0.90 (-10) | n/a | n/a | 0.90 (-10) |" in table
    assert json.loads((tmp_path / rb.RESULTS_FILE).read_text())["results"]["expert"]["light=3"]["na"] == rb.NO_IMAGE
    assert (tmp_path / rb.PLOT_FILE).stat().st_size > 1000
    assert rb.policy_reads_images("expert") is False
    assert rb.policy_reads_images(tmp_path / "no-such-checkpoint") is None  # the evaluation says why


def test_cli_arguments_and_early_errors(tmp_path):
    parser = argparse.ArgumentParser()
    rb.configure(parser)
    args = parser.parse_args(["--policy", "a", "--policy", "b", "--suite", "reach-v3", "--episodes-per-task", "3",
                              "--perturb", "camera=2", "--severity", "1", "2", "--out", str(tmp_path)])
    assert args.policy == ["a", "b"] and args.severity == [1, 2] and args.perturb == "camera=2"
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    args = parser.parse_args(["--policy", "expert", "--perturb", "language", "--instructions", str(bad)])
    with pytest.raises(UserError, match="not JSON"):
        rb.run(args)
    args = parser.parse_args(["--policy", "expert", "--perturb", "camera", "--instructions", str(bad)])
    with pytest.raises(UserError):
        rb.run(args)
    assert rb.policy_labels(["runs/x/checkpoints", "runs/x", "expert"]) == ["x", "x-2", "expert"]


def test_the_table_shows_the_policies_parameters_and_where_they_are_not_matched(tmp_path):
    from resvla.policy.config import make_config
    from resvla.policy.match import trainable_parameters
    from resvla.policy.policy import Policy
    from resvla.studies import robustness as rb

    net = dict(hidden=32, heads=2, backbone={"width": 32}, state_dim=4, action_dim=4)
    for name, variant in (("resvla", "resvla"), ("pi0", "pi0")):
        Policy(make_config(variant, **net)).save_pretrained(tmp_path / name)
    params = rb.parameter_counts([str(tmp_path / "resvla"), str(tmp_path / "pi0"), "expert"], ["r", "p", "expert"])
    assert params["r"] == trainable_parameters(make_config("resvla", **net)) and params["expert"] is None
    line = rb.parameters_line(params)
    assert f"r {params['r']:,}" in line and "not matched within 2 %" in line
    assert "not matched" not in rb.parameters_line({"r": 1000, "p": 1010})


def test_libero_pro_suites_are_columns_of_their_own(tmp_path):
    pytest.importorskip("libero.libero")
    from resvla.envs import get_suite

    calls = []

    def evaluate(policy, suite, episodes, *, nfe=None, env, run):
        calls.append((suite, env.perturb))
        tasks = get_suite(suite)
        k = {"libero_spatial": 2, "libero_spatial_swap": 1}.get(suite, 0)  # successes per task
        per_task = {t: {**rate_summary(k if i == 0 else 2, episodes), "mean_steps": 1.0} for i, t in enumerate(tasks)}
        n = sum(v["successes"] for v in per_task.values())
        return {"policy": policy, "overall": rate_summary(n, episodes * len(tasks)),
                "success_rate": n / (episodes * len(tasks)), "per_task": per_task}

    pro = rb.pro_suites("libero_spatial", "swap,with_mug")
    assert pro == ["libero_spatial_swap", "libero_spatial_with_mug"]
    results = rb.run_study(["expert"], "libero_spatial", 2, rb.conditions("robot"), tmp_path, evaluate=evaluate,
                           pro=pro)
    assert calls == [("libero_spatial", None), ("libero_spatial", "robot=3"), ("libero_spatial_swap", None),
                     ("libero_spatial_with_mug", None)]
    by = results["results"]["expert"]
    base_task = get_suite("libero_spatial")[0]  # a PRO suite's task i is reported as its base's task i
    assert by["libero_spatial_swap"]["per_task"][base_task]["rate"] == 0.5
    assert by["libero_spatial_with_mug"]["drop"]["delta"] == pytest.approx(-0.1)
    table = (tmp_path / rb.TABLE_FILE).read_text()
    assert "| libero_spatial_swap | 0.950 [" in table and "| libero_spatial_with_mug | 0.900 [" in table


def test_bad_pro_variants_are_one_line_errors_and_nothing_is_written(tmp_path):
    assert rb.pro_suites("libero_spatial", None) == []
    for suite, variants, fragment in (("libero_spatial", "swap,with_banana", "unknown LIBERO-PRO variant(s) with_banana"),
                                      ("mt10", "all", "--pro needs --suite to be one LIBERO suite"),
                                      ("libero_spatial", ",", "unknown LIBERO-PRO variant")):
        with pytest.raises(UserError) as e:
            rb.pro_suites(suite, variants)
        assert fragment in str(e.value) and "\n" not in str(e.value)
    assert "it has: all, lan, object, swap, task, with_blue_stick" in str(
        pytest.raises(UserError, rb.pro_suites, "libero_spatial", "nope").value)
    parser = argparse.ArgumentParser()
    rb.configure(parser)
    out = tmp_path / "out"
    with pytest.raises(UserError):
        rb.run(parser.parse_args(["--policy", "expert", "--suite", "libero_spatial", "--pro", "with_banana",
                                  "--out", str(out)]))
    assert not out.exists()
    assert len(rb.pro_suites("libero_object", "all")) == 19


def test_an_instruction_file_missing_a_task_or_with_an_empty_line_stops_before_anything_is_written(tmp_path):
    parser = argparse.ArgumentParser()
    rb.configure(parser)
    out = tmp_path / "out"
    for content, fragment in (({"reach-v3": ["touch it"]}, "no instructions for 1 task(s) of reach-v3,push-v3: push-v3"),
                              ({"reach-v3": ["touch it"], "push-v3": [" "]}, "non-empty strings")):
        path = tmp_path / "instructions.json"
        path.write_text(json.dumps(content))
        args = parser.parse_args(["--policy", "expert", "--suite", "reach-v3,push-v3", "--perturb", "language",
                                  "--instructions", str(path), "--out", str(out)])
        with pytest.raises(UserError) as e:
            rb.run(args)
        assert fragment in str(e.value) and "\n" not in str(e.value)
        assert not out.exists()


def test_a_render_the_simulator_cannot_draw_is_refused_before_anything_is_written(tmp_path, capsys):
    from resvla import cli

    out = tmp_path / "rb"
    code = cli.main(["robustness", "--policy", "expert", "--suite", "reach-v3", "--render", "simplified",
                     "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--render simplified: metaworld draws only protocol" in err, err
    assert not out.exists()
