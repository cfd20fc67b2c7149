"""The episodes of an evaluation and what a resume compares: the episodes file, the plan, and the refusal
of a directory that holds another evaluation."""

import json
from pathlib import Path

import pytest

from resvla import cli
from resvla.envs import episode_seed
from resvla.errors import UserError
from resvla.eval.evaluate_test import episode_lines, one_error_line, tiny_policy
from resvla.eval.plan import EPISODES_FILE, SETTING_KEYS, load_records, plan_episodes
from resvla.eval.resolve import resolve_policy


def test_truncated_last_line_is_repaired(tmp_path):
    path = tmp_path / EPISODES_FILE
    good = json.dumps({"task": "reach-v3", "seed": 1}) + "\n"
    path.write_text(good + '{"task": "reach-v3", "se')
    assert load_records(path) == [{"task": "reach-v3", "seed": 1}]
    assert path.read_text() == good
    path.write_text('{"broken\n' + good)
    with pytest.raises(Exception, match="line 1 is not valid JSON"):
        load_records(path)


def test_plan_without_running(tmp_path):
    settings = {"policy": "expert", "nfe": None, "camera": None, "paraphrase": True, "max_steps": 300}
    plan = plan_episodes(["reach-v3", "push-v3"], 2, settings, seed_offset=1, out=tmp_path)
    assert [(e.task, e.index) for e in plan.pending] == [("reach-v3", 0), ("reach-v3", 1), ("push-v3", 0),
                                                          ("push-v3", 1)]
    done = {"task": "reach-v3", "seed": episode_seed("reach-v3", "eval", 1), **settings}
    (tmp_path / EPISODES_FILE).write_text(json.dumps(done) + "\n")
    plan = plan_episodes(["reach-v3", "push-v3"], 2, settings, seed_offset=1, out=tmp_path)
    assert len(plan.pending) == 3 and plan.records == [done]
    with pytest.raises(Exception, match="another evaluation"):
        plan_episodes(["reach-v3"], 2, {**settings, "paraphrase": False}, out=tmp_path)


def test_a_resume_with_another_instructions_file_is_refused(tmp_path, capsys):
    a, b, same = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "a-renamed.json"
    a.write_text(json.dumps({"reach-v3": ["touch the red dot"]}))
    b.write_text(json.dumps({"reach-v3": ["wave at the camera"]}))
    same.write_text(json.dumps({"reach-v3": ["touch the red dot"]}, indent=2))  # other bytes, same instructions
    out = tmp_path / "ev"
    argv = ["eval", "--policy", "expert", "--suite", "reach-v3", "--workers", "1", "--max-steps", "5",
            "--perturb", "language=1", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--episodes-per-task", "2", "--instructions", str(a)]) == 0
    capsys.readouterr()
    episodes, summary = (out / EPISODES_FILE).read_bytes(), (out / "summary.json").read_bytes()
    assert cli.main([*argv, "--episodes-per-task", "3", "--instructions", str(b)]) == 2
    assert "holds another evaluation (instructions:" in one_error_line(capsys)
    assert (out / EPISODES_FILE).read_bytes() == episodes and (out / "summary.json").read_bytes() == summary
    assert cli.main([*argv, "--episodes-per-task", "3"]) == 2  # no file at all is another evaluation too
    assert "instructions:" in one_error_line(capsys)
    assert cli.main([*argv, "--episodes-per-task", "3", "--instructions", str(same)]) == 0
    recs = episode_lines(out)
    assert len(recs) == 3 and {r["instruction"] for r in recs} == {"touch the red dot"}


def test_a_resume_with_another_render_is_refused(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["eval", "--policy", "expert", "--suite", "reach-v3", "--workers", "1", "--max-steps", "5",
            "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--episodes-per-task", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["render"] == "protocol" and episode_lines(out)[0]["render"] == "protocol"
    settings = {k: summary[k] for k in SETTING_KEYS}
    # What a LIBERO evaluation with --render simplified would find (Meta-World draws no other render to run it).
    with pytest.raises(UserError, match="holds another evaluation \\(render: 'protocol' there, 'simplified' here\\)"):
        plan_episodes(["reach-v3"], 2, {**settings, "render": "simplified"}, out=out)
    # Records from before the setting existed hold no render: the protocol's, resumed.
    old = [{k: v for k, v in r.items() if k != "render"} for r in episode_lines(out)]
    (out / EPISODES_FILE).write_text("".join(json.dumps(r) + "\n" for r in old))
    assert cli.main([*argv, "--episodes-per-task", "2"]) == 0
    assert len(episode_lines(out)) == 2


def _run_dir(tmp_path: Path) -> Path:
    """A training run's layout: checkpoints/000020 (+ training/state.json), `last`, RUN/{config,model} links."""
    from resvla.train.checkpoint import link_run_dir

    run = tmp_path / "base"
    step = run / "checkpoints" / "000020"
    tiny_policy().save_pretrained(step)
    (step / "training").mkdir()
    (step / "training" / "state.json").write_text("{}")
    (run / "checkpoints" / "last").symlink_to("000020")
    link_run_dir(run)
    return run


def test_one_policy_id_for_one_set_of_weights_local_or_served(tmp_path):
    """An evaluation of a run's checkpoint extends through a server of the run directory (the server named
    it base@…, eval 000020@…, and the resume was refused), and through one serving a renamed copy."""
    import shutil

    from resvla.policy.policy import Policy
    from resvla.serve.server import PolicyServer, ServerThread, served_policy_id

    run = _run_dir(tmp_path)
    ids = {resolve_policy(str(p)).policy_id for p in (run, run / "checkpoints", run / "checkpoints" / "000020")}
    assert len(ids) == 1 and served_policy_id(str(run)) in ids and next(iter(ids)).startswith("000020@")
    copy = tmp_path / "renamed"
    shutil.copytree(run / "checkpoints" / "000020", copy)
    out = tmp_path / "ev"
    common = ["--suite", "reach-v3", "--workers", "1", "--envs-per-worker", "2", "--max-steps", "12", "--out", str(out),
              "--no-progress"]
    assert cli.main(["eval", "--policy", str(run / "checkpoints" / "000020"), "--episodes-per-task", "1", *common]) == 0
    for name, n in ((run, 2), (copy, 3)):
        with ServerThread(PolicyServer(Policy.from_pretrained(name), policy_id=served_policy_id(str(name)))) as s:
            assert cli.main(["eval", "--server", s.url, "--episodes-per-task", str(n), *common]) == 0
        assert len(episode_lines(out)) == n
    assert cli.main(["eval", "--policy", "expert", "--episodes-per-task", "4", *common]) == 2  # other weights
