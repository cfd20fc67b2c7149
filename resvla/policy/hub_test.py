"""Hub ids through the standard Hugging Face cache layout, built by the test: nothing is downloaded."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from resvla.errors import UserError
from resvla.policy import hub
from resvla.policy.config import make_config
from resvla.policy.policy import Policy

pytest.importorskip("huggingface_hub")
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def cache_repo(cache: Path, kind: str, repo_id: str, src: Path) -> Path:
    """What huggingface_hub leaves after a download: {kind}s--org--name/refs/main → snapshots/<commit>/."""
    repo = cache / f"{kind}s--{repo_id.replace('/', '--')}"
    snap = repo / "snapshots" / COMMIT
    shutil.copytree(src, snap)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(COMMIT)
    return snap


@pytest.fixture
def offline(tmp_path, monkeypatch):
    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot"))
    return cache


def tiny() -> Policy:
    torch.manual_seed(0)
    cfg = make_config("pi0", image_keys=(), state_dim=3, action_dim=2, hidden=16, heads=2, expert_depth=1,
                      anchor_depth=1, anchor_queries=2, chunk_size=4, n_action_steps=2)
    return Policy(cfg).eval()


def test_policy_from_a_hub_id_in_the_cache(offline, tmp_path):
    policy = tiny()
    policy.save_pretrained(tmp_path / "ckpt")
    snap = cache_repo(offline, "model", "org/tiny-policy", tmp_path / "ckpt")
    assert hub.local_path("org/tiny-policy") == snap
    loaded = Policy.from_pretrained("org/tiny-policy")
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)
    with pytest.raises(UserError, match="not in the Hugging Face cache.*HF_HUB_OFFLINE") as e:
        Policy.from_pretrained("org/missing")
    assert "\n" not in str(e.value)
    with pytest.raises(UserError, match="is not a policy checkpoint"):  # a plain missing folder, as before
        Policy.from_pretrained(tmp_path / "nowhere")


def test_dataset_from_a_hub_id_in_either_cache(offline, tmp_path):
    from resvla.data.chunks import ChunkDataset
    from resvla.data.reader import read_dataset
    from resvla.data.writer_test import write_tiny

    write_tiny(tmp_path / "ds")
    snap = cache_repo(offline, "dataset", "org/tiny-data", tmp_path / "ds")
    assert read_dataset("org/tiny-data").root == snap
    assert ChunkDataset("org/tiny-data", chunk_size=4).root == snap  # what `resvla train --dataset org/name` opens
    shutil.copytree(tmp_path / "ds", tmp_path / "lerobot" / "org" / "local-data")  # LeRobot's own cache folder
    assert read_dataset("org/local-data").root == tmp_path / "lerobot" / "org" / "local-data"
    with pytest.raises(UserError, match="dataset repo org/none is not in the Hugging Face cache"):
        read_dataset("org/none")


def test_push_to_hub_uploads_the_checkpoint(monkeypatch, tmp_path):
    import huggingface_hub

    calls = {}

    class FakeApi:
        def __init__(self, token=None):
            calls["token"] = token

        def create_repo(self, repo_id, **kw):
            calls["create"] = (repo_id, kw)

        def upload_folder(self, repo_id, folder_path, **kw):
            calls["files"] = sorted(p.name for p in Path(folder_path).iterdir())
            shutil.copytree(folder_path, tmp_path / "uploaded")
            return "https://huggingface.co/org/p/commit/abc"

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    policy = tiny()
    assert hub.push_to_hub(policy, "org/p", token="t") == "https://huggingface.co/org/p/commit/abc"
    assert calls["files"] == ["README.md", "config.json", "model.safetensors"]
    assert calls["create"][0] == "org/p" and calls["create"][1]["exist_ok"]
    again = Policy.from_pretrained(tmp_path / "uploaded")
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(again.state_dict()[k], v)
    with pytest.raises(UserError, match="not a hub repo id"):
        hub.push_to_hub(policy, "../escape")


def test_every_command_resolves_a_hub_id_the_same_way(offline, tmp_path, capsys):
    """eval/robustness (resolve_policy), serve and analyze (Policy.from_pretrained), train/analyze/bench
    (read_dataset) and convert-v21 take `org/name` through one resolver, with one message when offline and
    not cached."""
    from resvla.data.reader import read_dataset
    from resvla.data.writer_test import write_tiny
    from resvla.eval.resolve import resolve_policy
    from resvla.policy.lookup import resolve_policy_dir

    tiny().save_pretrained(tmp_path / "ckpt")
    snap = cache_repo(offline, "model", "org/tiny-policy", tmp_path / "ckpt")
    assert resolve_policy_dir("org/tiny-policy") == snap
    resolved = resolve_policy("org/tiny-policy")  # what `resvla eval --policy org/tiny-policy` opens
    try:
        assert resolved.policy_dir == str(snap.resolve()) and resolved.config.action_dim == 2
    finally:
        resolved.close()

    def message(call) -> str:
        with pytest.raises(UserError) as e:
            call()
        assert "\n" not in str(e.value)
        return str(e.value)

    model = f"org/missing is not a folder, and the model repo org/missing is not in the Hugging Face cache " \
            f"({offline}); HF_HUB_OFFLINE is set, so it is not downloaded"
    assert message(lambda: resolve_policy("org/missing")) == model
    assert message(lambda: Policy.from_pretrained("org/missing")) == model
    assert message(lambda: resolve_policy_dir("org/missing")) == model
    assert message(lambda: read_dataset("org/missing")) == model.replace("model repo", "dataset repo")
    # a path that is no hub id is still a missing folder, said as before
    assert "no such directory" in message(lambda: resolve_policy(str(tmp_path / "nowhere")))
    write_tiny(tmp_path / "ds")
    cache_repo(offline, "dataset", "org/tiny-data", tmp_path / "ds")
    from resvla.cli import main

    # convert-v21 finds its SRC the same way (a v3.0 dataset here, so it is refused as one, having been found)
    assert main(["convert-v21", "org/tiny-data", "--out", str(tmp_path / "v30"), "--no-progress"]) == 2
    assert "LeRobot v3.0 dataset, not v2.1" in capsys.readouterr().err
