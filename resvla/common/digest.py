"""Content digests: the identity of weights, checkpoints and datasets."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

_BLOCK = 1 << 20


def update_with_file(h, path: str | Path) -> None:
    """Feed the bytes of `path` to hash `h`, a block at a time (weights can be GBs)."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_BLOCK), b""):
            h.update(block)


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of one file's content."""
    h = hashlib.sha256()
    update_with_file(h, path)
    return h.hexdigest()


def files_sha256(paths: Iterable[str | Path]) -> bytes:
    """sha256 over the sha256 of each file in `paths`, in the given order."""
    h = hashlib.sha256()
    for path in paths:
        h.update(bytes.fromhex(file_sha256(path)))
    return h.digest()


def short_digest(path: str | Path) -> str:
    """12 hex digits of a file's sha256: the id of a checkpoint's weights in logs and results."""
    return file_sha256(path)[:12]


def weights_id(checkpoint_dir: str | Path, weights_file: str = "model.safetensors") -> str:
    """The policy id of a checkpoint, "NAME@DIGEST": the folder that really holds its weights file (through
    symlinks, so a run directory and its `checkpoints/last` give their step, `000020@…`) and 12 hex digits
    of the file. `resvla eval` records it and `resvla serve` announces it, so the two name one checkpoint
    alike; resumes compare the digest alone (`resvla.eval.plan.weights_key`)."""
    path = (Path(checkpoint_dir) / weights_file).resolve()
    return f"{path.parent.name}@{short_digest(path)}"
