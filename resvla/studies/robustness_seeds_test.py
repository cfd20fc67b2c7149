"""The robustness table over training seeds, from robustness study folders written as `resvla eval` writes them."""

import json

import numpy as np
import pytest

from resvla.cli import main
from resvla.errors import UserError
from resvla.studies import robustness_seeds as rs

TASKS = ("libero_spatial/a", "libero_spatial/b")


def _cell(folder, cond, outcomes, policy):
    """One condition's episodes.jsonl: outcomes[i] is (task i // 5, evaluation seed 100 + i % 5); written in
    reverse order, so only keys, never line order, can pair a perturbed episode with its unperturbed one."""
    d = folder / cond
    d.mkdir(parents=True)
    perturb = None if cond == "none" else cond
    lines = [json.dumps({"task": TASKS[i // 5], "episode": i % 5, "seed": 100 + i % 5, "success": bool(ok),
                         "perturb": perturb, "policy": policy}) for i, ok in enumerate(outcomes)]
    (d / "episodes.jsonl").write_text("\n".join(reversed(lines)) + "\n")
    (d / "summary.json").write_text("{}\n")  # what marks a finished evaluation


def _run(tmp_path, name, cells):
    folder = tmp_path / name
    for cond, outcomes in cells.items():
        _cell(folder, cond, outcomes, policy=f"003000@{name}")
    return folder


def _study(tmp_path):
    rng = np.random.default_rng(0)
    runs = {}
    for arm, p in (("a", 0.8), ("b", 0.6)):
        for s in range(3):
            base = rng.random(10) < p
            camera = base & (rng.random(10) < 0.5)
            cells = {"none": base, "camera=3": camera, "light=3": base.copy()}  # light changes nothing
            if s == 0:
                cells["robot=3"] = ~base  # held by one run only: left out
            runs[(arm, s)] = _run(tmp_path, f"run_{arm}_s{s}", cells)
    return runs


def test_means_changes_and_differences_over_seeds(tmp_path):
    runs = _study(tmp_path)
    arms = {label: [rs.load_run(runs[(k, s)]) for s in range(3)] for label, k in (("A", "a"), ("B", "b"))}
    result = rs.table(arms)
    assert [r["condition"] for r in result["rows"]] == ["none", "light=3", "camera=3"]  # the study axes' order
    assert result["left_out"] == ["robot=3"] and result["seeds"] == {"A": 3, "B": 3}
    rows = {r["condition"]: r for r in result["rows"]}
    for label in ("A", "B"):
        base = rows["none"]["arms"][label]["seed_rates"]
        cam = rows["camera=3"]["arms"][label]
        assert cam["rate"] == pytest.approx(np.mean(cam["seed_rates"]))
        change = cam["change"]
        assert change["per_seed"] == pytest.approx(np.subtract(cam["seed_rates"], base).tolist())
        assert change["delta"] == pytest.approx(np.mean(change["per_seed"]))
        assert change["ci_low"] <= change["delta"] <= change["ci_high"]
        # the same outcomes under light=3: paired by (task, seed) within each run, every replicate is 0
        light = rows["light=3"]["arms"][label]["change"]
        assert (light["delta"], light["ci_low"], light["ci_high"]) == (0.0, 0.0, 0.0)
    for label in ("A", "B"):  # the summary line: camera=3 and light=3 (Δ 0) averaged
        m = result["mean_perturbed"][label]
        cam, light = rows["camera=3"]["arms"][label], rows["light=3"]["arms"][label]
        assert m["rate"] == pytest.approx((cam["rate"] + light["rate"]) / 2)
        assert m["change"] == pytest.approx(cam["change"]["delta"] / 2)
    d = rows["none"]["vs_first"][0]
    assert d["label"] == "B" and d["seeds"] == [3, 3]
    assert d["difference"] == pytest.approx(rows["none"]["arms"]["A"]["rate"] - rows["none"]["arms"]["B"]["rate"])
    text = rs.to_markdown(result)
    assert "| **unperturbed** |" in text and "`camera=3`" in text and "Left out (not held by every run): robot=3" in text


def test_one_seed_per_arm_uses_newcombe_over_episodes(tmp_path):
    a = _run(tmp_path, "a", {"none": [1] * 10, "camera=3": [1] * 5 + [0] * 5})
    b = _run(tmp_path, "b", {"none": [1] * 10, "camera=3": [0] * 10})
    result = rs.table({"A": [rs.load_run(a)], "B": [rs.load_run(b)]})
    cam = {r["condition"]: r for r in result["rows"]}["camera=3"]
    assert cam["arms"]["A"]["change"]["delta"] == pytest.approx(-0.5)
    assert cam["arms"]["B"]["change"]["ci_high"] < 0
    assert cam["vs_first"][0]["interval"].startswith("one seed")
    assert cam["vs_first"][0]["separated"] and cam["vs_first"][0]["only_reference"] == 5


def test_cli_writes_table_json_and_plot(tmp_path, capsys):
    runs = _study(tmp_path)
    out = tmp_path / "out" / "seeds"
    argv = ["robustness-seeds", "--arm", "ResVLA", *(str(runs[("a", s)]) for s in range(3)),
            "--arm", "pi0", *(str(runs[("b", s)]) for s in range(3)), "--out", str(out)]
    assert main(argv) == 0
    assert "# Robustness over training seeds (ResVLA 3, pi0 3)" in capsys.readouterr().out
    saved = json.loads((out / rs.RESULTS_FILE).read_text())
    assert saved["arms"] == ["ResVLA", "pi0"] and len(saved["rows"]) == 3
    assert (out / rs.TABLE_FILE).read_text().startswith("# Robustness over training seeds")
    assert (out / rs.PLOT_FILE).stat().st_size > 1000


def test_bad_input_is_one_line(tmp_path, capsys):
    runs = _study(tmp_path)
    a0, a1 = str(runs[("a", 0)]), str(runs[("a", 1)])
    out = str(tmp_path / "o")
    cases = [
        (["--arm", "A", a0, a0, "--out", out], "same checkpoint"),  # one run counted as two seeds
        (["--arm", "A", a0, "--arm", "B", a0, "--out", out], "same checkpoint"),
        (["--arm", "A", "--out", out], "at least one robustness policy folder"),
        (["--arm", "A", a0, "--arm", "A", a1, "--out", out], "labelled alike"),
        (["--arm", "A", str(tmp_path / "missing"), "--out", out], "not a directory"),
        (["--arm", "A", str(tmp_path), "--out", out], "no condition here"),
    ]
    for args, message in cases:
        assert main(["robustness-seeds", *args]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err
    no_base = tmp_path / "no_base"
    _cell(no_base, "camera=3", [1] * 10, "p@x")
    with pytest.raises(UserError, match="no unperturbed cell"):
        rs.load_run(no_base)


def test_same_runs_interval_needs_one_row_per_run_in_both():
    from resvla.eval.compare import seed_interval

    with pytest.raises(ValueError, match="one row per run"):
        seed_interval(np.ones((3, 4)), np.ones((2, 4)), same_runs=True)


def test_an_unfinished_cell_is_left_out_and_named(tmp_path, capsys):
    a = _run(tmp_path, "a", {"none": [1] * 10, "camera=3": [0] * 10, "light=3": [1] * 3})
    (a / "light=3" / "summary.json").unlink()  # still running: 3 of its 10 episodes in
    b = _run(tmp_path, "b", {"none": [1] * 10, "camera=3": [0] * 10, "light=3": [1] * 10})
    result = rs.table({"A": [rs.load_run(a)], "B": [rs.load_run(b)]})
    assert [r["condition"] for r in result["rows"]] == ["none", "camera=3"] and result["left_out"] == ["light=3"]
    assert "light=3: no summary.json (still running, or stopped): left out" in capsys.readouterr().err
    (a / "none" / "summary.json").unlink()
    with pytest.raises(UserError, match="unperturbed cell is not finished"):
        rs.load_run(a)
