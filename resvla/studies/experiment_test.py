"""The study pipeline end to end on the real simulator, at a tiny budget: collect → train (spawned,
with periodic evaluation) → final evaluation per NFE → report, JSON and plots; then resume."""

import json

import pytest
import torch

from resvla import cli
from resvla.errors import UserError
from resvla.studies import experiment as ex
from resvla.studies import presets
from resvla.studies.report import chance_level, write_report

torch.set_num_threads(1)
TINY = {"hidden": 32, "heads": 2, "expert_depth": 1, "anchor_depth": 1, "anchor_queries": 2,
        "backbone": {"width": 32}}


def _study(**kw):
    values = dict(name="tiny", suite="reach-v3", arms=("resvla-paper", "regression"),
                  nfes={"resvla-paper": [1, 2]}, seeds=(0,), demos_per_task=2, steps=6,
                  batch_size=8, eval_every=3, eval_episodes=1, final_episodes=1, max_episode_steps=30,
                  policy=dict(TINY))
    return presets.Study(**{**values, **kw})


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    study = presets.load_or_save_study(_study(), out)
    results = ex.run_study(study, out, workers=2, progress=False)
    report = write_report(results, out, "Tiny", "Does it run?")
    return out, study, results, report


def test_every_arm_and_nfe_is_evaluated_on_the_same_seeds(finished):
    out, study, results, _ = finished
    rows = results["rows"]
    assert [(r["arm"], r["nfe"]) for r in rows] == [("resvla-paper", 1), ("resvla-paper", 2), ("regression", None)]
    for r in rows:
        assert r["n"] == 1 and 0 <= r["ci_low"] <= r["success"] <= r["ci_high"] <= 1 and r["ms_per_chunk"] > 0
        assert set(r["per_task"]) == {"reach-v3"} and len(r["seed_success"]) == 1
    seeds = set()
    for arm, tag in [("resvla-paper", "nfe1"), ("resvla-paper", "nfe2"), ("regression", "default")]:
        lines = (out / "eval" / arm / "seed0" / tag / "episodes.jsonl").read_text().splitlines()
        seeds.add(tuple(json.loads(line)["seed"] for line in lines))
    assert len(seeds) == 1  # paired comparison


def test_runs_share_everything_but_the_variant(finished):
    out, study, results, _ = finished
    cfgs = {arm: json.loads((ex.run_dir(out, arm, 0) / "train_config.json").read_text()) for arm in study.arms}
    for c in cfgs.values():
        assert (c["steps"], c["batch_size"], c["seed"], c["dataset"]) == (6, 8, 0, str(ex.dataset_dir(out)))
        assert c["policy"]["state_dim"] == 39 and c["policy"]["image_keys"] == []
    assert {c["policy"]["variant"] for c in cfgs.values()} == {"resvla", "regression"}
    # the network is the study's; regression (no anchor) has its expert sized to ResVLA's parameters
    from resvla.config import from_dict
    from resvla.policy.config import PolicyConfig
    from resvla.policy.match import trainable_parameters

    n = {arm: trainable_parameters(from_dict(PolicyConfig, c["policy"])) for arm, c in cfgs.items()}
    assert cfgs["resvla-paper"]["policy"]["hidden"] == 32 and abs(n["regression"] - n["resvla-paper"]) <= 0.02 * n[
        "resvla-paper"]
    assert results["rows"][-1]["matched_to"] == "resvla-paper"


def test_curves_report_and_plots(finished):
    out, study, results, report = finished
    curves = results["curves"]
    assert set(curves) == {"ResVLA (paper), NFE 4", "regression"}
    for points in curves.values():
        assert [p["step"] for p in points] == [3, 6] and all(p["n"] == 1 for p in points)
    saved = json.loads((out / "results.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(results["rows"]))
    assert set(saved["plots"]) == {"success_vs_step", "nfe"}
    for name in saved["plots"].values():
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    text = report.read_text()
    assert "| ResVLA (paper) | 1 |" in text and "| ResVLA (paper) | 2 |" in text and "| regression | – |" in text
    assert "## Success vs training step" in text and "![nfe](nfe.png)" in text


def test_rerun_reuses_every_stage_and_other_settings_are_refused(finished, capsys):
    out, study, results, _ = finished
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    again = ex.run_study(study, out, workers=1, progress=False)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")} == before
    assert "trained already" in capsys.readouterr().out
    assert [r["successes"] for r in again["rows"]] == [r["successes"] for r in results["rows"]]
    with pytest.raises(UserError, match="other settings"):
        presets.load_or_save_study(_study(steps=7), out)


def test_a_study_begun_with_the_cocos_arm_resumes_under_its_new_name(tmp_path):
    """The arm `cocos` is now `resvla-fullband`: a folder whose study.json and runs/ and eval/ name the old
    arm resumes with its own folders; a new folder uses the new name; other settings are still refused."""
    old = presets.as_dict(_study(arms=("resvla-paper", "cocos"), nfes={"resvla-paper": [1], "cocos": [1, 2]}))
    (tmp_path / "study.json").write_text(json.dumps(old))
    for sub in ("runs", "eval"):
        (tmp_path / sub / "cocos" / "seed0").mkdir(parents=True)
    study = _study(arms=("resvla-paper", "resvla-fullband"), nfes={"resvla-paper": [1], "resvla-fullband": [1, 2]})
    assert presets.load_or_save_study(study, tmp_path) == study
    assert ex.run_dir(tmp_path, "resvla-fullband", 0) == tmp_path / "runs" / "cocos" / "seed0"
    assert ex.eval_dir(tmp_path, "resvla-fullband", 0, 2) == tmp_path / "eval" / "cocos" / "seed0" / "nfe2"
    assert ex.run_dir(tmp_path, "resvla-paper", 0) == tmp_path / "runs" / "resvla-paper" / "seed0"
    assert ex.run_dir(tmp_path / "new", "resvla-fullband", 0) == tmp_path / "new" / "runs" / "resvla-fullband" / "seed0"
    with pytest.raises(UserError, match="other settings"):
        presets.load_or_save_study(_study(arms=("resvla-paper", "resvla-fullband"), nfes={"resvla-paper": [1]}), tmp_path)


def test_presets_and_bad_names():
    s = presets.build_study("h2-inference", seeds=2, steps=100)
    assert s.seeds == (0, 1) and s.nfes_for("pi0") == [1, 2, 4, 10] and s.nfes_for("regression") == [None]
    assert presets.build_study("h1-lang", seeds=1).suite == "mw-lang" and 0.25 <= chance_level("mw-lang") <= 0.5
    assert chance_level("mw-lang/reach-blue") == 0.25 and chance_level("reach-v3") is None
    with pytest.raises(UserError):
        presets.build_study("h3", seeds=1)


def test_experiment_takes_train_overrides_in_train_names(tmp_path, monkeypatch, capsys):
    study = presets.build_study("h2-learning", 1, overrides=["policy.hidden=96", "policy.backbone.width=32",
                                                              "optim.weight_decay=0.0"])
    assert study.policy == {**presets.CPU_POLICY, "hidden": 96, "backbone": {"width": 32}}
    assert study.train_overrides == ("optim.weight_decay=0.0",)
    cfg = ex.train_config(study, "resvla-paper", 0, tmp_path / "none", tmp_path / "run")
    assert (cfg.policy.hidden, cfg.policy.backbone.width, cfg.optim.weight_decay) == (96, 32, 0.0)
    assert presets.build_study("h2-learning", 1, overrides=["hidden=96"]).policy["hidden"] == 96  # deprecated, read
    assert "write policy.hidden=" in capsys.readouterr().err
    for bad, match in [(["seed=3"], "--seeds"), (["policy.preset=release"], "arms"), (["optim.lr=1"], "optim.lr")]:
        with pytest.raises(UserError, match=match):
            presets.build_study("h2-learning", 1, overrides=bad)
    seen = {}
    monkeypatch.setattr(ex, "run", lambda args: seen.setdefault("o", (args.preset, args.overrides)) and 0)
    assert cli.main(["experiment", "h2-learning", "policy.hidden=96", "--seeds", "1", "optim.eps=1e-6"]) == 0
    assert seen["o"] == ("h2-learning", ["policy.hidden=96", "optim.eps=1e-6"])


@pytest.mark.slow
def test_language_study_with_camera_and_frozen_backbone(tmp_path):
    """h1-lang's path: mw-lang scenes, a camera through the frozen backbone (cached features)."""
    policy = {**TINY, "backbone": {"name": "frozen", "width": 32}}
    study = _study(suite="mw-lang/reach-blue,mw-lang/reach-green", arms=("resvla-paper",), nfes={}, steps=4,
                   eval_every=4, camera="corner2", image_size=96, policy=policy)
    presets.load_or_save_study(study, tmp_path)
    results = ex.run_study(study, tmp_path, workers=1, progress=False)
    report = write_report(results, tmp_path, "lang", "?")
    cfg = json.loads((ex.run_dir(tmp_path, "resvla-paper", 0) / "train_config.json").read_text())
    assert cfg["policy"]["image_keys"] == ["observation.images.corner2"] and cfg["policy"]["backbone"]["name"] == "frozen"
    assert [r["n"] for r in results["rows"]] == [2]
    assert "ignores the instruction" in report.read_text() and (tmp_path / "success.png").exists()


@pytest.mark.slow
def test_experiment_command_writes_its_report(tmp_path, capsys):
    out = tmp_path / "h2"
    argv = ["experiment", "h2-inference", "--suite", "reach-v3", "--seeds", "1", "--steps", "4", "--eval-every",
            "4", "--episodes-per-task", "2", "--eval-episodes", "1", "--batch-size", "8", "--out", str(out),
            "--no-progress"]
    assert cli.main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert len(results["rows"]) == 3 * 4 + 1  # three flow arms × NFE 1, 2, 4, 10, and regression
    assert set(results["plots"]) == {"success_vs_step", "nfe"}
    text = (out / "report.md").read_text()
    assert text.startswith("# Experiment h2-inference") and "NFE" in text
    assert "| ResVLA (release) | 10 |" in capsys.readouterr().out
    assert cli.main([*argv[:4], "--seeds", "2", *argv[6:]]) == 2  # other settings into the same OUT
