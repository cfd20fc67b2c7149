"""The feature cache on a real dataset on disk with the real frozen encoders: built once,
hit afterwards, rebuilt when the data or the encoder setting changes, and equal to the
features computed from the images."""

import json
import threading

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from resvla.config import ConfigError
from resvla.data.chunks import ChunkDataset
from resvla.data.writer_test import CAM, make_episodes, write_tiny
from resvla.policy.config import make_config
from resvla.policy.policy import Policy
from resvla.train.features import FeatureCache, WithFeatures, check_cache_settings, dataset_fingerprint

torch.set_num_threads(1)


def config(**frozen):
    return make_config(
        "resvla", action_dim=4, state_dim=4, chunk_size=4, n_action_steps=2, image_keys=(CAM,), image_size=(32, 32),
        hidden=32, heads=2, expert_depth=1, anchor_depth=1, anchor_queries=4,
        backbone={"name": "frozen", "width": 32, "frozen": {"image_resolution": 64, **frozen}},
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("feat") / "ds"
    write_tiny(root, make_episodes(n_episodes=2, length=10))
    return root


@pytest.fixture(scope="module")
def policy(dataset):
    torch.manual_seed(0)
    return Policy(config(), ChunkDataset(dataset, 4).stats)


def test_cache_is_built_then_hit_then_rebuilt_when_stale(dataset, policy, tmp_path):
    frames = ChunkDataset(dataset, 4)
    first = FeatureCache.build_or_load(dataset, policy.backbone, frames, cache_dir=tmp_path, batch_size=8, progress=False)
    assert first.built and len(first) == 20 and first.names == ["cam"]
    assert first[0]["cam"].shape == (16, 112) and first[0]["cam"].dtype == torch.float16
    again = FeatureCache.build_or_load(dataset, policy.backbone, frames, cache_dir=tmp_path, progress=False)
    assert not again.built and again.key == first.key
    torch.testing.assert_close(again.tensors["cam"], first.tensors["cam"], rtol=0, atol=0)

    # Another encoder setting: another key, built beside the first.
    other = Policy(config(feature_map="head"), frames.stats)
    head = FeatureCache.build_or_load(dataset, other.backbone, frames, cache_dir=tmp_path, progress=False)
    assert head.built and head.key != first.key and head[0]["cam"].shape == (4, 1280)
    assert not FeatureCache.build_or_load(dataset, policy.backbone, frames, cache_dir=tmp_path, progress=False).built

    # One frame's pixels change (same paths, same frame count): the content hash notices.
    changed = tmp_path / "changed"
    episodes = make_episodes(n_episodes=2, length=10)
    write_tiny(changed, episodes)
    before = dataset_fingerprint(changed)
    c1 = FeatureCache.build_or_load(changed, policy.backbone, ChunkDataset(changed, 4), cache_dir=tmp_path, progress=False)
    episodes[1][CAM][3] = 255 - episodes[1][CAM][3]
    write_tiny(changed, episodes)
    assert dataset_fingerprint(changed) != before
    c2 = FeatureCache.build_or_load(changed, policy.backbone, ChunkDataset(changed, 4), cache_dir=tmp_path, progress=False)
    assert c2.built and c2.key != c1.key and c2.path == c1.path  # rebuilt in place
    assert torch.equal(c2.tensors["cam"][:13], c1.tensors["cam"][:13])
    assert not torch.equal(c2.tensors["cam"][13], c1.tensors["cam"][13])
    meta = json.loads((c2.path / "meta.json").read_text())
    assert meta["key"] == c2.key and meta["num_frames"] == 20


def test_a_second_build_of_the_same_cache_waits_and_loads_it(dataset, policy, tmp_path, capsys):
    """Two trainings started at once on one new dataset: the second waits for the first's build, then loads it
    (before the lock both computed every frame). The first build pauses on its first frame until the second has
    asked."""
    building, asked = threading.Event(), threading.Event()
    frames = ChunkDataset(dataset, 4)

    class Paused(torch.utils.data.Dataset):
        def __len__(self):
            return len(frames)

        def __getitem__(self, i):
            if i == 0:
                building.set()  # the first holds the lock now
                asked.wait(5)
            return frames[i]

    built = {}

    def build(name, source):
        built[name] = FeatureCache.build_or_load(dataset, policy.backbone, source, cache_dir=tmp_path, batch_size=8,
                                                 progress=False).built

    first = threading.Thread(target=build, args=("first", Paused()))
    first.start()
    assert building.wait(30)
    second = threading.Thread(target=build, args=("second", frames))
    second.start()
    second.join(1.0)  # without the lock it has built its own copy by now
    asked.set()
    first.join(30)
    second.join(30)
    assert built == {"first": True, "second": False}
    assert "another process is building it; waiting for it" in capsys.readouterr().err


def test_cached_items_train_like_images(dataset, policy, tmp_path):
    frames = ChunkDataset(dataset, 4)
    cache = FeatureCache.build_or_load(dataset, policy.backbone, frames, cache_dir=tmp_path, progress=False)
    cached = WithFeatures(ChunkDataset(dataset, 4, image_keys=[]), cache)
    assert cached.stats is frames.stats or cached.stats.keys() == frames.stats.keys()
    assert cached.num_episodes == 2 and cached.fps == frames.fps
    item = cached[7]
    assert CAM not in item and item["features.cam"].dtype == torch.float16

    policy.eval()
    live_batch = next(iter(DataLoader(frames, batch_size=20)))
    cached_batch = next(iter(DataLoader(cached, batch_size=20)))
    assert CAM not in cached_batch and cached_batch["task"] == live_batch["task"]
    torch.manual_seed(3)
    live_loss, _ = policy.loss(live_batch)
    torch.manual_seed(3)
    cached_loss, _ = policy.loss(cached_batch)
    torch.testing.assert_close(cached_loss, live_loss, rtol=1e-5, atol=1e-6)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    np.testing.assert_allclose(policy.sample(cached_batch, generator=g1).numpy(),
                               policy.sample(live_batch, generator=g2).numpy(), rtol=1e-5, atol=1e-6)


def test_augmentation_and_caching_exclude_each_other():
    with pytest.raises(ConfigError, match="exclude each other"):
        check_cache_settings(config(), augment=True)
    check_cache_settings(config(), augment=False)
    check_cache_settings(config(feature_cache=False), augment=True)
