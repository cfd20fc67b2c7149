"""The policy: one `Policy` for ResVLA and its baselines (variants.py holds what tells
them apart), its config and presets, normalization, batch keys, the chunk broker and
checkpoint lookup."""

# `from resvla.policy import Policy` works, but importing the package does not import
# torch: lookup.py serves processes that never need it (the expert's eval workers, 1.5 s each).
__all__ = ["COMPILE_BACKENDS", "Policy", "PolicyConfig", "make_config"]

# Policy.compile_inference's backends (policy/compiled.py), here for command lines that do not import torch.
COMPILE_BACKENDS = ("trace", "inductor")


def __getattr__(name: str):
    if name == "Policy":
        from resvla.policy.policy import Policy

        return Policy
    if name in ("PolicyConfig", "make_config"):
        from resvla.policy import config

        return getattr(config, name)
    raise AttributeError(f"module 'resvla.policy' has no attribute {name!r}")
