"""The benchmark runs end to end on a tiny network and emits every JSON field and table row."""

import argparse
import json
import math

import pytest
import torch

from resvla import cli
from resvla.bench import policies as bench
from resvla.data.chunks import ChunkDataset
from resvla.errors import UserError

torch.set_num_threads(1)
TINY = ["policy.hidden=32", "policy.heads=2", "policy.expert_depth=1", "policy.anchor_depth=1",
        "policy.anchor_queries=2", "policy.backbone.width=32"]


def test_synthetic_dataset_is_a_real_lerobot_dataset(tmp_path):
    root = bench.build_dataset(tmp_path / "ds", episodes=3, length=20, state_dim=6, image_size=16)
    ds = ChunkDataset(root, 8)
    assert len(ds) == 60 and ds.num_episodes == 3 and ds.image_keys == [bench.CAMERA]
    item = ds[19]
    assert item["observation.state"].shape == (6,) and item["action"].shape == (8, 4)
    assert item["action_is_pad"].tolist() == [False] + [True] * 7  # last frame of episode 0
    assert item[bench.CAMERA].shape == (3, 16, 16)


def test_bench_cli_writes_json_with_every_variant_nfe_and_batch(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["bench", "--json", str(out), "--nfe", "1,3", "--batch", "1,4", "--repeats", "2", "--warmup", "1",
            "--train-batch", "8", "--train-steps", "4", "--no-progress", *TINY]
    assert cli.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["threads"] == 1 and result["policy_overrides"] == TINY
    lat = result["latency"]
    names = [bench.arm_name(*arm) for arm in bench.ARMS]
    assert "resvla-release-single0.85" in names
    for name in names:
        mine = [r for r in lat if r["policy"] == name]
        want = {(None, 1), (None, 4)} if name == "regression" else {(n, b) for n in (1, 3) for b in (1, 4)}
        assert {(r["nfe"], r["batch"]) for r in mine} == want
        for r in mine:
            assert r["ms_median"] > 0 and r["ms_p90"] >= r["ms_median"] * 0.999
            assert abs(r["ms_per_chunk"] - r["ms_median"] / r["batch"]) < 1e-9
    assert [r["policy"] for r in result["train"]] == names
    for r in result["train"]:
        assert r["batch_size"] == 8 and r["step_ms"] > 0 and 0 <= r["data_share"] < 1
        assert abs(r["samples_per_s"] - 8000 / r["step_ms"]) < 1e-6 and r["params"] == result["params"][r["policy"]]
        assert 0 < r["trainable_params"] <= r["params"]
        assert r["steps_total"] >= 6 and all(math.isfinite(r[k]) for k in ("loss_first", "loss_last"))
        assert r["architecture"] == ("single_stack" if "single" in r["policy"] else "separate")
    text = capsys.readouterr().out
    assert "Latency per action chunk" in text and "Training step" in text
    assert all(f"| {name} |" in text for name in names)


def test_overrides_are_train_names_and_the_old_short_ones_are_deprecated(capsys):
    assert bench.policy_overrides(TINY) == TINY
    assert bench.policy_overrides(["hidden=32", "heads=2"]) == ["policy.hidden=32", "policy.heads=2"]
    assert "hidden= is deprecated, write policy.hidden=" in capsys.readouterr().err
    for bad, match in [(["batch_size=8"], "policy.\\* overrides only"), (["policy.variant=pi0"], "arms"),
                       (["policy.hiden=3"], "hiden")]:
        with pytest.raises(UserError, match=match):
            bench.policy_overrides(bad)


def test_more_integration_steps_do_more_work(tmp_path):
    """NFE 8 does 8 expert passes, NFE 1 one: each NFE gets its latency row, and the call it times counts more
    than twice the FLOPs at NFE 8 (counted, not timed: a timing assertion fails on a loaded machine, and the
    benchmark's table is where speed is read)."""
    root = bench.build_dataset(tmp_path / "ds", episodes=2, length=20)
    ds = ChunkDataset(root, 16)
    policy = bench.make_policy("pi0", "default", ds, TINY)
    rows = bench.latency_rows(policy, "pi0", ds, [1, 8], [1], repeats=2, warmup=1)
    assert [r["nfe"] for r in rows] == [1, 8] and all(r["ms_median"] > 0 for r in rows)
    batch = bench.first_batch(ds, 1)
    flops = {nfe: bench.count_flops(lambda n=nfe: policy.sample(batch, nfe=n)) for nfe in (1, 8)}
    assert flops[8] > 2 * flops[1] > 0


def test_compile_adds_interleaved_compiled_arms_for_latency_only(tmp_path):
    result = bench.run_bench(nfes=[1, 2], batches=[1], repeats=2, warmup=1, train_batch=4, train_window=2,
                             train_windows=1, overrides=TINY, arms=(("resvla", "paper"), ("pi0", "default")),
                             progress=False, compile=("trace",), work=tmp_path)
    assert result["compile"] == ["trace"] and result["train_compile"] is False
    names = {r["policy"] for r in result["latency"]}
    assert names == {"resvla-paper", "pi0", "resvla-paper+trace", "pi0+trace"}
    for r in result["latency"]:
        assert r["compiled"] == r["policy"].endswith("+trace") and r["ms_median"] > 0
        if r["compiled"]:  # FLOPs of the same call, counted on the eager arm
            twin = next(x for x in result["latency"] if x["policy"] == r["policy"].removesuffix("+trace")
                        and (x["nfe"], x["batch"]) == (r["nfe"], r["batch"]))
            assert r["flops"] == twin["flops"] > 0
    assert [r["policy"] for r in result["train"]] == ["resvla-paper", "pi0"]
    assert "| resvla-paper+trace |" in bench.markdown(result)


@pytest.mark.slow
def test_train_compile_adds_a_compiled_training_arm(tmp_path):
    """torch.compile of the heads (inductor: a C++ build, ≈30 s): its own row, the eager arm's FLOPs."""
    result = bench.run_bench(nfes=[1], batches=[1], repeats=1, warmup=0, train_batch=4, train_window=2,
                             train_windows=1, overrides=TINY, arms=(("pi0", "default"),), progress=False,
                             train_compile=True, work=tmp_path)
    rows = {r["policy"]: r for r in result["train"]}
    assert set(rows) == {"pi0", "pi0+compile"} and result["train_compile"] is True
    assert rows["pi0+compile"]["compiled"] and not rows["pi0"]["compiled"]
    assert rows["pi0+compile"]["flops"] == rows["pi0"]["flops"] > 0 and rows["pi0+compile"]["step_ms"] > 0
    assert "| pi0+compile |" in bench.markdown(result)


def test_compile_backends_are_checked_on_the_command_line():
    assert bench._backends("inductor,trace,inductor") == ["inductor", "trace"]
    for bad in ("", "tensorrt", "trace,jit", "policy.hidden=64"):
        with pytest.raises(argparse.ArgumentTypeError, match="trace, inductor"):
            bench._backends(bad)
