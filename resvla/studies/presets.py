"""The experiments' presets: what each named study is (its arms, NFEs, seeds, steps, network).

`Study` holds everything that decides a study's numbers; `ARMS` the policies a study can compare;
`PRESETS` the paper's hypotheses (`resvla experiment PRESET`); `build_study` turns a preset and the
command's options and KEY=VALUE overrides into one `Study`; `load_or_save_study` records it in
OUT/study.json so that a rerun resumes only the same study. Running a study is resvla/studies/experiment.py.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from resvla.errors import UserError
from resvla.policy.variants import VARIANTS
from resvla.train import config as tc

# ---- arms: the policies a study compares ------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    name: str  # directory name
    label: str  # in tables and legends
    variant: str
    preset: str | None
    # Another arm whose trainable parameter count this one's flow expert is sized to (policy/match.py).
    match: str | None = None


ARMS = {
    "resvla-paper": Arm("resvla-paper", "ResVLA (paper)", "resvla", "paper"),
    "resvla-release": Arm("resvla-release", "ResVLA (release)", "resvla", "release"),
    "pi0": Arm("pi0", "π0-style", "pi0", "default"),
    "regression": Arm("regression", "regression", "regression", "default"),
    # π0-style with its expert grown to ResVLA's trainable parameters (within 2 %): more parameters are
    # not what tells the two apart.
    "pi0-matched": Arm("pi0-matched", "π0-style (params = ResVLA)", "pi0", "default", match="resvla-paper"),
    # The ablation and nearest baselines of the mechanisms study (docs/mechanisms.md).
    "anchor-only": Arm("anchor-only", "anchor-only", "anchor-only", "default"),
    "resvla-fullband": Arm("resvla-fullband", "ResVLA full-band", "resvla-fullband", "default"),
    "mip": Arm("mip", "MIP (two-step)", "mip", "default"),
}

# Arms renamed since (old name → name): a study folder begun under the old name resumes, its study.json
# read with the new name and its runs/ and eval/ folders kept under the old one (`_arm_folder`).
OLD_ARM_NAMES = {"cocos": "resvla-fullband"}

# The network every arm of a CPU-sized study shares (same backbone and expert for all
# variants; ResVLA adds its anchor). Measured in docs/experiments.md: the library
# default (hidden 128, 4 expert blocks) costs ~3× more per step on this CPU.
CPU_POLICY = {"hidden": 64, "heads": 4, "expert_depth": 3, "anchor_depth": 2, "backbone": {"width": 64}}


@dataclass
class Study:
    """Everything that decides a study's numbers. Saved to OUT/study.json on the first run."""

    name: str
    suite: str = "mt10"
    arms: tuple[str, ...] = ("resvla-paper", "resvla-release", "pi0", "regression")
    nfes: dict[str, list[int]] = field(default_factory=dict)  # per arm; empty: the arm's own default NFE
    seeds: tuple[int, ...] = (0,)
    demos_per_task: int = 50
    data_seed: int = 0
    full_state: bool = True  # the 39-d Meta-World state (goal included, except in mw-lang)
    camera: str | None = None  # a camera the policy sees (None: state + instruction only)
    image_size: int = 96
    augment: bool = False  # random image shifts (not with the frozen backbone's feature cache)
    steps: int = 5000
    batch_size: int = 128
    lr: float = 1e-3  # heads and the tiny backbone alike: both train from scratch
    eval_every: int = 1000  # periodic evaluation during training (the learning curve)
    eval_episodes: int = 5  # per task, at each periodic evaluation
    final_episodes: int = 20  # per task, for each final (arm, NFE) evaluation
    max_episode_steps: int | None = None  # final evaluation's episode cap (None: the env's, 250)
    policy: dict = field(default_factory=lambda: dict(CPU_POLICY))
    train_overrides: tuple[str, ...] = ()  # extra `resvla train` KEY=VALUE overrides, for every arm
    # Size every arm without an anchor (π0-style, regression, MIP) to the study's ResVLA arm's trainable
    # parameters (within 2 %; policy/match.py decides). False: the shared network as it is, e.g. the
    # quickstart's plain π0-style arm beside its explicit `pi0-matched` twin.
    match_params: bool = True

    def nfes_for(self, arm: str) -> list[int | None]:
        if not VARIANTS[ARMS[arm].variant].flow:
            return [None]  # one deterministic pass: NFE does not apply
        return list(self.nfes.get(arm) or [None])


def as_dict(study: Study) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(study)))


def load_or_save_study(study: Study, out: Path) -> Study:
    """The first run records its study; a rerun into the same OUT must ask for the same one. A key the
    saved study lacks (saved before the key existed) counts as that key's default."""
    path = out / "study.json"
    if path.exists():
        mine = as_dict(study)
        saved = _renamed_arms({**as_dict(Study(name=study.name)), **json.loads(path.read_text())})
        diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
        if diff:
            raise UserError(f"{out} holds a study with other settings ({', '.join(diff)}); "
                            "rerun with the same options to resume, or choose another --out")
        return study
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(as_dict(study), indent=2) + "\n")
    return study


def _renamed_arms(saved: dict) -> dict:
    """A saved study's arms (and NFE keys) under today's arm names (OLD_ARM_NAMES)."""
    return {**saved, "arms": [OLD_ARM_NAMES.get(a, a) for a in saved["arms"]],
            "nfes": {OLD_ARM_NAMES.get(a, a): n for a, n in saved["nfes"].items()}}


# ---- presets ----------------------------------------------------------------------------------

ALL_ARMS = ("resvla-paper", "resvla-release", "pi0", "regression")
PRESETS: dict[str, dict] = {
    # H2 (learning): the anchored source is closer to the data, so ResVLA learns in fewer steps.
    "h2-learning": dict(suite="mt10", arms=ALL_ARMS, steps=10_000, eval_every=1000, eval_episodes=10,
                        final_episodes=20),
    # H2 (inference): a short residual bridge needs few Euler steps; π0's long one needs many.
    "h2-inference": dict(suite="mt10", arms=ALL_ARMS, steps=10_000, eval_every=2500, eval_episodes=5,
                         final_episodes=20, nfes={a: [1, 2, 4, 10] for a in ALL_ARMS}),
    # H1 (language): in mw-lang only the instruction names the goal (chance: 1 / candidates). The
    # candidate goals are only visible, not in the state: the policy sees the corner2 camera through
    # the frozen pretrained backbone (features cached once per dataset, so steps cost about what
    # state-only steps do).
    "h1-lang": dict(suite="mw-lang", arms=ALL_ARMS, steps=10_000, eval_every=2000, eval_episodes=5,
                    final_episodes=20, camera="corner2", image_size=96,
                    policy={**CPU_POLICY, "backbone": {"name": "frozen", "width": 64}}),
}
QUESTIONS = {
    "h2-learning": "Does ResVLA reach a given success in fewer training steps than π0-style flow and regression?",
    "h2-inference": "Does ResVLA keep its success at NFE 1, and how does latency per chunk grow with NFE?",
    "h1-lang": "Does the policy follow the instruction when the scene alone cannot tell which goal is meant?",
}


# ---- a study from a preset, the command's options and its overrides ---------------------------

# Keys a study sets from its own options: an override naming one is refused with what to use instead.
STUDY_KEYS = {
    "dataset": "the study collects its own data (--out)", "out": "the runs go under --out",
    "steps": "use --steps", "batch_size": "use --batch-size", "seed": "the study's seeds (--seeds N)",
    "eval.suite": "use --suite", "policy.variant": "the arms choose the variant",
    "policy.preset": "the arms choose the preset",
}


def flat(prefix: str, values: dict) -> list[str]:
    """{"hidden": 64, "backbone": {"width": 64}} → ["policy.hidden=64", "policy.backbone.width=64"]."""
    out = []
    for k, v in values.items():
        out += flat(f"{prefix}{k}.", v) if isinstance(v, dict) else [f"{prefix}{k}={json.dumps(v)}"]
    return out


def study_overrides(items, command: str, policy: dict | None = None) -> tuple[dict, tuple[str, ...]]:
    """A study command's KEY=VALUE overrides, in `resvla train`'s names (policy.hidden=64, optim.lr_heads=3e-4,
    ...), checked through the real config loader on top of the study's network `policy`: the policy.* ones
    as a nested dict for `Study.policy` (merged into the study's own), the others for `Study.train_overrides`.
    The old short policy names (hidden=64) are still read, with a deprecation note."""
    base = flat("policy.", CPU_POLICY if policy is None else policy)
    items = tc.dotted_overrides(list(items), command, base=base, reserved=STUDY_KEYS)
    nested: dict = {}
    train: list[str] = []
    for item in items:
        key, text = item.split("=", 1)
        if not key.startswith("policy."):
            train.append(item)
            continue
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node = nested
        *parents, leaf = key.removeprefix("policy.").split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return nested, tuple(train)


def merged(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def build_study(preset: str, seeds: int, steps: int | None = None, episodes_per_task: int | None = None,
                batch_size: int | None = None, final_episodes: int | None = None,
                eval_every: int | None = None, suite: str | None = None, overrides=()) -> Study:
    if preset not in PRESETS:
        raise UserError(f"unknown experiment preset {preset!r}; choose {', '.join(PRESETS)}")
    values = dict(PRESETS[preset])
    if suite is not None:
        from resvla.envs import get_suite

        get_suite(suite)  # an unknown name fails now, before any work
        values["suite"] = suite
    if steps is not None:
        values["steps"] = steps
        values["eval_every"] = eval_every or max(1, steps // 10 if preset == "h2-learning" else steps // 4)
    if eval_every is not None:
        values["eval_every"] = eval_every
    if episodes_per_task is not None:
        values["demos_per_task"] = episodes_per_task
    if batch_size is not None:
        values["batch_size"] = batch_size
    if final_episodes is not None:
        values["final_episodes"] = final_episodes
    if seeds < 1:
        raise UserError(f"--seeds must be ≥ 1, got {seeds}")
    values["arms"] = tuple(values["arms"])
    if overrides:
        policy, train = study_overrides(overrides, "experiment", values.get("policy", CPU_POLICY))
        values["policy"] = merged(values.get("policy", CPU_POLICY), policy)
        values["train_overrides"] = (*values.get("train_overrides", ()), *train)
    return Study(name=preset, seeds=tuple(range(seeds)), **values)
