"""Success-rate statistics for closed-loop evaluation.

Success is a binomial count, and per-task counts are small (10–50 episodes), so the
normal approximation (p ± 1.96·√(p(1−p)/n)) is wrong exactly where it matters: at
0/n and n/n it claims zero uncertainty. The Wilson score interval stays inside
[0, 1] and keeps close to its nominal coverage at small n.
"""

from __future__ import annotations

import math
from statistics import NormalDist

Z95 = NormalDist().inv_cdf(0.975)  # 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default).

    n == 0 carries no information, so the interval is all of [0, 1].
    """
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 ≤ successes ≤ n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # Exact endpoints at k = 0 and k = n (the formula gives them up to rounding).
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return lo, hi


def rate_summary(successes: int, n: int, z: float = Z95) -> dict:
    """`{"n", "successes", "rate", "ci_low", "ci_high"}` for one success count."""
    lo, hi = wilson_interval(successes, n, z)
    return {
        "n": n,
        "successes": successes,
        "rate": successes / n if n else float("nan"),
        "ci_low": lo,
        "ci_high": hi,
    }


def difference_interval(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float]:
    """Interval for p1 − p2 from two independent samples (Newcombe 1998, method 10:
    the hybrid score interval built from the two Wilson intervals)."""
    if n1 == 0 or n2 == 0:
        return -1.0, 1.0
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return max(-1.0, lo), min(1.0, hi)


def paired_difference_interval(first: list[bool], second: list[bool], z: float = Z95) -> tuple[float, float]:
    """Interval for p1 − p2 when both policies ran the same episodes (same seeds, same initial
    states): Newcombe's (1998, Stat. Med. 17:2635) method 10 for paired proportions, the two
    Wilson intervals combined with the correlation φ of the 2×2 table of outcomes (φ with his
    continuity correction). Shared episodes make the pair's outcomes correlated, so this is
    narrower than `difference_interval` when the policies fail on the same episodes."""
    if len(first) != len(second):
        raise ValueError(f"paired outcomes need equal lengths, got {len(first)} and {len(second)}")
    n = len(first)
    if n == 0:
        return -1.0, 1.0
    a = sum(1 for x, y in zip(first, second) if x and y)
    b = sum(1 for x, y in zip(first, second) if x and not y)
    c = sum(1 for x, y in zip(first, second) if not x and y)
    d = n - a - b - c
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    cross = a * d - b * c
    corrected = cross - n / 2 if cross > n / 2 else (cross if cross < 0 else 0.0)
    phi = corrected / math.sqrt(margins) if margins > 0 else 0.0
    diff = p1 - p2
    lo = diff - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    hi = diff + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return max(-1.0, lo), min(1.0, hi)


def format_rate(successes: int, n: int) -> str:
    """'0.85 [0.64, 0.95]' — a rate with its 95 % Wilson interval."""
    if n == 0:
        return "–"
    lo, hi = wilson_interval(successes, n)
    return f"{successes / n:.2f} [{lo:.2f}, {hi:.2f}]"
