import json

import pytest

from resvla.errors import UserError
from resvla.eval import compare as cmp


def _write(path, outcomes, task="t/0", perturb=None):
    path.mkdir()
    with open(path / "episodes.jsonl", "w") as f:
        for seed, ok in enumerate(outcomes):
            f.write(json.dumps({"task": task, "episode": seed, "seed": seed, "success": ok, "perturb": perturb}) + "\n")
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
    # the same seeds under two perturbations (a robustness study's cells) do not pair; the error says why
    none = _write(tmp_path / "none", [True], task="x/0")
    layout = _write(tmp_path / "layout", [False], task="x/0", perturb="layout=3")
    with pytest.raises(UserError, match=r"none \(unperturbed\) and layout \(layout=3\) share their seeds but not a "):
        cmp.compare([cmp.load(none), cmp.load(layout)], ["none", "layout"])
    with pytest.raises(UserError, match="--labels"):
        cmp.run(cmp_args([str(a), str(b)], "only-one"))


# ---- hardening, round three (#32) ------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["missing-folder", "proc"])
def test_an_unwritable_plot_or_json_path_is_one_line_and_writes_nothing(tmp_path, capsys, where):
    from resvla import cli

    a = _write(tmp_path / "a", [True, False])
    bad = tmp_path / "nope" / "c.png" if where == "missing-folder" else "/proc/resvla-compare.png"
    good_json = tmp_path / "c.json"
    code = cli.main(["compare", str(a), "--json", str(good_json), "--plot", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"cannot write --plot {bad}" in err and not good_json.exists()  # refused before the --json was written
    assert cli.main(["compare", str(a), "--json", str(bad).replace(".png", ".json")]) == 2
    assert "cannot write --json" in capsys.readouterr().err


def test_a_plot_format_matplotlib_cannot_write_is_one_line_before_any_work(tmp_path, capsys):
    from resvla import cli

    a = _write(tmp_path / "a", [True, False])
    json_out, plot = tmp_path / "c.json", tmp_path / "c.txt"
    assert cli.main(["compare", str(a), "--json", str(json_out), "--plot", str(plot)]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err, captured.err
    assert f"--plot {plot}: matplotlib cannot write .txt files" in captured.err and "png" in captured.err
    assert captured.out == "" and not json_out.exists() and not plot.exists()  # refused before the table and --json
    assert cli.main(["compare", str(a), "--plot", str(tmp_path / "c.PDF")]) == 0  # the suffix's case is matplotlib's
    assert (tmp_path / "c.PDF").read_bytes().startswith(b"%PDF")


def test_a_torn_last_record_is_reported(tmp_path, capsys):
    a = _write(tmp_path / "a", [True] * 16)
    text = (a / "episodes.jsonl").read_text()
    (a / "episodes.jsonl").write_text(text[: -10])  # killed while writing the 16th
    assert cmp.run(cmp_args([str(a)])) == 0
    captured = capsys.readouterr()
    assert "| a | 1.000 [" in captured.out and "15/15" in captured.out
    assert "the last line is cut off" in captured.err and "compared without it: 15 episodes" in captured.err
    assert (a / "episodes.jsonl").read_text() == text[: -10]  # a reader: the file is left as it is


# ---- seeds as the unit of inference (#27.6) ----------------------------------------------------------------


def _seed_dirs(tmp_path, name, rates, n=100):
    """One evaluation directory per training seed, each succeeding on the first rate·n of the same n episodes."""
    return [str(_write(tmp_path / f"{name}{i}", [e < round(r * n) for e in range(n)])) for i, r in enumerate(rates)]


def test_seeds_that_disagree_separate_pooled_episodes_but_not_the_seed_interval(tmp_path, capsys):
    """A's three training runs score 0.9, 0.2, 0.9 and B's 0.5 each: pooled as if the 300 episodes were
    independent, A − B = +0.17 is far from 0; over seeds, A's one bad run leaves it undecided."""
    a, b = _seed_dirs(tmp_path, "a", [0.9, 0.2, 0.9]), _seed_dirs(tmp_path, "b", [0.5, 0.5, 0.5])
    result = cmp.compare([[cmp.load(p) for p in a], [cmp.load(p) for p in b]], ["A", "B"])
    d = result["differences"][0]
    assert d["seeds"] == [3, 3] and d["n"] == 100 and d["difference"] == pytest.approx(2 / 3 - 0.5)
    assert d["pooled_separated"] and d["pooled_ci_low"] > 0  # the pooled claim
    assert d["ci_low"] < 0 < d["ci_high"] and not d["separated"]  # the seeds' verdict
    assert result["rows"][0]["seed_rates"] == pytest.approx([0.9, 0.2, 0.9])
    # seeds that agree are separated over seeds too
    agree = cmp.compare([[cmp.load(p) for p in _seed_dirs(tmp_path, "c", [0.7, 0.68, 0.72])],
                         [cmp.load(p) for p in b]], ["C", "B"])["differences"][0]
    assert agree["separated"] and agree["ci_low"] > 0
    # the command line: --arm LABEL DIR... per arm
    args = cmp_args([])
    args.arms = [["A", *a], ["B", *b]]
    assert cmp.run(args) == 0
    out = capsys.readouterr().out
    assert "| A | 0.667 [" in out and "| 3 seeds | 0.90 · 0.20 · 0.90 |" in out
    assert "3 seeds vs 3 seeds" in out and "separated |" in out and out.rstrip().splitlines()[-1].startswith("Difference")


def test_one_seed_per_arm_says_so_and_keeps_the_paired_episode_interval(tmp_path, capsys):
    a = _write(tmp_path / "a", [True] * 18 + [False] * 2)
    b = _write(tmp_path / "b", [True] * 10 + [False] * 10)
    d = cmp.compare([cmp.load(a), cmp.load(b)], ["A", "B"])["differences"][0]
    assert d["seeds"] == [1, 1] and d["interval"].startswith("one seed") and d["only_reference"] == 8
    assert cmp.run(cmp_args([str(a), str(b)], "A,B")) == 0
    out = capsys.readouterr().out
    assert out.count("one seed") >= 3 and "intervals are over episodes, not over training runs" in out


def test_arm_groups_refuse_mixed_or_empty_input(tmp_path):
    with pytest.raises(UserError, match="not both"):
        cmp.arm_groups(["x"], [["A", "y"]], None)
    with pytest.raises(UserError, match="--arm A: give the arm's label, then at least one"):
        cmp.arm_groups([], [["A"]], None)
    with pytest.raises(UserError, match="nothing to compare"):
        cmp.arm_groups([], None, None)
    assert cmp.arm_groups([], [["A", "p", "q"], ["B", "r"]], None) == (["A", "B"], [["p", "q"], ["r"]])
