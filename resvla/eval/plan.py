"""The episodes of an evaluation: those wanted (on the fixed evaluation seeds), less those already in
`OUT/episodes.jsonl` (a resume), and that file itself (one fsynced JSON line per finished episode).

A resume extends a file only when every record's settings (SETTING_KEYS) are this evaluation's: a file
of another evaluation is refused, naming what differs, before anything runs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from resvla.common.jsonl import JsonlWriter, read_jsonl
from resvla.envs import episode_seed
from resvla.errors import UserError

EPISODES_FILE = "episodes.jsonl"
# A record's settings, everything that changes an episode besides its task and seed: a rerun into the
# same directory must match them, or the file would mix two evaluations. "instructions" is the digest of
# the language perturbation's instructions file (its content: a file edited between runs is another one);
# "render" how the frames were drawn (EnvSettings.render; records from before it read as the protocol's).
SETTING_KEYS = ("policy", "nfe", "camera", "paraphrase", "max_steps", "perturb", "instructions", "render")


@dataclass(frozen=True)
class Episode:
    task: str
    index: int  # 0 … episodes_per_task−1 within this run
    seed: int


@dataclass
class EvalPlan:
    tasks: list[str]
    wanted: list[Episode]
    records: list[dict]  # episodes.jsonl as found (this run's records are appended)
    pending: list[Episode]  # what is left to run
    settings: dict  # what every record of this evaluation holds (SETTING_KEYS)
    out: Path | None


def plan_episodes(tasks: Sequence[str], episodes_per_task: int, settings: dict, *, seed_offset: int = 0,
                  out: Path | None = None) -> EvalPlan:
    """Episodes on the evaluation seeds; with `out`, those in its episodes.jsonl are done (a resume),
    and a file from another evaluation (other settings) is refused."""
    wanted = [Episode(t, i, episode_seed(t, "eval", seed_offset + i)) for t in tasks
              for i in range(episodes_per_task)]
    records = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        records = load_records(out / EPISODES_FILE)
        ours = {k: settings.get(k) for k in SETTING_KEYS}  # a key older records lack reads as None
        for r in records:
            differ = [k for k in SETTING_KEYS if not _same_setting(k, r.get(k), ours[k])]
            if differ:
                said = "; ".join(f"{k}: {r.get(k)!r} there, {ours[k]!r} here" for k in differ)
                raise UserError(f"{out / EPISODES_FILE} holds another evaluation ({said}); choose another --out "
                                "(nothing was run)")
    done = {(r["task"], r["seed"]) for r in records}
    pending = [ep for ep in wanted if (ep.task, ep.seed) not in done]
    return EvalPlan(list(tasks), wanted, records, pending, settings, out)


def _same_setting(key: str, theirs, ours) -> bool:
    if key == "policy" and isinstance(theirs, str) and isinstance(ours, str):
        return weights_key(theirs) == weights_key(ours)
    if key == "render":
        return (theirs or "protocol") == (ours or "protocol")
    return theirs == ours


def weights_key(policy_id: str) -> str:
    """What identifies a policy id's weights: its digest ("000020@ab12…" and "base@ab12…" are one policy,
    however its folder was named); an id without one ("expert") is its own key."""
    return policy_id.rpartition("@")[2] if "@" in policy_id else policy_id


def load_records(path: Path) -> list[dict]:
    """Episodes in `path`; a torn last line (a killed run) is cut off the file."""
    return read_jsonl(path, repair=True)


class EpisodeLog:
    """One fsynced JSON line per finished episode (nowhere without an output directory)."""

    def __init__(self, path: Path | None):
        self.writer = JsonlWriter(path, durable=True) if path else None

    def write(self, rec: dict) -> None:
        if self.writer:
            self.writer.write(rec)

    def close(self) -> None:
        if self.writer:
            self.writer.close()
