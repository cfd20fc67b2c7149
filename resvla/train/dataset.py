"""The training dataset and what it decides for a run: the policy's features (action/state dims, cameras,
image size), an energy cutoff's number of modes, what the loader draws (images, or cached frozen
features), and — under eval.suite=auto — the simulator tasks to evaluate on.

The dataset decides these values, not the config: a value the user set that the dataset contradicts is
refused (refuse_overridden_features), never silently replaced.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from resvla import spectral
from resvla.config import from_dict, to_dict
from resvla.data.chunks import ChunkDataset, ShiftAugment
from resvla.data.reader import read_dataset
from resvla.errors import UserError
from resvla.policy.batch import IMAGE_PREFIX
from resvla.policy.config import PolicyConfig
from resvla.policy.policy import Policy
from resvla.train import config as tc
from resvla.train.features import FeatureCache, WithFeatures, check_cache_settings

ENERGY_CHUNKS = 20_000  # action chunks drawn to resolve an energy cutoff


def wanted_cameras(cfg: tc.TrainConfig) -> tuple[str, ...] | None:
    """Cameras asked for: `image_keys` (top level), else `policy.image_keys`; None: all of the dataset's."""
    if cfg.image_keys is not None:
        return tuple(cfg.image_keys)
    return tuple(cfg.policy.image_keys) or None


def uses_feature_cache(policy_cfg: PolicyConfig) -> bool:
    bb = policy_cfg.backbone
    return bb.name == "frozen" and bb.frozen.feature_cache and bool(policy_cfg.image_keys)


def open_dataset(cfg: tc.TrainConfig, image_keys: tuple[str, ...] | None = None, augment: bool = False,
                 progress: bool | None = None):

    if not cfg.dataset:
        raise UserError("no dataset: pass --dataset DIR (a LeRobotDataset v3 root)")
    dataset = ChunkDataset(cfg.dataset, cfg.policy.chunk_size, image_keys=None if image_keys is None else list(image_keys),
                           augment=ShiftAugment(pad=4) if augment else None, progress=progress)
    if not dataset.stats:
        raise UserError(f"{cfg.dataset} has no meta/stats.json: the policy needs it to normalize")
    return dataset


def training_items(cfg: tc.TrainConfig, policy, progress: bool):
    """What the loader draws from: chunks with (augmented) images, or with cached frozen features."""

    pcfg = policy.config
    if not uses_feature_cache(pcfg):
        augment = bool(pcfg.image_keys) if cfg.augment is None else cfg.augment
        return open_dataset(cfg, pcfg.image_keys, augment=augment and bool(pcfg.image_keys),
                            progress=None if progress else False)
    check_cache_settings(pcfg, bool(cfg.augment))
    frames = open_dataset(cfg, pcfg.image_keys, progress=None if progress else False)
    cache = FeatureCache.build_or_load(frames.root, policy.backbone, frames, progress=progress)
    return WithFeatures(open_dataset(cfg, ()), cache)


def _camera_keys(features: dict) -> list[str]:
    return sorted(k for k, ft in features.items()
                  if k.startswith(IMAGE_PREFIX) and ft.get("dtype") in ("image", "video"))


def _dim(features: dict, key: str) -> int:
    if key not in features:
        return 0
    return int(np.prod(features[key]["shape"]))


def policy_features(cfg: tc.TrainConfig, dataset) -> dict:
    """The policy-config values the dataset decides: action/state dims, cameras, image size."""
    features = dataset.features
    if "action" not in features:
        raise UserError(f"the dataset has no 'action' feature; it has {sorted(features)}")
    cameras = _camera_keys(features)
    wanted = wanted_cameras(cfg)
    keys = tuple(cameras) if wanted is None else wanted
    missing = [k for k in keys if k not in cameras]
    if missing:
        raise UserError(f"camera(s) {missing} are not in the dataset; it has {cameras or 'no cameras'}")
    out = {"action_dim": _dim(features, "action"), "state_dim": _dim(features, "observation.state"),
           "image_keys": keys}
    if keys:
        sizes = {tuple(features[k]["shape"][:2]) for k in keys}
        if len(sizes) > 1:
            raise UserError(f"cameras {list(keys)} have different sizes {sorted(sizes)}; pick some with image_keys=")
        out["image_size"] = next(iter(sizes))
    return out


def refuse_overridden_features(given: PolicyConfig, features: dict, dataset: str) -> None:
    """The dataset decides action_dim, state_dim, cameras and image size; a value the user set to something
    else (not the default) is refused instead of silently replaced."""
    default = PolicyConfig()
    for key, value in features.items():
        mine, dflt = getattr(given, key), getattr(default, key)
        if tuple(np.atleast_1d(mine)) != tuple(np.atleast_1d(value)) and mine != dflt:
            raise UserError(f"policy.{key}={mine!r}, but the dataset {dataset} gives {value!r}; the dataset decides "
                            f"it: drop the override (or pick cameras with image_keys=)")


def with_values(policy: PolicyConfig, **values) -> PolicyConfig:
    """`policy` with these fields replaced (built strictly, as any policy config)."""
    return from_dict(PolicyConfig, {**to_dict(policy), **values})


def resolve_energy_cutoff(policy_cfg: PolicyConfig, dataset, stats: dict, seed: int) -> int:
    """k for `cutoff="energy"`: the smallest number of DCT modes holding `energy_fraction` of the
    spectral energy of the dataset's (normalized) action chunks."""

    normalizer = Policy(policy_cfg, stats).normalizer
    n = len(dataset)
    picks = np.random.default_rng(seed).choice(n, size=min(n, ENERGY_CHUNKS), replace=False)
    chunks = torch.from_numpy(np.stack([dataset.action_chunk(int(i)) for i in picks]))
    return spectral.energy_cutoff(normalizer.normalize("action", chunks.float()), policy_cfg.energy_fraction)


def resolve_eval_suite(cfg: tc.TrainConfig, dataset) -> list[str] | str | None:
    """What periodic evaluation runs: the configured suite, or (auto) the dataset's own simulator tasks."""
    suite = cfg.eval.suite
    if suite in ("none", "") or (cfg.eval.every == 0 and not cfg.eval.at_end):
        return None
    if suite == "auto":
        tasks = dataset_env_tasks(dataset)
        if not tasks:
            print("note: the dataset does not record its simulator tasks; no closed-loop evaluation "
                  "(set eval.suite=mt10 or a task list)", file=sys.stderr)
            return None
        return tasks
    # Simulators (resvla.envs) are imported where used: Meta-World and LIBERO are optional extras.
    from resvla.envs import get_suite

    return get_suite(suite)  # raises a UserError for an unknown name, before training starts


def dataset_env_tasks(dataset) -> list[str]:
    """Task names a dataset was collected on (`resvla collect` records them in meta/info.json under
    "resvla"; after LeRobot's edit tools dropped that block, recovered from the episodes' instructions);
    empty for other datasets."""
    stored = read_dataset(dataset.root)
    tasks = stored.collection_info().get("tasks")
    if not tasks:  # LeRobot's edit tools dropped our block; the episodes' instructions name the tasks
        try:
            from resvla.envs import SIMULATORS  # the metaworld extra
        except ImportError:
            return []
        instructions = stored.episode_tasks()
        recover = (row.tasks_from_instructions for row in SIMULATORS if row.tasks_from_instructions)
        tasks = next((found for f in recover if (found := f(instructions))), [])
    if isinstance(tasks, list) and tasks and all(isinstance(t, str) for t in tasks):
        return list(tasks)
    return []
