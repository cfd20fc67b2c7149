"""On-disk cache of frozen backbone features: computed once per dataset, then read from memory.

A frozen image encoder gives the same output for a frame on every epoch, so the
training loop can skip it: `FeatureCache.build_or_load` runs `backbone.precompute`
over every frame once and stores the result; `WithFeatures` then hands the training
loop items carrying `features.<name>` (item i = frame i) instead of images.

A cache is valid for exactly one (dataset content, encoder setting). Its key hashes
  * the dataset: every file under its root (path, size, sha256 of the content), hidden
    files excepted — so re-collecting or editing a dataset in place invalidates it;
  * `backbone.cache_identity()`: encoder name, sha256 of its weights, feature map,
    resolutions, cameras, normalization, dtype;
  * CACHE_VERSION, bumped whenever this file's layout or preprocessing changes.
A cache whose key differs is rebuilt, never reused. Layout:
  <cache_dir>/<dataset name>-<12 hex>/meta.json           key and its inputs, frame count
  <cache_dir>/<dataset name>-<12 hex>/features.safetensors  one (frames, ...) tensor per name
where the 12 hex digits hash the dataset's path and the encoder identity, so caches of
different encoder settings live side by side and a changed dataset replaces its own.

A build holds `<cache_dir>/.<dataset name>-<12 hex>.lock`: a second process asking for the same cache meanwhile
says it waits, waits, and loads the finished cache instead of computing it again.

Caching and image augmentation exclude each other (augmented pixels have no cached
features): `check_cache_settings` says so as a ConfigError.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from resvla.common.digest import file_sha256
from resvla.common.heartbeat import Heartbeat, rate_eta
from resvla.common.images import resize_like_policy
from resvla.common.lock import waiting_lock
from resvla.config import ConfigError
from resvla.errors import UserError
from resvla.nn.backbone import FEATURE_PREFIX
from resvla.policy.batch import IMAGE_PREFIX, TASK

CACHE_VERSION = 1
META_FILE = "meta.json"
TENSORS_FILE = "features.safetensors"


def default_cache_dir() -> Path:
    if os.environ.get("RESVLA_CACHE_DIR"):
        return Path(os.environ["RESVLA_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "resvla" / "features"


def check_cache_settings(policy_config, augment: bool) -> None:
    """ConfigError when a run asks for both the feature cache and image augmentation."""
    bb = policy_config.backbone
    if augment and bb.name == "frozen" and bb.frozen.feature_cache and policy_config.image_keys:
        raise ConfigError(
            "image augmentation and the frozen backbone's feature cache exclude each other (cached features "
            "come from unaugmented frames): turn augmentation off, or set policy.backbone.frozen.feature_cache=false"
        )


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 over every non-hidden file under `root`: relative path, size and content."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"dataset {root} does not exist")
    h = hashlib.sha256()
    files = sorted(
        p for p in root.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    for path in files:
        h.update(f"{path.relative_to(root).as_posix()}\0{path.stat().st_size}\0".encode())
        h.update(bytes.fromhex(file_sha256(path)))
    return h.hexdigest()


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


class FeatureCache:
    """Precomputed features of every frame of one dataset, in memory: `cache[i]` → {name: tensor}."""

    def __init__(self, tensors: dict[str, torch.Tensor], path: Path, key: str, built: bool):
        lengths = {len(t) for t in tensors.values()}
        if len(lengths) != 1:
            raise UserError(f"feature cache {path} is inconsistent (frame counts {sorted(lengths)}); delete it")
        self.tensors, self.path, self.key, self.built = tensors, path, key, built
        self.num_frames = lengths.pop()

    @property
    def names(self) -> list[str]:
        return sorted(self.tensors)

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {name: t[index] for name, t in self.tensors.items()}

    @classmethod
    def build_or_load(
        cls,
        dataset_root: str | Path,
        backbone,
        frames: Dataset,
        cache_dir: str | Path | None = None,
        batch_size: int = 64,
        num_workers: int = 0,
        progress: bool = True,
    ) -> FeatureCache:
        """Load the cache of (dataset, backbone setting), or build it from `frames` first.

        `frames`: a map-style dataset whose item i is global frame i of the dataset at
        `dataset_root`, with the backbone's `observation.images.<camera>` (3, H, W) in
        [0, 1] and `task` (a `resvla.data.chunks.ChunkDataset` is one).
        """
        root = Path(dataset_root).resolve()
        identity = backbone.cache_identity()
        key = _hash({"dataset": dataset_fingerprint(root), "encoder": identity, "version": CACHE_VERSION})
        path = Path(cache_dir or default_cache_dir()) / f"{root.name}-{_hash([str(root), identity])[:12]}"
        cached = cls._load(path, key)
        if cached is not None:
            return cached
        # One build per cache at a time: two trainings started at once on one new dataset both built it
        # (measured: 18 min of a core each for 21 619 two-camera LIBERO frames); the second now waits, then loads.
        path.parent.mkdir(parents=True, exist_ok=True)
        with waiting_lock(path.parent / f".{path.name}.lock", on_wait=lambda: print(
                f"feature cache {path}: another process is building it; waiting for it", file=sys.stderr, flush=True)):
            cached = cls._load(path, key)
            if cached is not None:
                return cached
            info = root / "meta" / "info.json"
            if info.is_file():
                total = json.loads(info.read_text()).get("total_frames")
                if total is not None and total != len(frames):
                    raise UserError(f"{root} has {total} frames, but the frame source given has {len(frames)}")
            tensors = cls._compute(backbone, frames, batch_size, num_workers, progress)
            meta = {"key": key, "version": CACHE_VERSION, "dataset": str(root), "encoder": identity,
                    "num_frames": len(frames), "names": sorted(tensors)}
            cls._write(path, tensors, meta)
            return cls(tensors, path, key, built=True)

    @classmethod
    def _load(cls, path: Path, key: str) -> FeatureCache | None:
        try:
            meta = json.loads((path / META_FILE).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        if meta.get("key") != key:
            return None  # stale: the dataset or the encoder setting changed
        try:
            tensors = load_file(str(path / TENSORS_FILE))
        except (FileNotFoundError, OSError):
            return None
        if sorted(tensors) != meta["names"] or any(len(t) != meta["num_frames"] for t in tensors.values()):
            return None
        return cls(tensors, path, key, built=False)

    @staticmethod
    @torch.no_grad()
    def _compute(backbone, frames, batch_size, num_workers, progress) -> dict[str, torch.Tensor]:
        was_training = backbone.training
        backbone.eval()
        device = next(backbone.parameters()).device
        loader = DataLoader(frames, batch_size=batch_size, shuffle=False, num_workers=num_workers)
        parts: dict[str, list[torch.Tensor]] = {}
        beat, done = Heartbeat(bars=progress), 0  # a line a minute where the bar does not show (a log file)
        try:
            for batch in tqdm(loader, desc="caching frozen features", unit="batch", disable=None if progress else True):
                images = {
                    k: resize_like_policy(batch[k].to(device, torch.float32), backbone.image_size)
                    for k in backbone.image_keys if k in batch
                }
                out = backbone.precompute(images, list(batch.get(TASK, [""] * len(next(iter(images.values()))))))
                for name, t in out.items():
                    parts.setdefault(name, []).append(t.cpu())
                done += len(next(iter(out.values())))
                if beat.due():
                    beat.say(f"caching frozen features: {done}/{len(frames)} frames · "
                             f"{rate_eta(done, len(frames), beat.elapsed(), 'frame')}")
        finally:
            backbone.train(was_training)
        if not parts:
            raise UserError("the frame source yielded no frames to cache")
        return {name: torch.cat(ts).contiguous() for name, ts in parts.items()}

    @staticmethod
    def _write(path: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        """Write beside `path`, then swap it in: an interrupted build leaves no half cache."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            save_file(tensors, str(tmp / TENSORS_FILE))
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2))  # last: its presence marks a complete cache
            if path.exists():
                shutil.rmtree(path)
            os.replace(tmp, path)
        except OSError:
            if (path / META_FILE).is_file():  # another process finished the same cache first
                shutil.rmtree(tmp, ignore_errors=True)
                return
            raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


class WithFeatures(Dataset):
    """Items of `dataset` (item i = frame i) with cached `features.<name>` and without images.

    Build `dataset` without images (e.g. `ChunkDataset(root, T, image_keys=[])`) so
    that no frame is decoded at all; any images it does return are dropped here.
    """

    def __init__(self, dataset: Dataset, cache: FeatureCache):
        if len(dataset) != len(cache):
            raise UserError(f"the dataset has {len(dataset)} frames, its feature cache {len(cache)}: rebuild the cache")
        self.dataset, self.cache = dataset, cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        item = {k: v for k, v in self.dataset[index].items() if not k.startswith(IMAGE_PREFIX)}
        for name, t in self.cache[index].items():
            item[FEATURE_PREFIX + name] = t
        return item

    def __getattr__(self, name):
        # stats, features, fps, ... of the wrapped dataset (not called for attributes set in __init__)
        if name in ("dataset", "cache"):
            raise AttributeError(name)
        return getattr(self.dataset, name)
