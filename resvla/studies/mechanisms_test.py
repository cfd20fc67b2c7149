"""The mechanisms study's plan and its paired-difference report (on made-up rows; the pipeline itself is
experiment.py's, tested in experiment_test.py)."""

import pytest

from resvla.envs.seeds import episode_seed
from resvla.errors import UserError
from resvla.policy.variants import VARIANTS
from resvla.studies import mechanisms
from resvla.studies.presets import ARMS


def row(arm, nfe, k, n=30, seeds=(0.5, 0.5, 0.5)):
    return {"arm": arm, "label": ARMS[arm].label, "variant": ARMS[arm].variant, "nfe": nfe, "success": k / n,
            "ci_low": 0.0, "ci_high": 1.0, "successes": k, "n": n, "seed_success": list(seeds), "ms_per_chunk": 1.0}


def test_every_arm_is_a_variant_and_the_studies_cover_both_suites_and_the_sigma_sweep():
    for arm in mechanisms.MECHANISM_ARMS:
        assert ARMS[arm].variant in VARIANTS
    studies = mechanisms.build_studies(mechanisms.Settings(sigmas=(0.05, 0.3)))
    assert list(studies) == ["clean", "obstacle", "obstacle-sigma0.05", "obstacle-sigma0.3"]
    clean, obstacle = studies["clean"], studies["obstacle"]
    assert clean.suite == "reach-v3" and obstacle.suite == "mw-obstacle/reach-post"
    assert clean.arms == obstacle.arms == mechanisms.MECHANISM_ARMS and clean.seeds == (0, 1, 2)
    assert clean.nfes_for("pi0") == [1, 2, 4, 10] and clean.nfes_for("mip") == [None]
    assert clean.nfes_for("anchor-only") == [None] and clean.nfes_for("resvla-fullband") == [1, 2, 4, 10]
    sweep = studies["obstacle-sigma0.3"]
    assert sweep.arms == ("resvla-paper",) and sweep.train_overrides == ("policy.source_sigma=0.3",)
    with pytest.raises(UserError, match="unknown arm"):
        mechanisms.build_studies(mechanisms.Settings(arms=("nothing",)))
    old = mechanisms.build_studies(mechanisms.Settings(arms=("resvla-paper", "cocos")))  # the arm's old name
    assert old["clean"].arms == ("resvla-paper", "resvla-fullband")


def write_runs(where, rows, task="t/0", episodes=10):
    """Each row's per-seed final evaluations as `resvla eval` writes them: seed s succeeds on its first
    rate·episodes episodes of the shared evaluation seeds."""
    import json

    from resvla.studies import experiment

    for r in rows:
        for s, rate in enumerate(r["seed_success"]):
            nfe = r["nfe"] if VARIANTS[r["variant"]].flow else None
            d = experiment.eval_dir(where, r["arm"], s, nfe)
            d.mkdir(parents=True)
            (d / "episodes.jsonl").write_text("".join(
                json.dumps({"task": task, "seed": episode_seed(task, "eval", e), "success": e < round(rate * episodes)})
                + "\n"
                for e in range(episodes)))


def test_paired_differences_over_seeds_and_the_summary(tmp_path):
    clean = [row("resvla-paper", 1, 27, seeds=(0.9, 0.9, 0.9)), row("resvla-paper", 4, 28),
             row("pi0", 1, 15, seeds=(0.4, 0.5, 0.6)), row("pi0", 4, 24, seeds=(1.0, 0.0, 1.0)),
             row("regression", None, 26)]
    obstacle = [row("resvla-paper", 1, 10), row("resvla-paper", 4, 12), row("pi0", 1, 9), row("pi0", 4, 20),
                row("regression", None, 3, seeds=(0.1, 0.1, 0.1))]
    write_runs(tmp_path / "clean", clean, "reach-v3")
    write_runs(tmp_path / "obstacle", obstacle, "mw-obstacle/reach-post")
    pairs = mechanisms.paired_differences(clean, [1, 4], mechanisms.eval_runs(tmp_path / "clean", range(3)))
    by = {(p["nfe"], p["b"]): p for p in pairs}
    assert set(by) == {(1, "pi0"), (1, "regression"), (4, "pi0"), (4, "regression")}
    d = by[(1, "pi0")]
    assert d["diff"] == pytest.approx(0.4) and d["seeds"] == [3, 3] and d["separated"] and d["ci_low"] > 0
    assert d["per_seed"] == pytest.approx([0.5, 0.4, 0.3]) and d["seeds_positive"] == 3
    # π0 at NFE 4 scored 1.0, 0.0, 1.0 over seeds: pooled the 30 episodes separate it from ResVLA's 0.5s,
    # over seeds they do not
    d4 = by[(4, "pi0")]
    assert d4["diff"] == pytest.approx(0.5 - 2 / 3) and not d4["separated"] and d4["pooled_ci_high"] > 0
    drops = mechanisms.suite_drops(clean, obstacle, mechanisms.eval_runs(tmp_path / "clean", range(3)),
                                   mechanisms.eval_runs(tmp_path / "obstacle", range(3)))
    reg = next(x for x in drops if x["arm"] == "regression")
    # paired by episode index across suites (their seeds differ: each hashes its task's name)
    assert reg["diff"] == pytest.approx(0.1 - 0.5) and reg["separated"]
    s = mechanisms.Settings(seeds=3)
    results = {"clean": {"study": {"suite": "reach-v3"}, "rows": clean, "wall_s": {"total": 60.0}},
               "obstacle": {"study": {"suite": "mw-obstacle/reach-post"}, "rows": obstacle}}
    report = mechanisms.write_summary(results, s, tmp_path).read_text()
    assert "Obstacle − clean" in report and "+0.40 [" in report and "(3+/0− seeds; pooled [" in report
    assert "## Trainable parameters" in report and "paired hierarchical bootstrap" in report
    assert (tmp_path / "summary.json").exists()
    single = [row("resvla-paper", 1, 9, n=10, seeds=(0.9,)), row("pi0", 1, 5, n=10, seeds=(0.5,))]
    write_runs(tmp_path / "one", single)
    (one,) = mechanisms.paired_differences(single, [1], mechanisms.eval_runs(tmp_path / "one", range(1)))
    assert one["seeds"] == [1, 1] and mechanisms._cell(one).endswith("(one seed)")
