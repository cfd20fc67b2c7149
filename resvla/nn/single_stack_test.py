"""The single-stack architecture (`architecture=single_stack`): the anchor is read from the blocks
before the split, the flow stage from those after it; every variant with an anchor trains and samples
with it; its config keys are checked; the default stays the separate modules."""

import math

import pytest
import torch

from resvla.errors import UserError
from resvla.nn.anchor import IntentAnchor
from resvla.nn.backbone import Condition
from resvla.nn.expert import FlowExpert
from resvla.nn.single_stack import SingleStack, per_block, split_point
from resvla.policy.config import make_config
from resvla.policy.match import trainable_parameters
from resvla.policy.policy import Policy

T, D, S, W = 8, 2, 3, 16
INSTRUCTIONS = ["move to the left", "move to the right"]


def config(variant="resvla", preset=None, **kw):
    values = dict(action_dim=D, state_dim=S, chunk_size=T, n_action_steps=4, hidden=W, heads=2, expert_depth=4,
                  anchor_queries=4, backbone={"width": W}, architecture="single_stack", anchor_fraction=0.5)
    if variant == "cocos":
        values["cutoff_k"] = T
    return make_config(variant, preset, **{**values, **kw})


def fixed_batch(n=16, seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    which = torch.randint(len(INSTRUCTIONS), (n,), generator=g)
    s = torch.linspace(0, 1, T)
    smooth = torch.stack([torch.stack([-s, 0.3 * s], -1), torch.stack([s, torch.sin(math.pi * s)], -1)])[which]
    return {"observation.state": torch.randn(n, S, generator=g), "task": [INSTRUCTIONS[i] for i in which],
            "action": smooth + 0.05 * torch.randn(n, T, D, generator=g),
            "action_is_pad": torch.zeros(n, T, dtype=torch.bool)}


def condition(B=3, N=5, layers=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return Condition(torch.randn(B, layers * N, W, generator=g), torch.ones(B, layers * N, dtype=torch.bool),
                     layers=layers)


@pytest.mark.parametrize("variant,preset", [("resvla", "paper"), ("resvla", "release"), ("cocos", None),
                                            ("anchor-only", None)])
def test_single_stack_policy_trains_on_a_fixed_batch_and_samples_chunks(variant, preset):
    torch.manual_seed(0)
    policy = Policy(config(variant, preset))
    assert isinstance(policy.expert, SingleStack) and policy.anchor is None and policy.expert.split == 2
    batch = fixed_batch()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, metrics = policy.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(x) for x in losses)
    assert sum(losses[-5:]) < 0.7 * sum(losses[:5]), losses
    policy.eval()
    obs = {k: v[:3] for k, v in batch.items()}
    for nfe in (1, 4):
        actions, path = policy.sample(obs, nfe=nfe, generator=torch.Generator().manual_seed(0), return_path=True)
        assert actions.shape == (3, T, D) and torch.isfinite(actions).all()
        assert path.shape[1:] == (3, T, D)


def test_the_anchor_is_read_from_the_blocks_before_the_split():
    torch.manual_seed(0)
    stack = SingleStack(config(), context_width=W).eval()
    cond, state = condition(), torch.randn(3, S)
    anchor, _, _, _, memory = stack.anchor_stage(cond, state)
    x, t = torch.randn(3, T, D), torch.full((3,), 0.3)
    v = stack(x, t, cond, memory)
    with torch.no_grad():  # a block after the split: the flow stage changes, the anchor does not
        for p in stack.blocks[stack.split].parameters():
            p.add_(0.5 * torch.randn_like(p))
    anchor_after, *_, memory_after = stack.anchor_stage(cond, state)
    torch.testing.assert_close(anchor_after, anchor, rtol=0, atol=0)
    torch.testing.assert_close(memory_after, memory, rtol=0, atol=0)
    assert (stack(x, t, cond, memory) - v).abs().max() > 1e-4
    with torch.no_grad():  # a block before it: the anchor changes
        for p in stack.blocks[stack.split - 1].parameters():
            p.add_(0.5 * torch.randn_like(p))
    assert (stack.anchor_stage(cond, state)[0] - anchor).abs().max() > 1e-4


def test_the_flow_stage_reads_the_anchor_stages_state_token_output():
    torch.manual_seed(0)
    stack = SingleStack(config(), context_width=W).eval()
    cond = condition()
    x, t = torch.randn(3, T, D), torch.full((3,), 0.3)
    _, _, _, _, memory = stack.anchor_stage(cond, torch.randn(3, S))
    assert memory.shape == (3, 1, W)
    assert (stack(x, t, cond, memory) - stack(x, t, cond, memory + 1.0)).abs().max() > 1e-4
    no_state = SingleStack(config(state_dim=0), context_width=W)
    assert no_state.anchor_stage(cond)[4] is None


def test_detach_anchor_also_detaches_the_state_token_output():
    for detach in (True, False):
        stack = SingleStack(config(detach_anchor=detach), context_width=W)
        memory = stack.anchor_stage(condition(), torch.randn(3, S))[4]
        assert memory.requires_grad is not detach


def test_layer_wise_cross_attention_gives_each_block_its_layer():
    torch.manual_seed(0)
    stack = SingleStack(config(expert_depth=4, anchor_fraction=0.5), context_width=W).eval()
    cond, state = condition(layers=2, N=5), torch.randn(3, S)  # 2 layers for 2 anchor and 2 flow blocks
    pieces = per_block(cond.tokens, cond.mask, 2, 2, "flow")
    torch.testing.assert_close(pieces[1][0], cond.tokens[:, 5:])
    memory = stack.anchor_stage(cond, state)[4]
    x, t = torch.randn(3, T, D), torch.full((3,), 0.3)
    v = stack(x, t, cond, memory)
    # The flow stage's last block reads the second layer: changing it changes the velocity, and only
    # through that block (zeroing that block's cross-attention output projection makes it inert).
    changed = Condition(cond.tokens.clone(), cond.mask, layers=2)
    changed.tokens[:, 5:] += 1.0
    assert (stack(x, t, changed, memory) - v).abs().max() > 1e-4
    with torch.no_grad():
        stack.blocks[3].cross_attn.out_proj.weight.zero_()
        stack.blocks[3].cross_attn.out_proj.bias.zero_()
    torch.testing.assert_close(stack(x, t, changed, memory), stack(x, t, cond, memory))
    with pytest.raises(UserError, match="1 layer or 2"):
        stack(x, t, condition(layers=3), memory)


@pytest.mark.parametrize("overrides,match", [
    (dict(anchor_fraction=1.0), "anchor_fraction must be a number in"),
    (dict(anchor_fraction=0.0), "anchor_fraction must be a number in"),
    (dict(anchor_fraction=0.1), "both stages need at least one"),
    (dict(anchor_fraction=0.3, expert_depth=3), "gives 0 anchor block"),
    (dict(architecture="stacked"), "architecture"),
])
def test_a_bad_fraction_or_architecture_is_a_one_line_error(overrides, match):
    with pytest.raises(UserError, match=match) as info:
        config(**overrides)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("variant", ["pi0", "regression", "mip"])
def test_the_architecture_keys_are_refused_where_they_mean_nothing(variant):
    with pytest.raises(UserError, match="intent anchor"):
        make_config(variant, architecture="single_stack")
    with pytest.raises(UserError, match="intent anchor"):
        make_config(variant, anchor_fraction=0.5)
    with pytest.raises(UserError, match="single_stack only"):
        make_config("resvla", anchor_fraction=0.5)  # separate modules: the fraction means nothing
    with pytest.raises(UserError, match="backbone.qwen.anchor_layers lists 2"):
        config(backbone={"name": "qwen-vl", "qwen": {"anchor_layers": [1, 2], "model": "x"}}, expert_depth=6)


def test_the_default_is_the_separate_modules():
    cfg = make_config("resvla")
    assert (cfg.architecture, cfg.anchor_fraction) == ("separate", 0.85)
    policy = Policy(make_config("resvla", hidden=W, heads=2, backbone={"width": W}))
    assert isinstance(policy.anchor, IntentAnchor) and type(policy.expert) is FlowExpert
    assert split_point(36, 0.85) == 30 and split_point(16, 0.5) == 8  # the release's int() rounding


def test_parameters_are_counted_and_a_checkpoint_round_trips(tmp_path):
    cfg = config("resvla", "release")
    policy = Policy(cfg)
    assert trainable_parameters(cfg) == sum(p.numel() for p in policy.parameters() if p.requires_grad)
    policy.save_pretrained(tmp_path)
    loaded = Policy.from_pretrained(tmp_path)
    assert loaded.config.architecture == "single_stack"
    obs = fixed_batch(2)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    torch.testing.assert_close(loaded.sample(obs, generator=g()), policy.eval().sample(obs, generator=g()))
