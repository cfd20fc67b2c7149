"""Names → what an evaluation runs: the policy resolved, the env settings it needs, and a policy that cannot
fit the envs refused in one line, before any episode and before the output directory is made."""

import json
from pathlib import Path

import pytest

from resvla import cli
from resvla.errors import UserError
from resvla.eval.evaluate import evaluate
from resvla.eval.evaluate_test import one_error_line
from resvla.eval.options import EnvOptions, RunOptions
from resvla.eval.resolve import env_settings_for, resolve_policy, resolve_tasks, seen_camera


def test_resolve_without_running():
    expert = resolve_policy("expert")
    assert (expert.policy_id, expert.config, expert.nfe) == ("expert", None, None)
    env = env_settings_for(expert, ["reach-v3"], EnvOptions(paraphrase=True), videos=1)
    assert env.cameras == ("corner2",) and env.paraphrase and env.max_episode_steps == 300
    assert seen_camera(expert, env) is None  # a video's camera is no setting of the evaluation
    assert resolve_tasks(["push-v3", "reach-v3", "push-v3"]) == ("push-v3,reach-v3,push-v3", ["push-v3", "reach-v3"])


def test_policy_that_does_not_fit_the_env_is_a_clear_error(tmp_path, capsys):
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    Policy(make_config("regression", image_keys=("observation.images.wrist",))).save_pretrained(tmp_path / "c")
    code = cli.main(["eval", "--policy", str(tmp_path / "c"), "--suite", "reach-v3", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "camera 'wrist'" in err and "Traceback" not in err


def test_a_policy_of_another_action_size_is_refused(tmp_path):
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    cfg = make_config("regression", action_dim=5, state_dim=4, chunk_size=4, n_action_steps=2, hidden=16, heads=2,
                      expert_depth=1, backbone={"width": 16})
    Policy(cfg).save_pretrained(tmp_path / "dim5")
    with pytest.raises(UserError, match="acts in 5 dimensions; metaworld takes 4"):
        evaluate(str(tmp_path / "dim5"), "reach-v3", 1, run=RunOptions(workers=1, progress=False))


def test_instructions_without_the_language_perturbation_are_refused_and_nothing_is_made(tmp_path, capsys):
    file = tmp_path / "i.json"
    file.write_text(json.dumps({"reach-v3": ["touch the red dot"]}))
    for extra in ([], ["--perturb", "camera=1"], ["--perturb", "language=0"]):
        out = tmp_path / f"ev{len(extra)}"
        code = cli.main(["eval", "--policy", "expert", "--suite", "reach-v3", "--workers", "1", "--out", str(out),
                         "--instructions", str(file), "--no-progress", *extra])
        assert code == 2 and "read only by the language perturbation" in one_error_line(capsys)
        assert not out.exists()


def test_a_render_the_simulator_cannot_draw_is_refused_and_nothing_is_made(tmp_path, capsys):
    out = tmp_path / "ev"
    code = cli.main(["eval", "--policy", "expert", "--suite", "reach-v3", "--render", "simplified", "--out", str(out),
                     "--no-progress"])
    assert code == 2 and "--render simplified: metaworld draws only protocol" in one_error_line(capsys)
    assert not out.exists()
    pytest.importorskip("libero.libero")
    resolved = resolve_policy("expert")  # LIBERO's: the settings its workers' envs get (nothing is built)
    try:
        assert env_settings_for(resolved, ["libero_spatial/0"], EnvOptions(render="simplified")).render == "simplified"
    finally:
        resolved.close()


def _image_policy(path: Path, key: str, state_dim: int, action_dim: int) -> Path:
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    Policy(make_config("regression", image_keys=(key,), state_dim=state_dim, action_dim=action_dim)).save_pretrained(path)
    return path


def test_an_image_policy_on_an_env_without_images_is_one_line_naming_the_camera(tmp_path, capsys, monkeypatch):
    from resvla import envs
    from resvla.envs.testdata.toysim.row import ROW

    monkeypatch.setattr(envs, "SIMULATORS", list(envs.SIMULATORS))  # the table as it was, after the test
    monkeypatch.setattr(envs, "SUITES", envs.SUITES)
    envs.register(ROW)
    ckpt = _image_policy(tmp_path / "c", "observation.images.image", state_dim=2, action_dim=2)
    out = tmp_path / "ev"
    code = cli.main(["eval", "--policy", str(ckpt), "--suite", "toy-point", "--workers", "1", "--out", str(out),
                     "--no-progress"])
    line = one_error_line(capsys)
    assert code == 2 and "the policy reads observation.images.image; toysim envs give no images" in line
    assert not out.exists()


def test_an_image_policy_of_another_simulators_camera_is_one_line_naming_it(tmp_path, capsys):
    ckpt = _image_policy(tmp_path / "c", "observation.images.image", state_dim=4, action_dim=4)  # LIBERO's key
    out = tmp_path / "ev"
    code = cli.main(["eval", "--policy", str(ckpt), "--suite", "reach-v3", "--out", str(out), "--no-progress"])
    assert code == 2 and "camera 'image'" in one_error_line(capsys)
    assert not out.exists()


def test_a_policy_evaluated_on_other_renders_than_it_trained_on_is_warned(tmp_path, monkeypatch):
    """The run's training/state.json names its dataset; the dataset's meta/resvla.json says how it was drawn."""
    from resvla.data.schema import RESVLA_PATH
    from resvla.eval.resolve import render_warning
    from resvla.train.trainer import train
    from resvla.train.trainer_test import config, write_dataset

    monkeypatch.chdir(tmp_path)  # the dataset as given to `resvla train`: a relative path
    write_dataset(Path("toy"))
    train(config(Path("toy"), Path("run"), "checkpoint_every=2", steps=2), progress=False)
    resolved = resolve_policy("run")
    assert render_warning(resolved, "protocol") is None  # no record: the protocol's frames, as collect writes
    (Path("toy") / RESVLA_PATH).write_text(json.dumps({"render": "simplified"}))
    line = render_warning(resolved, "protocol")
    assert line is not None and "trained on simplified renders (toy)" in line and "--render simplified" in line
    assert render_warning(resolved, "simplified") is None
    monkeypatch.chdir(Path("run"))  # evaluated from elsewhere: the dataset beside the run directory is found
    assert "simplified" in render_warning(resolve_policy("."), "protocol")
    Path("../toy").rename("../moved")
    assert render_warning(resolve_policy("."), "protocol") is None  # the data cannot say: nothing claimed
