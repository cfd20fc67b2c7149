"""The options of an evaluation, in two groups: what changes an episode (`EnvOptions`: a resume must
match them, they are settings of every record) and how the episodes are run (`RunOptions`: workers,
output, device; the same episodes whichever is chosen). Each checks its own values when built, with
one-line errors (`resvla.errors.UserError`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from resvla.errors import UserError

POLICY_HOMES = ("auto", "main", "workers")


@dataclass(frozen=True)
class EnvOptions:
    """What changes an episode besides its policy, task and seed index."""

    seed_offset: int = 0  # evaluation seeds from this index on (the same for every policy)
    camera: str | None = None  # for an image policy, the camera replacing its own (a viewpoint test); else the videos'
    paraphrase: bool = False  # a paraphrased instruction per episode (chosen from its seed)
    max_episode_steps: int | None = None  # None: the simulator's
    perturb: str | None = None  # robustness perturbations, "camera=2,light" (resvla.envs.perturb)
    perturb_instructions: str | None = None  # a JSON file of instructions for the language perturbation
    render: str = "protocol"  # how frames are drawn ("simplified": LIBERO's decimated meshes)

    def __post_init__(self):
        if self.seed_offset < 0:
            raise UserError(f"the seed offset must be ≥ 0 (evaluation seeds are numbered from 0), got {self.seed_offset}")
        if self.max_episode_steps is not None and int(self.max_episode_steps) < 1:
            raise UserError(f"max episode steps must be ≥ 1, got {self.max_episode_steps}")


@dataclass(frozen=True)
class RunOptions:
    """How the episodes run and where they go; none of it changes an episode."""

    workers: int = 2  # worker processes (1: in this process)
    envs_per_worker: int = 4  # environments each worker steps in lock-step
    out_dir: str | Path | None = None  # episodes.jsonl, summary.{md,json}, videos/ (a rerun resumes); None: nothing written
    videos: int = 0  # mp4 videos of each task's first `videos` episodes (needs out_dir)
    progress: bool = True
    device: str = "cpu"  # the policy's torch device
    # "workers": a policy copy per worker; "main": one copy, in this process, the workers only step
    # environments (a GPU, a VLM); "auto": main on a CUDA device, else workers
    policy_in: str = "auto"
    compile: str | None = None  # a Policy.compile_inference backend (docs/speed.md)
    token: str | None = None  # a `resvla serve` server's shared token
    allow_backbone: bool = False  # let the checkpoint load the backbone model its config names

    def __post_init__(self):
        if self.workers < 1 or self.envs_per_worker < 1:
            raise UserError("workers and envs per worker must be ≥ 1")
        if self.policy_in not in POLICY_HOMES:
            raise UserError(f"policy_in must be auto, main or workers, got {self.policy_in!r}")
        if self.videos and self.out_dir is None:
            raise UserError("videos need an output directory")

    @property
    def out(self) -> Path | None:
        return Path(self.out_dir) if self.out_dir is not None else None

    @property
    def policy_home(self) -> str:
        """Where the policy runs, "main" or "workers" ("auto" decided by the device)."""
        if self.policy_in == "auto":
            return "main" if str(self.device).startswith("cuda") else "workers"
        return self.policy_in
