"""The frozen backbone with the real weights from the wheels: strict loading, ImageNet-sensible
outputs on a shipped photo, sensible sentence embeddings, frozen-ness, checkpoints without
the pretrained weights."""

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

from resvla.errors import UserError
from resvla.nn import frozen
from resvla.policy.config import make_config
from resvla.policy.policy import WEIGHTS_FILE, Policy

torch.set_num_threads(1)

PHOTO = Path(__file__).parent / "testdata" / "grace_hopper.jpg"
MILITARY_UNIFORM = 652  # ImageNet-1k class index
CAMS = ("observation.images.front", "observation.images.wrist")


def photo() -> torch.Tensor:
    return torch.from_numpy(np.array(Image.open(PHOTO).convert("RGB"))).permute(2, 0, 1).float().div(255)[None]


def small_config(**kw):
    return make_config(
        "resvla", action_dim=3, state_dim=2, chunk_size=8, n_action_steps=4, image_keys=CAMS, image_size=(64, 64),
        hidden=32, heads=2, expert_depth=1, anchor_depth=1, anchor_queries=4,
        backbone={"name": "frozen", "width": 32, "frozen": {"image_resolution": 64, **kw}},
    )


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    stats = {"observation.state": {"mean": [0.0, 0.0], "std": [1.0, 1.0]},
             "action": {"mean": [0.0] * 3, "std": [1.0] * 3}}
    return Policy(small_config(), stats)


def batch(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        CAMS[0]: torch.rand(n, 3, 64, 64, generator=g),
        CAMS[1]: torch.rand(n, 3, 64, 64, generator=g),
        "observation.state": torch.randn(n, 2, generator=g),
        "task": ["pick up the red block", "open the drawer", "pick up the red block"][:n],
        "action": torch.randn(n, 8, 3, generator=g),
        "action_is_pad": torch.zeros(n, 8, dtype=torch.bool),
    }


def test_efficientnet_loads_strictly_and_recognizes_the_photo():
    model = frozen.efficientnet_lite0(224)
    state = torch.load(frozen.efficientnet_weights_path(), map_location="cpu", weights_only=True)
    assert set(model.state_dict()) == set(state)  # every weight of the file is used, none left random
    x = (photo() - torch.tensor(frozen.IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(frozen.IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        probs = model(x).softmax(-1)[0]
    assert MILITARY_UNIFORM in probs.topk(5).indices.tolist()
    # Random pixels are not a uniform: the classifier looks at the image, not at a constant.
    with torch.no_grad():
        noise = model(torch.randn(1, 3, 224, 224)).softmax(-1)[0]
    assert probs[MILITARY_UNIFORM] > 10 * noise[MILITARY_UNIFORM]


def test_image_tokens_are_the_trunk_feature_map():
    net = frozen.efficientnet_lite0(96)
    enc = frozen.ImageEncoder("stride16", 96)
    x = photo()
    with torch.no_grad():
        tokens = enc(x)  # resized 224 → 96 inside
        x96 = torch.nn.functional.interpolate(x, size=(96, 96), mode="bilinear", antialias=True, align_corners=False)
        h = net._swish(net._bn0(net._conv_stem((x96 - enc.mean) / enc.std)))
        for block in net._blocks[:11]:
            h = block(h)
        head = frozen.ImageEncoder("head", 96)(x)
    assert tokens.shape == (1, 36, 112) and head.shape == (1, 9, 1280)
    torch.testing.assert_close(tokens, h.flatten(2).transpose(1, 2))
    torch.testing.assert_close(head, net.extract_features((x96 - enc.mean) / enc.std).flatten(2).transpose(1, 2))


def test_minilm_embeddings_rank_paraphrases_above_other_instructions():
    enc = frozen.SentenceEncoder()
    sentences = ["pick up the red block", "grasp the red cube", "open the window",
                 "close the drawer", "shut the drawer", "press the button"]
    with torch.no_grad():
        e = enc(sentences)
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(len(sentences)))
    sim = e @ e.T
    assert sim[0, 1] > sim[0, 2] and sim[0, 1] > sim[0, 5]
    assert sim[3, 4] > sim[3, 2] and sim[3, 4] > sim[3, 5]
    # Batching and padding do not change an embedding.
    with torch.no_grad():
        alone = enc([sentences[2]])
    torch.testing.assert_close(alone[0], e[2], atol=1e-5, rtol=1e-5)


def test_encoders_are_frozen_and_stay_in_eval_mode(policy):
    bb = policy.backbone
    policy.train()
    assert not bb.image_encoder.training and not bb.text_encoder.training and bb.image_proj.training
    assert not any(p.requires_grad for p in [*bb.image_encoder.parameters(), *bb.text_encoder.parameters()])
    before = {k: v.clone() for k, v in bb.image_encoder.state_dict().items()}  # incl. BatchNorm statistics
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-2)
    loss, _ = policy.loss(batch())
    loss.backward()
    assert bb.image_proj[1].weight.grad is not None and bb.image_proj[1].weight.grad.abs().sum() > 0
    opt.step()
    assert all(torch.equal(before[k], v) for k, v in bb.image_encoder.state_dict().items())


def test_condition_tokens(policy):
    b = batch()
    cond = policy.backbone({k: b[k] for k in CAMS}, b["task"], None)
    assert cond.tokens.shape == (3, 2 * 16 + 1, 32) and cond.mask.all()  # 4×4 tokens per 64-px camera + text
    assert torch.isfinite(cond.tokens).all()


def test_precomputed_features_give_the_same_output(policy):
    policy.eval()
    b = batch()
    feats = policy.backbone.precompute({k: b[k] for k in CAMS}, b["task"])
    assert set(feats) == {"front", "wrist"} and feats["front"].dtype == torch.float16
    cached = {k: v for k, v in b.items() if k not in CAMS}
    cached.update({"features." + k: v for k, v in feats.items()})
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    torch.testing.assert_close(policy.sample(cached, generator=g1), policy.sample(b, generator=g2), rtol=0, atol=0)
    bad = dict(cached, **{"features.front": feats["front"][:, :4]})
    with pytest.raises(UserError, match="rebuild"):
        policy.sample(bad)


def test_checkpoint_holds_only_what_trains_and_round_trips(policy, tmp_path):
    policy.eval()
    policy.save_pretrained(tmp_path)
    saved = load_file(str(tmp_path / WEIGHTS_FILE))
    assert not any(k.startswith(("backbone.image_encoder.", "backbone.text_encoder.")) for k in saved)
    assert (tmp_path / WEIGHTS_FILE).stat().st_size < 2_000_000  # the encoders alone are ≈110 MB
    loaded = Policy.from_pretrained(tmp_path)
    b = batch(seed=3)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.testing.assert_close(loaded.sample(b, generator=g1), policy.sample(b, generator=g2), rtol=0, atol=0)

    saved["backbone.pretrained_fingerprint"] = saved["backbone.pretrained_fingerprint"] ^ 1
    save_file(saved, str(tmp_path / WEIGHTS_FILE))
    with pytest.raises(UserError, match="other EfficientNet"):
        Policy.from_pretrained(tmp_path)


def test_trainable_parameters_are_counted_on_the_meta_device():
    # `--match-params` sizes an arm by building it on the meta device; the encoders' load checks once
    # compared a loaded CPU tensor with a meta one there and raised NotImplementedError.
    from resvla.policy.match import trainable_parameters

    cfg = small_config()
    assert trainable_parameters(cfg) == sum(p.numel() for p in Policy(cfg).parameters() if p.requires_grad)
