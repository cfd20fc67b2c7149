"""The command line: every command is listed, configures (its module imports), and a user
mistake is one line on stderr with exit code 2, never a traceback."""

import pytest

from resvla import cli


def test_help_lists_every_command(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_every_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0
    assert "usage: resvla " + name in capsys.readouterr().out


def test_unknown_command_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["no-such-command"])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_user_error_is_one_line(tmp_path, capsys):
    assert cli.main(["eval", "--policy", str(tmp_path / "missing"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("resvla eval: error:") and "\n" not in err and "Traceback" not in err


def test_thread_policy_one_thread_unless_told(monkeypatch):
    import os

    import torch

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    try:
        assert cli.set_thread_policy() == 1 and torch.get_num_threads() == 1
        assert os.environ["OMP_NUM_THREADS"] == "1" == os.environ["MKL_NUM_THREADS"]
        assert cli._command_of(["--threads", "2", "bench", "--threads", "1"]) == "bench"
        assert cli._threads_of(["--threads", "2", "bench"]) == 2 and cli._threads_of(["--threads=3", "eval"]) == 3
        assert cli._threads_of(["bench", "--threads", "2"]) is None  # the command's own option
        assert cli.main(["--threads", "2"]) == 0 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_leftover_arguments_are_refused_by_the_command_they_follow(capsys):
    # a command without KEY=VALUE overrides: argparse's own message, from that command's parser
    with pytest.raises(SystemExit) as e:
        cli.main(["eval", "--policy", "x", "seed=0"])
    assert e.value.code == 2 and "resvla eval: error: unrecognized arguments: seed=0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["train", "quickstart", "experiment", "bench"])
def test_every_override_taking_command_names_the_train_keys(name, capsys):
    with pytest.raises(SystemExit):
        cli.main([name, "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "KEY=VALUE" in out and "--list-keys" in out and "policy." in out


@pytest.mark.parametrize("name", ["eval", "serve"])
def test_compile_takes_a_backend_or_defaults_to_trace(name, capsys, monkeypatch):
    got = {}
    monkeypatch.setattr(cli.importlib, "import_module", _recording(cli.importlib.import_module, got))
    for argv, want in [(["--compile"], "trace"), (["--compile", "inductor"], "inductor"), ([], None)]:
        with pytest.raises(_Parsed):
            cli.main([name, "--policy", "x", *argv])
        assert got["args"].compile == want
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--policy", "x", "--compile", "tensorrt"])
    assert e.value.code == 2 and "invalid choice: 'tensorrt'" in capsys.readouterr().err


class _Parsed(Exception):
    pass


def _recording(import_module, got):
    """import_module whose command module's run() records the parsed arguments instead of running."""
    def load(name):
        mod = import_module(name)

        class Wrapped:
            configure = staticmethod(mod.configure)

            @staticmethod
            def run(args):
                got["args"] = args
                raise _Parsed

        return Wrapped
    return load
