"""ALOHA's training recipes (`resvla train --recipe aloha`; resvla/train/recipes.py says how recipes apply).

* `aloha`: the release's bimanual settings, action chunk 8 all executed, NFE 4, 40 000 steps (the paper's
  appendix).
* `aloha-frozen-cpu`: what learned transfer-cube on the 2-core CPU (docs/aloha.md, 2026-12-22): the frozen
  EfficientNet-Lite0 + MiniLM backbone with its feature cache (only the heads train, so a step costs the
  heads alone), the top and both wrist cameras at 96 px, chunk 50 with 25 executed (1 s planned, re-planned
  every 0.5 s at 50 Hz; ACT plans 100), a small network and lr 1e-3 with a 300-step warm-up. Its cosine
  schedule runs over 8 000 steps; the measured rates were read at checkpoints along it.
"""

from resvla.recipe import PAPER_OPTIM, Recipe

ALOHA_CAMERAS = '["observation.images.top","observation.images.left_wrist","observation.images.right_wrist"]'

RECIPES: dict[str, Recipe] = {
    "aloha": Recipe(
        "the release's bimanual (ALOHA) settings: chunk 8 (all executed), NFE 4, the paper's optimizer, 40k steps",
        ("policy.chunk_size=8", "policy.n_action_steps=8", "policy.nfe=4", "steps=40000", *PAPER_OPTIM),
    ),
    "aloha-frozen-cpu": Recipe(
        "ALOHA on a CPU: frozen pretrained encoders (feature cache), top + wrist cameras, chunk 50 (25 executed), "
        "lr 1e-3, 8k steps",
        ("policy.backbone.name=frozen", f"image_keys={ALOHA_CAMERAS}", "policy.hidden=128", "policy.heads=4",
         "policy.expert_depth=3", "policy.anchor_depth=2", "policy.backbone.width=64", "policy.chunk_size=50",
         "policy.n_action_steps=25", "optim.lr_heads=1e-3", "optim.lr_backbone=1e-3", "optim.warmup_steps=300",
         "steps=8000"),
    ),
}
