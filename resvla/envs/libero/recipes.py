"""LIBERO's training recipes (`resvla train --recipe libero`; resvla/train/recipes.py says how recipes
apply and where the shared optimizer values come from).

* action chunk 8 and NFE 4 at inference: the release's settings (its OXE chunk is 16); 30 000 steps: the
  LIBERO table's caption ("co-trained on all four task suites from scratch for 30k training steps");
* LIBERO's cameras as `lerobot-eval --env.type=libero`, its lerobot/libero datasets and `resvla collect
  --suite libero_*` name them (`observation.images.image`: agent view, `observation.images.image2`: wrist; a
  dataset from before that names the wrist `observation.images.wrist_image`: `image_keys=` it), 8-D state and 7-D delta
  actions in [-1, 1] (those two come from the dataset's features, not from a key), and 5 actions of
  each chunk executed before re-planning (openpi's LIBERO client, `replan_steps=5`).
* `libero-frozen-cpu`: LIBERO from pixels on a CPU, the recipe that learned ALOHA's transfer-cube here
  (resvla/envs/aloha/recipes.py) with LIBERO's policy shape: the frozen EfficientNet-Lite0 + MiniLM backbone
  with its feature cache (only the heads train), both cameras read at the 128 px `resvla collect
  --image-size 128` records (8×8 tokens each, not resized down), the 8-D proprio state, chunk 8 with 5
  executed, the small network and lr 1e-3 of `libero-privileged-cpu`, 3 000 steps.
"""

from resvla.recipe import PAPER_OPTIM, Recipe

LIBERO_CAMERAS = '["observation.images.image","observation.images.image2"]'

# The LIBERO protocol's policy shape: chunk 8, 5 executed per chunk, NFE 4, both cameras.
LIBERO_POLICY = ("policy.chunk_size=8", "policy.n_action_steps=5", "policy.nfe=4", f"image_keys={LIBERO_CAMERAS}")

RECIPES: dict[str, Recipe] = {
    "libero": Recipe(
        "the paper's LIBERO settings: chunk 8 (5 executed), NFE 4, both cameras, the paper's optimizer, 30k steps",
        (*LIBERO_POLICY, "steps=30000", *PAPER_OPTIM),
    ),
    "libero-privileged-cpu": Recipe(
        "LIBERO on a CPU from the privileged state (no camera): a small network, chunk 8 (5 executed), lr 1e-3",
        ("image_keys=[]", "policy.hidden=128", "policy.heads=4", "policy.expert_depth=3", "policy.anchor_depth=2",
         "policy.backbone.width=64", "policy.chunk_size=8", "policy.n_action_steps=5", "optim.lr_heads=1e-3",
         "optim.lr_backbone=1e-3", "optim.warmup_steps=200"),
    ),
    "libero-frozen-cpu": Recipe(
        "LIBERO from pixels on a CPU: frozen pretrained encoders (feature cache), both cameras at 128 px, "
        "chunk 8 (5 executed), a small network, lr 1e-3, 3k steps",
        ("policy.backbone.name=frozen", "policy.backbone.frozen.image_resolution=128", f"image_keys={LIBERO_CAMERAS}",
         "policy.hidden=128", "policy.heads=4", "policy.expert_depth=3", "policy.anchor_depth=2",
         "policy.backbone.width=64", "policy.chunk_size=8", "policy.n_action_steps=5", "optim.lr_heads=1e-3",
         "optim.lr_backbone=1e-3", "optim.warmup_steps=200", "steps=3000"),
    ),
    "libero-qwen-gpu": Recipe(
        "the paper's LIBERO training: `libero` with the Qwen3-VL-2B backbone (LoRA), bf16, on CUDA GPUs",
        (*LIBERO_POLICY, "steps=30000", *PAPER_OPTIM, "optim.min_lr_ratio=0",
         "policy.backbone.name=qwen-vl", "policy.backbone.qwen.model=Qwen/Qwen3-VL-2B-Instruct",
         "policy.backbone.qwen.tune=lora",
         "policy.backbone.width=512", "policy.hidden=512", "policy.heads=8", "batch_size=128",
         "precision=bf16", "device=cuda"),
        runs_here=False,
    ),
}
