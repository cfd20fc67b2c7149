"""ResVLA: VLA policies that regress a low-frequency intent anchor and refine it
with a residual flow bridge (Zhong et al., ICML 2026)."""

import os

# Headless MuJoCo needs a GL backend chosen before mujoco is first imported; any
# resvla import comes first, so library users get it as CLI users do.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
