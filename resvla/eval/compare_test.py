import json

import pytest

from resvla.errors import UserError
from resvla.eval import compare as cmp


def _write(path, outcomes, task="t/0"):
    path.mkdir()
    with open(path / "episodes.jsonl", "w") as f:
        for seed, ok in enumerate(outcomes):
            f.write(json.dumps({"task": task, "episode": seed, "seed": seed, "success": ok, "perturb": None}) + "\n")
    return path


def test_pairs_shared_episodes_and_reports_discordant_counts(tmp_path, capsys):
    a = _write(tmp_path / "a", [True] * 18 + [False] * 2)
    b = _write(tmp_path / "b", [True] * 10 + [False] * 10)
    c = _write(tmp_path / "c", [True] * 5)  # only 5 episodes: paired on those 5
    result = cmp.compare([cmp.load(a), cmp.load(b), cmp.load(c)], ["A", "B", "C"])
    assert [r["n"] for r in result["rows"]] == [20, 20, 5]
    d_b, d_c = result["differences"]
    assert d_b["difference"] == pytest.approx(0.4) and d_b["only_reference"] == 8 and d_b["only_other"] == 0
    assert d_b["separated"] and d_b["ci_low"] > 0
    assert d_c["n"] == 5 and d_c["difference"] == 0 and not d_c["separated"]
    assert cmp.run(cmp_args([str(a), str(b)], "A,B")) == 0
    out = capsys.readouterr().out
    assert "| A − … |" in out and "| B | +0.400 [" in out


def cmp_args(runs, labels=None, json_out=None, plot=None):
    import argparse

    return argparse.Namespace(runs=runs, labels=labels, json_out=json_out, plot=plot, title="t")


def test_writes_json_and_plot(tmp_path):
    a = _write(tmp_path / "a", [True, False])
    b = _write(tmp_path / "b", [False, False])
    assert cmp.run(cmp_args([str(a), str(b)], None, str(tmp_path / "c.json"), str(tmp_path / "c.png"))) == 0
    result = json.loads((tmp_path / "c.json").read_text())
    assert [r["label"] for r in result["rows"]] == ["a", "b"] and result["differences"][0]["only_reference"] == 1
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_bad_input_is_one_line(tmp_path):
    with pytest.raises(UserError, match="no episodes.jsonl"):
        cmp.load(tmp_path)
    (tmp_path / "episodes.jsonl").write_text('{"foo": 1}\n')
    with pytest.raises(UserError, match="not an episode record"):
        cmp.load(tmp_path)
    a = _write(tmp_path / "a", [True], task="x/0")
    b = _write(tmp_path / "b", [True], task="y/0")
    with pytest.raises(UserError, match="share no episode"):
        cmp.compare([cmp.load(a), cmp.load(b)], ["a", "b"])
    with pytest.raises(UserError, match="--labels"):
        cmp.run(cmp_args([str(a), str(b)], "only-one"))
