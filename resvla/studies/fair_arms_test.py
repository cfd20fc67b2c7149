"""The parameter-matched π0-style arm and the per-arm table (parameters, expert, time sampler)."""

from resvla.policy.match import trainable_parameters
from resvla.studies import experiment as ex
from resvla.studies import presets
from resvla.studies.report import arms_table


def test_the_pi0_matched_arm_has_resvlas_trainable_parameters_within_two_percent(tmp_path):
    study = presets.Study(name="fair", arms=("resvla-paper", "pi0", "pi0-matched"), match_params=False)  # as the quickstart
    cfgs = {arm: ex.train_config(study, arm, 0, tmp_path / "no-data-yet", tmp_path / arm).policy
            for arm in study.arms}
    n = {arm: trainable_parameters(c) for arm, c in cfgs.items()}
    assert abs(n["pi0-matched"] - n["resvla-paper"]) <= 0.02 * n["resvla-paper"]
    assert n["pi0"] < 0.9 * n["resvla-paper"]
    assert cfgs["pi0-matched"].variant == "pi0" and cfgs["pi0-matched"].time_sampler == cfgs["pi0"].time_sampler


def test_the_arms_table_shows_parameters_and_time_sampler(tmp_path):
    from resvla.policy.config import make_config
    from resvla.policy.policy import Policy

    rows = []
    for arm, variant in (("resvla-paper", "resvla"), ("pi0", "pi0"), ("regression", "regression")):
        Policy(make_config(variant, hidden=32, heads=2, backbone={"width": 32})).save_pretrained(tmp_path / arm)
        rows.append({"arm": arm, "label": presets.ARMS[arm].label, "variant": variant, **ex.arm_info(tmp_path / arm)})
    table = arms_table(rows + rows[:1])  # an arm at several NFE appears once
    assert table.count("ResVLA (paper)") == 1
    assert "| uniform |" in table and "| beta |" in table and "| – |" in table  # regression: no flow
    assert f"{rows[1]['params']:,}" in table


def test_every_study_matches_its_arms_without_an_anchor_by_default(tmp_path):
    """experiment presets and the mechanisms study: π0-style, regression and MIP sized to ResVLA (paper);
    the anchor variants (release preset, resvla-fullband, anchor-only) keep the shared network."""
    from resvla.studies import mechanisms

    studies = [presets.build_study("h2-learning", 1), *mechanisms.build_studies(mechanisms.Settings(seeds=1)).values()]
    for study in studies:
        assert study.match_params
        n = {arm: trainable_parameters(ex.train_config(study, arm, 0, tmp_path / "none", tmp_path / arm).policy)
             for arm in study.arms}
        for arm in study.arms:
            ref = ex.match_reference(study, arm)
            if presets.ARMS[arm].variant in ("pi0", "regression", "mip"):
                assert ref == "resvla-paper" and abs(n[arm] - n[ref]) <= 0.02 * n[ref], (study.name, arm)
            else:
                assert ref is None
    plain = presets.Study(name="plain", arms=("resvla-paper", "pi0"), match_params=False)
    assert ex.match_reference(plain, "pi0") is None
    # Without a paper-preset arm, the study's other arm of the reference variant (policy/match.py's REFERENCE).
    release = presets.Study(name="release", arms=("pi0", "resvla-fullband", "resvla-release"))
    assert ex.match_reference(release, "pi0") == "resvla-release"
    assert ex.match_reference(presets.Study(name="none", arms=("pi0", "regression")), "pi0") is None
    lines = ex.parameter_lines(studies[0], tmp_path / "none", tmp_path)
    assert len(lines) == len(studies[0].arms) and "(not matched)" in lines[0]
    assert "vs ResVLA (paper)" in lines[2] and "3 × 64 →" in lines[2]  # pi0: both counts and how


def test_a_study_saved_before_match_params_existed_still_resumes(tmp_path):
    import json

    study = presets.Study(name="old")
    presets.load_or_save_study(study, tmp_path)
    saved = json.loads((tmp_path / "study.json").read_text())
    del saved["match_params"]
    (tmp_path / "study.json").write_text(json.dumps(saved))
    presets.load_or_save_study(study, tmp_path)  # the default: same study
    import pytest

    from resvla.errors import UserError
    with pytest.raises(UserError, match="match_params"):
        presets.load_or_save_study(presets.Study(name="old", match_params=False), tmp_path)
