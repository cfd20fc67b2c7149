"""Policy configuration: the variants (policy/variants.py), the two ResVLA presets, every knob.

    variant          source of the flow           what is learned
    resvla           N(anchor(c), σ²)             intent anchor (low-pass DCT) + residual bridge
    pi0              N(0, I)                      flow from noise (π0 / openpi)
    regression       —                            the chunk itself, one deterministic pass
    anchor-only      —                            the low-pass anchor alone, executed (ablation)
    resvla-fullband  N(μ(c), σ²), μ full-band     ResVLA without the DCT split (ablation; old name cocos)
    mip              —                            MIP: a pass at t = 0, then one at t* from its output

`make_config(variant, preset, **overrides)` resolves a preset into explicit values;
the resolved config (not the preset name) is what a checkpoint records and what
runs, so the preset table below is the single place presets are defined.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from resvla.config import ConfigError, from_dict
from resvla.errors import UserError
from resvla.policy.lookup import CONFIG_FILE
from resvla.policy.variants import VARIANTS, resolve


@dataclass
class TinyBackboneConfig:
    """Trains from scratch on a CPU: strided-conv patch encoder + hashed-word text embedding."""

    conv_channels: tuple[int, ...] = (32, 64, 96)  # one stride-2 conv each, then a stride-2 conv to `width`
    vocab_size: int = 2048  # words are hashed into this many buckets (no tokenizer to ship)
    # Words read (the rest is cut, with a warning). LIBERO-Plus / LIBERO-PRO rewrites run past 60 words and
    # reasoning templates put ~17 words before the instruction: at the old 16 the object and goal words of a
    # rewritten instruction never reached the policy. Checkpoints keep the value they were trained with.
    max_text_tokens: int = 128


@dataclass
class FrozenBackboneConfig:
    """Frozen ImageNet EfficientNet-Lite0 spatial features + MiniLM-L6 sentence embedding."""

    feature_cache: bool = True  # precompute frozen features once per dataset (no image augmentation then)
    image_resolution: int = 96  # input side length for EfficientNet
    feature_map: Literal["stride16", "head"] = "stride16"  # stride16: 112-d tokens (6×6 at 96 px); head: 1280-d (3×3)


@dataclass
class QwenBackboneConfig:
    """Qwen2.5-VL / Qwen3-VL through transformers."""

    model: str = ""  # local directory or hub id
    tune: Literal["frozen", "lora", "full"] = "lora"
    lora_rank: int = 16
    lora_alpha: int = 32
    anchor_layers: tuple[int, ...] = ()  # hidden-state layers the anchor reads (empty: a default split)
    expert_layers: tuple[int, ...] = ()  # hidden-state layers the flow expert reads
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    gradient_checkpointing: bool = False
    # Image area bounds for Qwen's resize (0: the model's preprocessor_config.json; Qwen3-VL's
    # min 256² turns a 96 px camera into 64 tokens, Qwen2.5-VL's min 56² into 9).
    min_pixels: int = 0
    max_pixels: int = 0


@dataclass
class BackboneConfig:
    name: Literal["tiny", "frozen", "qwen-vl"] = "tiny"
    width: int = 128  # condition-token width handed to the heads
    tiny: TinyBackboneConfig = field(default_factory=TinyBackboneConfig)
    frozen: FrozenBackboneConfig = field(default_factory=FrozenBackboneConfig)
    qwen: QwenBackboneConfig = field(default_factory=QwenBackboneConfig)


@dataclass
class PolicyConfig:
    variant: str = "resvla"  # a row of policy/variants.py (VARIANTS); an old name (ALIASES) is mapped
    preset: str = "paper"  # informational once resolved: which preset the values came from

    # Features.
    action_dim: int = 4
    state_dim: int = 4  # 0: no proprio state
    image_keys: tuple[str, ...] = ()  # e.g. ("observation.images.corner2",); empty: state-only
    image_size: tuple[int, int] = (96, 96)  # (H, W) the backbone sees; inputs are resized to it
    chunk_size: int = 16  # T, the action horizon predicted at once
    n_action_steps: int = 8  # executed from each chunk before re-planning
    # Per-feature normalization: "mean_std", "quantile" (q01/q99 → [-1, 1]) or "identity". A dimension
    # constant in the training data (std 0, or q01 = q99) passes through unchanged.
    normalization: dict[str, str] = field(
        default_factory=lambda: {"observation.state": "mean_std", "action": "mean_std"}
    )
    quantile_clip: bool = False  # quantile features: clip the normalized values to [-1, 1] (the release)
    # The leak check's blind arm (docs/libero.md): when set, the policy reads this fixed string in place of
    # every instruction, in training and at inference. If such a policy scores as well as the one that reads
    # the instructions, the observation (not the language) tells it what to do. The frozen backbone's feature
    # cache holds image features only (the instruction is embedded at forward time), so a blind arm may use it.
    instruction: str | None = None

    # Networks (shared by every variant).
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    hidden: int = 128  # width of the anchor and the expert
    heads: int = 4
    expert_depth: int = 4
    anchor_depth: int = 2
    anchor_queries: int = 8  # learnable intent queries (the release uses 32)
    dropout: float = 0.0  # the paper calls p = 0.1 its standard rate (Fig. 5a)
    # Variants with an intent anchor: `separate` modules (nn/anchor.py with `anchor_depth` blocks, then
    # nn/expert.py with `expert_depth`), or the release's `single_stack` (nn/single_stack.py): one stack
    # of `expert_depth` blocks whose first int(expert_depth · anchor_fraction) run the intent queries
    # (the anchor stage; `anchor_depth` is then unused) and the rest the action tokens (the flow stage).
    architecture: Literal["separate", "single_stack"] = "separate"
    anchor_fraction: float = 0.85  # single_stack: the anchor stage's share of the blocks (release: 0.85 LIBERO, 0.5 OXE)

    # Flow matching (pi0 and resvla). Convention: t=0 source, t=1 data.
    time_sampler: Literal["uniform", "beta"] = "uniform"  # beta: t = 1 − Beta(1.5, 1)
    nfe: int = 4  # default Euler steps at inference
    # Training: each sample's loss is taken K times over, with a fresh t and ε each (the release's
    # repeated diffusion steps; the condition is encoded once). 1: once.
    repeated_diffusion_steps: int = 1

    # ResVLA only.
    source_sigma: float = 0.1  # std of the source around the anchor (in training; resvla-fullband too)
    inference_sigma: float | None = None  # std of the source when sampling; None: source_sigma
    cutoff: Literal["fixed", "energy", "learned"] = "fixed"
    cutoff_k: int = 3  # fixed: modes kept; energy: resolved from data; learned: ignored
    energy_fraction: float = 0.95  # energy: keep the smallest k holding this share of spectral energy
    gumbel_tau: float = 1.0  # learned cutoff: Gumbel-softmax temperature
    anchor_loss: Literal["time", "dct"] = "time"  # where the anchor's squared error is measured
    anchor_weight: float = 1.0  # λ_sem
    adaptive_anchor_weight: bool = False  # release: fm + 0.25·(fm/anchor).detach()·anchor
    detach_anchor: bool = True  # stop the flow loss's gradient into the anchor (release: False)

    # mip only: the time of its second pass, t* (MIP's `t_two_step`); None for every other variant.
    mip_t_star: float | None = None

    def __post_init__(self):
        self.variant = resolve(self.variant)
        validate(self)


def validate(cfg: PolicyConfig) -> None:
    def bad(msg):
        raise ConfigError(msg)

    if cfg.variant not in VARIANTS:
        bad(f"unknown variant {cfg.variant!r}; choose {', '.join(VARIANTS)}")
    if cfg.action_dim < 1:
        bad(f"action_dim must be ≥ 1, got {cfg.action_dim}")
    if cfg.state_dim < 0:
        bad(f"state_dim must be ≥ 0, got {cfg.state_dim}")
    if cfg.chunk_size < 1 or not 1 <= cfg.n_action_steps <= cfg.chunk_size:
        bad(f"need 1 ≤ n_action_steps ({cfg.n_action_steps}) ≤ chunk_size ({cfg.chunk_size})")
    if cfg.nfe < 1:
        bad(f"nfe must be ≥ 1, got {cfg.nfe}")
    # Sizes: positive, and bounded, so that a hostile or mistyped config.json fails here, before the
    # policy is built (a hidden of 16384 over 64 blocks would allocate tens of GB first).
    limits = {"hidden": (1, 8192), "heads": (1, 256), "expert_depth": (1, 128), "anchor_depth": (1, 128),
              "anchor_queries": (1, 4096), "chunk_size": (1, 4096), "action_dim": (1, 4096),
              "state_dim": (0, 1 << 16), "nfe": (1, 10_000), "cutoff_k": (0, 4096),
              "repeated_diffusion_steps": (1, 64)}
    for name, (lo, hi) in limits.items():
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            bad(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    bb = cfg.backbone
    if isinstance(bb.width, bool) or not isinstance(bb.width, int) or not 1 <= bb.width <= 16384:
        bad(f"backbone.width must be an integer in [1, 16384], got {bb.width!r}")
    tiny = bb.tiny
    if not tiny.conv_channels or len(tiny.conv_channels) > 16 or not all(
            isinstance(c, int) and 1 <= c <= 4096 for c in tiny.conv_channels):
        bad(f"backbone.tiny.conv_channels must be 1 to 16 integers in [1, 4096], got {tiny.conv_channels!r}")
    if not 1 <= tiny.vocab_size <= 1 << 20 or not 1 <= tiny.max_text_tokens <= 4096:
        bad(f"backbone.tiny vocab_size must be in [1, 2**20] and max_text_tokens in [1, 4096], got "
            f"{tiny.vocab_size}, {tiny.max_text_tokens}")
    if len(cfg.image_size) != 2 or not all(isinstance(s, int) and 1 <= s <= 4096 for s in cfg.image_size):
        bad(f"image_size must be two integers in [1, 4096], got {cfg.image_size!r}")
    if not 0 <= cfg.dropout < 1:
        bad(f"dropout must be in [0, 1), got {cfg.dropout}")
    # The heads' parameters grow as depth × hidden²; ~12 hidden² per transformer block.
    heads_params = 12 * cfg.hidden**2 * (cfg.expert_depth + cfg.anchor_depth)
    if heads_params > 2_000_000_000:
        bad(f"hidden={cfg.hidden} with expert_depth={cfg.expert_depth} and anchor_depth={cfg.anchor_depth} makes "
            f"about {heads_params / 1e9:.0f}e9 parameters in the heads (limit 2e9)")
    if cfg.hidden % cfg.heads:
        bad(f"hidden ({cfg.hidden}) must be divisible by heads ({cfg.heads})")
    row = VARIANTS[cfg.variant]
    for key in sorted({k for r in VARIANTS.values() for k in r.keys} - set(row.keys)):
        if getattr(cfg, key) != PolicyConfig.__dataclass_fields__[key].default:
            bad(f"{key} applies to {', '.join(v for v, r in VARIANTS.items() if key in r.keys)} only, not {cfg.variant}")
    if row.check is not None and (msg := row.check(cfg)) is not None:
        bad(msg)
    if row.anchor:
        if cfg.cutoff in ("fixed", "energy") and not 1 <= cfg.cutoff_k <= cfg.chunk_size:
            bad(f"cutoff_k must be in [1, chunk_size={cfg.chunk_size}], got {cfg.cutoff_k}")
        if not 0 < cfg.energy_fraction <= 1:
            bad(f"energy_fraction must be in (0, 1], got {cfg.energy_fraction}")
    if row.sigma:
        if cfg.source_sigma < 0:
            bad(f"source_sigma must be ≥ 0, got {cfg.source_sigma}")
        if cfg.inference_sigma is not None and not cfg.inference_sigma >= 0:
            bad(f"inference_sigma must be ≥ 0 (or null: source_sigma), got {cfg.inference_sigma}")
    _validate_architecture(cfg, bad)
    for key, mode in cfg.normalization.items():
        if mode not in ("mean_std", "quantile", "identity"):
            bad(f"normalization[{key!r}] must be mean_std, quantile or identity, got {mode!r}")
    for key in cfg.image_keys:
        if not key.startswith("observation.images."):
            bad(f"image key {key!r} must start with 'observation.images.'")


def _validate_architecture(cfg: PolicyConfig, bad) -> None:
    """`architecture` and `anchor_fraction`: checked, and refused where they mean nothing."""
    default = PolicyConfig.__dataclass_fields__["anchor_fraction"].default
    if cfg.architecture not in ("separate", "single_stack"):
        bad(f"architecture must be separate or single_stack, got {cfg.architecture!r}")
    fraction = cfg.anchor_fraction
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0 < fraction < 1:
        bad(f"anchor_fraction must be a number in (0, 1), got {fraction!r}")
    if not VARIANTS[cfg.variant].anchor:
        if cfg.architecture != "separate" or fraction != default:
            bad(f"architecture and anchor_fraction apply to variants with an intent anchor "
                f"({', '.join(v for v, row in VARIANTS.items() if row.anchor)}); {cfg.variant} has none")
        return
    if cfg.architecture == "separate":
        if fraction != default:
            bad(f"anchor_fraction={fraction} applies to architecture=single_stack only (separate: anchor_depth)")
        return
    k = int(cfg.expert_depth * fraction)
    if not 1 <= k < cfg.expert_depth:
        bad(f"single_stack: anchor_fraction={fraction} of expert_depth={cfg.expert_depth} blocks gives {k} anchor "
            f"block(s) and {cfg.expert_depth - k} flow block(s); both stages need at least one")
    if cfg.backbone.name == "qwen-vl":
        for key, blocks in (("anchor_layers", k), ("expert_layers", cfg.expert_depth - k)):
            n = len(getattr(cfg.backbone.qwen, key))
            if n not in (0, 1, blocks):
                bad(f"single_stack: backbone.qwen.{key} lists {n} layers for a stage of {blocks} block(s): "
                    f"list 1 (every block reads it) or {blocks} (block j reads the j-th)")


# Values that differ from the dataclass defaults, per (variant, preset).
# `paper`: the ICML text (Alg. 1). `release`: the authors' released code (4DVLab/ResVLA).
PRESETS: dict[tuple[str, str], dict] = {
    ("resvla", "paper"): dict(
        source_sigma=0.1, cutoff="fixed", cutoff_k=3, anchor_loss="time", anchor_weight=1.0,
        adaptive_anchor_weight=False, detach_anchor=True, time_sampler="uniform", nfe=4,
    ),
    ("resvla", "release"): dict(
        source_sigma=1.0, cutoff="learned", anchor_loss="dct", adaptive_anchor_weight=True,
        detach_anchor=False, time_sampler="beta", nfe=4, repeated_diffusion_steps=2,
    ),
    ("pi0", "default"): dict(time_sampler="beta", nfe=10),
    ("regression", "default"): dict(nfe=1),
    # docs/mechanisms.md. anchor-only: the paper preset's anchor (k = 3) executed as the action.
    ("anchor-only", "default"): dict(cutoff="fixed", cutoff_k=3, anchor_loss="time", anchor_weight=1.0, nfe=1),
    # resvla-fullband: the paper preset with the anchor's band opened to every mode (k = chunk_size, the
    # default 16; pass cutoff_k with another chunk_size).
    ("resvla-fullband", "default"): dict(
        source_sigma=0.1, cutoff="fixed", cutoff_k=16, anchor_loss="time", anchor_weight=1.0,
        adaptive_anchor_weight=False, detach_anchor=True, time_sampler="uniform", nfe=4,
    ),
    # mip: t* = 0.9, the MIP authors' default (`t_two_step` in their mip/config.py).
    ("mip", "default"): dict(mip_t_star=0.9, nfe=1),
}


def presets_for(variant: str) -> list[str]:
    return [p for v, p in PRESETS if v == variant]


def make_config(variant: str = "resvla", preset: str | None = None, **overrides) -> PolicyConfig:
    """Resolve a preset, then apply explicit overrides (nested dicts allowed for `backbone`)."""
    variant = resolve(variant)
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; choose {', '.join(VARIANTS)}")
    preset = preset or VARIANTS[variant].preset
    if (variant, preset) not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} for {variant}; choose {', '.join(presets_for(variant))}")
    values = {**PRESETS[(variant, preset)], **overrides, "variant": variant, "preset": preset}
    if isinstance(values.get("backbone"), BackboneConfig):
        values["backbone"] = dataclasses.asdict(values["backbone"])
    return from_dict(PolicyConfig, values)


def read_config(directory: str | Path) -> PolicyConfig:
    """The PolicyConfig in a checkpoint directory's config.json (what `Policy.save_pretrained` writes),
    bounded and checked like any config; every reader of a checkpoint's config goes through here.
    A missing, unreadable or incompatible file is a one-line UserError naming the file."""
    path = Path(directory) / CONFIG_FILE
    try:
        raw = json.loads(path.read_text())
        if not isinstance(raw, dict):
            raise ConfigError(f"expected a JSON object, got {type(raw).__name__}")
        return from_dict(PolicyConfig, raw)
    except (ConfigError, TypeError, ValueError) as e:  # ValueError: bad JSON, bad UTF-8
        raise UserError(f"{path}: incompatible policy config: {e}") from e
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror or e}") from e
