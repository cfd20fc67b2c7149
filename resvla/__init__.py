"""ResVLA: VLA policies that regress a low-frequency intent anchor and refine it
with a residual flow bridge (Zhong et al., ICML 2026)."""

__version__ = "0.1.0"
