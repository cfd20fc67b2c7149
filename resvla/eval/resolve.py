"""Names → what an evaluation runs: the tasks of a suite name, and the policy (a checkpoint or run
directory, a hub id, "expert", a ws:// server, or a `Policy` object) → what the workers load, an id that
changes whenever the weights do, its config, and the env settings it needs (a policy that cannot fit the
envs is refused here, before any episode)."""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from resvla.common.digest import weights_id
from resvla.envs import EnvSettings, get_suite, simulator_for
from resvla.envs.perturb import parse as parse_perturb
from resvla.envs.perturb.language import load_instructions
from resvla.envs.protocol import common_max_episode_steps
from resvla.errors import UserError
from resvla.eval.options import EnvOptions
from resvla.policy.lookup import CONFIG_FILE, WEIGHTS_FILE, resolve_policy_dir

EXPERT = "expert"


def resolve_tasks(tasks: str | Sequence[str]) -> tuple[str, list[str]]:
    """A suite name ("mt10"), a task name, a comma list or a list of task names → (the suite's name, its
    tasks: order kept, duplicates dropped)."""
    suite = tasks if isinstance(tasks, str) else ",".join(tasks)
    return suite, get_suite(suite)


def _policy_digest(policy) -> str:
    h = hashlib.sha256()
    for name, t in policy.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def _resolve_checkpoint(path: Path) -> Path:
    """A checkpoint directory from a checkpoint, `checkpoints/`, a training run directory, or a hub id."""
    from resvla.policy.hub import is_repo_id

    if not path.exists() and not is_repo_id(str(path)):
        raise UserError(f"--policy {path}: no such directory (give a checkpoint, a run directory, a hub id "
                        "org/name, or 'expert')")
    return resolve_policy_dir(path).resolve()


def _load_config(directory: Path):
    from resvla.policy.config import read_config

    if not (directory / CONFIG_FILE).is_file() or not (directory / WEIGHTS_FILE).is_file():
        raise UserError(f"--policy {directory}: not 'expert' and not a checkpoint "
                        f"(a directory with {CONFIG_FILE} and {WEIGHTS_FILE})")
    return read_config(directory)


@dataclass
class ResolvedPolicy:
    """What the workers load, an id that changes whenever the weights do (a resume must not
    mix two models), and the policy's config (None: the scripted expert)."""

    policy_id: str
    config: Any
    nfe: int | None = None  # the flow's Euler steps (None: the expert)
    policy_dir: str | None = None  # a checkpoint directory the workers load
    server: str | None = None  # or the ws:// address of a server they connect to
    in_memory: Any = None  # or this process's own Policy (workers=1)
    path: str | None = None  # where the policy came from, for the summary
    tmp: tempfile.TemporaryDirectory | None = None  # an in-memory policy saved for the workers
    allow_backbone: bool = False  # the checkpoint may load the backbone model its config names

    def close(self) -> None:
        if self.tmp is not None:
            self.tmp.cleanup()
            self.tmp = None


def resolve_policy(policy, *, nfe: int | None = None, workers: int = 1, token: str | None = None) -> ResolvedPolicy:
    """A checkpoint (or run) directory, "expert", a ws:// server address, or a `Policy` object →
    what the workers load. Close the result (an in-memory policy may be saved to a temporary dir)."""
    if isinstance(policy, (str, Path)) and str(policy) == EXPERT:
        return ResolvedPolicy(EXPERT, None)
    if isinstance(policy, str) and policy.startswith(("ws://", "wss://")):
        from resvla.serve.remote import RemotePolicy  # torch and the websocket client

        with RemotePolicy(policy, token=token) as remote:  # each worker opens its own connection
            cfg, policy_id = remote.config, str(remote.metadata.get("policy_id", policy))
        if nfe is not None and int(nfe) != cfg.nfe:
            raise UserError(f"the server samples with nfe={cfg.nfe}; restart it with --nfe {nfe}")
        resolved = ResolvedPolicy(policy_id, cfg, server=policy, path=policy)
    elif isinstance(policy, (str, Path)):
        policy_dir = _resolve_checkpoint(Path(policy))
        resolved = ResolvedPolicy(weights_id(policy_dir), _load_config(policy_dir), policy_dir=str(policy_dir),
                                  path=str(policy_dir))
    else:  # an in-memory Policy (the training loop, the quickstart)
        resolved = ResolvedPolicy(f"in-memory@{_policy_digest(policy)}", policy.config)
        if workers > 1:
            resolved.tmp = tempfile.TemporaryDirectory(prefix="resvla-eval-")
            policy.save_pretrained(resolved.tmp.name)
            resolved.policy_dir = resolved.tmp.name
            resolved.allow_backbone = True  # the caller's own policy, already loaded here
        else:
            resolved.in_memory = policy
    resolved.nfe = resolved.config.nfe if nfe is None else int(nfe)
    if resolved.nfe < 1:
        resolved.close()
        raise UserError(f"nfe must be ≥ 1, got {resolved.nfe}")
    return resolved


def env_settings_for(resolved: ResolvedPolicy, tasks: Sequence[str], env: EnvOptions | None = None,
                     videos: int = 0) -> EnvSettings:
    """The settings the envs of `tasks` need for this policy under `env` (UserError when it cannot fit)."""
    env = env or EnvOptions()
    simulator = simulator_for(",".join(tasks))
    cfg = resolved.config
    if cfg is not None and cfg.action_dim != len(simulator.action_names):
        raise UserError(f"the policy acts in {cfg.action_dim} dimensions; {simulator.name} takes "
                        f"{len(simulator.action_names)} ({', '.join(simulator.action_names)})")
    settings = simulator.settings_for(cfg, env.camera, videos)
    _check_images(simulator, cfg, settings, env.camera)
    settings = settings.replace(paraphrase=env.paraphrase, max_episode_steps=env.max_episode_steps,
                                perturb=env.perturb or "", perturb_instructions=env.perturb_instructions,
                                render=env.render).check_render(simulator)
    if env.perturb_instructions is not None:
        if not any(axis == "language" and severity > 0 for axis, severity in parse_perturb(settings.perturb)):
            raise UserError(f"instructions file {env.perturb_instructions}: it is read only by the language "
                            "perturbation; add language=1 (or more) to --perturb, or drop --instructions")
        load_instructions(env.perturb_instructions)  # a bad file fails here, once, not in every worker
    return settings.replace(max_episode_steps=common_max_episode_steps(simulator, tasks, settings))


def _check_images(simulator, cfg, settings: EnvSettings, camera: str | None) -> None:
    """Every image the policy reads is one the envs give (or, with --camera, the one camera standing in for the
    policy's one): refused here, before any episode, rather than at a worker's first observation."""
    if cfg is None or not cfg.image_keys:
        return
    given = [simulator.image_key(c) for c in settings.cameras]
    if camera is not None and len(cfg.image_keys) == 1 and len(given) == 1:
        return  # a viewpoint test: the policy's camera is replaced
    missing = [k for k in cfg.image_keys if k not in given]
    if not given:
        raise UserError(f"the policy reads {', '.join(missing)}; {simulator.name} envs give no images")
    if missing:
        raise UserError(f"the policy reads {', '.join(missing)}; {simulator.name} envs give {', '.join(given)}")


def instructions_digest(path: str | None) -> str | None:
    """12 hex digits naming an instructions file's content (None: no file)."""
    if path is None:
        return None
    table = load_instructions(path)
    return hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:12]


def trained_render(policy_dir: str | None) -> tuple[str, str] | None:
    """(render, dataset) of the frames a checkpoint was trained on, when it can tell: its
    training/state.json names the dataset (as given to `resvla train`, tried from here and beside the run
    directory) and the dataset's record (`read_resvla_meta`) says how `resvla collect` drew it (absent: the
    protocol's frames). None when the checkpoint or the dataset cannot say (an exported checkpoint, a moved dataset)."""
    from resvla.data.reader import read_resvla_meta

    if policy_dir is None:
        return None
    ckpt = Path(policy_dir)
    try:
        dataset = json.loads((ckpt / "training" / "state.json").read_text())["config"]["dataset"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(dataset, str):
        return None
    for root in (Path(dataset), ckpt.parent.parent.parent / dataset):  # RUN/checkpoints/NAME → beside RUN
        try:  # meta/resvla.json, or an older dataset's info.json block; not a dataset here: try the next
            meta = read_resvla_meta(root)
        except UserError:
            continue
        return str(meta.get("render", "protocol")), dataset
    return None


def render_warning(resolved: ResolvedPolicy, render: str) -> str | None:
    """One line when the evaluation draws frames another way than the policy's training data (a policy
    trained on simplified renders, evaluated on the protocol's: a real but different number)."""
    if resolved.config is None or not resolved.config.image_keys:
        return None  # the frames do not reach the policy
    found = trained_render(resolved.policy_dir)
    if found is None or found[0] == render:
        return None
    trained, dataset = found
    return (f"eval: the policy was trained on {trained} renders ({dataset}); this evaluation draws {render} "
            f"frames (--render {trained} to match; the gap is a measurement of its own)")


def seen_camera(resolved: ResolvedPolicy, settings: EnvSettings) -> str | None:
    """The camera counts as a setting only when the policy looks through it (not for videos)."""
    return settings.camera if resolved.config is not None and resolved.config.image_keys else None
