"""Spectral decomposition of action chunks along time (axis -2 of (..., T, D)).

An orthonormal DCT-II splits a chunk into the semantic subspace S (the lowest k
modes: the smooth intent) and its orthogonal complement E (high-frequency
detail): x = x_S + x_E with ⟨x_S, x_E⟩ = 0 (paper §4, "Frequency Decomposition").

The DCT is a (T, T) matrix built in float64 and cast: it matches
`scipy.fft.dct(norm="ortho")` to ~1e-14 and needs no dependency (measured: ~40 µs for a (32, 50, 14) tensor; `torch-dct`, last
released in 2022, is 4× slower for our sizes).
"""

from __future__ import annotations

import functools
import math

import torch


@functools.lru_cache(maxsize=32)
def _dct_matrix64(n: int) -> torch.Tensor:
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    m = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    m[0] /= math.sqrt(2.0)
    return m


def dct_matrix(n: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Orthonormal DCT-II matrix C (rows are modes): coefficients = C @ x."""
    return _dct_matrix64(n).to(dtype=dtype, device=device)


def _apply(c64: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    # In at least fp32, outside autocast: under bf16 autocast the matmul would run in bf16 (a
    # DCT → IDCT round trip then errs by ~2e-2), and the anchor's low-pass split with it.
    dtype = torch.promote_types(x.dtype, torch.float32)
    with torch.autocast(x.device.type, enabled=False):
        return torch.matmul(c64.to(dtype=dtype, device=x.device), x.to(dtype))


def dct(x: torch.Tensor) -> torch.Tensor:
    """DCT-II (orthonormal) over time: (..., T, D) → (..., T, D) coefficients, in fp32 or wider."""
    return _apply(_dct_matrix64(x.shape[-2]), x)


def idct(coef: torch.Tensor) -> torch.Tensor:
    """Inverse of `dct` (C is orthonormal, so C⁻¹ = Cᵀ)."""
    return _apply(_dct_matrix64(coef.shape[-2]).transpose(0, 1), coef)


def lowpass_mask(k: int | torch.Tensor, n: int, device=None) -> torch.Tensor:
    """Mask over the n modes keeping the first k: (n, 1) for an int k, (B, n, 1) for a (B,) tensor."""
    modes = torch.arange(n, device=device)
    if isinstance(k, torch.Tensor):
        return (modes[None, :] < k[:, None]).float()[..., None]
    return (modes < k).float()[:, None]


def lowpass(x: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
    """Projection of x onto the first k DCT modes (the semantic subspace S)."""
    if isinstance(k, torch.Tensor) and k.ndim == 0:
        k = int(k)
    return idct(dct(x) * lowpass_mask(k, x.shape[-2], x.device).to(x.dtype))


def split(x: torch.Tensor, k: int | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x = x_S + x_E with x_S in the first k modes and x_E orthogonal to it."""
    x_s = lowpass(x, k)
    return x_s, x - x_s


def energy_cutoff(x: torch.Tensor, fraction: float) -> int:
    """Smallest k whose first k DCT modes hold ≥ `fraction` of the spectral energy
    of chunks x (N, T, D), pooled over chunks and action dimensions."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    energy = dct(x.double()).pow(2).sum(dim=tuple(i for i in range(x.ndim) if i != x.ndim - 2))
    share = energy.cumsum(0) / energy.sum().clamp_min(1e-30)
    # a tolerance so that a signal living exactly in k modes picks k, not k+1
    return int(torch.searchsorted(share, torch.tensor(fraction - 1e-9, dtype=share.dtype)).item()) + 1


def gumbel_cutoff_mask(logits: torch.Tensor, n: int, tau: float, hard_sample: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The released per-sample learned cutoff: logits (B, n) over k ∈ {1..n} →
    a low-pass mask (B, n, 1), shared by all action dims, and the chosen k (B,).

    Training: hard Gumbel-softmax with the straight-through estimator, so the mask
    is binary in the forward pass and differentiable in the backward pass.
    Evaluation: argmax. mask[j] = Σ_{k > j} onehot[k-1] (mode j is kept iff j < k).
    """
    if hard_sample:
        onehot = torch.nn.functional.gumbel_softmax(logits, tau=tau, hard=True, dim=-1)
    else:
        onehot = torch.nn.functional.one_hot(logits.argmax(-1), n).to(logits.dtype)
    mask = onehot.flip(-1).cumsum(-1).flip(-1)  # reverse cumulative sum
    k = onehot.argmax(-1) + 1
    return mask[..., None], k


def cutoff(coef: torch.Tensor, logits: torch.Tensor | None, k: int, tau: float,
           hard_sample: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep the low band of DCT coefficients (B, T, D): below the learned per-sample cutoff drawn
    from `logits` (`gumbel_cutoff_mask`), or below the fixed `k` when there are no logits.
    Returns (masked coefficients, the mask, k per sample)."""
    B, T = coef.shape[:2]
    if logits is not None:
        mask, ks = gumbel_cutoff_mask(logits, T, tau, hard_sample)
    else:
        mask = lowpass_mask(k, T, coef.device)[None]
        ks = torch.full((B,), k, device=coef.device)
    return coef * mask.float(), mask, ks

