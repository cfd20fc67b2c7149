import math

import pytest
from scipy.stats import binomtest, norm

from resvla.eval.metrics import Z95, difference_interval, format_rate, rate_summary, wilson_interval


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 10), (3, 10), (10, 10), (0, 20), (17, 20), (20, 20),
                                 (1, 200), (100, 200), (199, 200)])
def test_wilson_matches_scipy(k, n):
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(ref.low, abs=1e-12)
    assert hi == pytest.approx(ref.high, abs=1e-12)


def test_wilson_textbook_values():
    # Brown, Cai & DasGupta (2001) style hand values: 0/10 → [0, 0.2775], 10/10 → [0.7225, 1].
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.27753, abs=1e-5))
    assert wilson_interval(10, 10) == (pytest.approx(0.72247, abs=1e-5), 1.0)
    # Other confidence levels through z.
    ref = binomtest(7, 25).proportion_ci(confidence_level=0.9, method="wilson")
    lo, hi = wilson_interval(7, 25, z=norm.ppf(0.95))
    assert (lo, hi) == (pytest.approx(ref.low, abs=1e-12), pytest.approx(ref.high, abs=1e-12))


def test_wilson_edges_and_errors():
    assert Z95 == pytest.approx(norm.ppf(0.975), abs=1e-12)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    with pytest.raises(ValueError):
        wilson_interval(-1, 2)


def test_rate_summary_and_format():
    s = rate_summary(17, 20)
    assert s["rate"] == 0.85 and s["n"] == 20 and s["successes"] == 17
    assert s["ci_low"] < 0.85 < s["ci_high"]
    assert math.isnan(rate_summary(0, 0)["rate"])
    assert format_rate(17, 20) == f"0.85 [{s['ci_low']:.2f}, {s['ci_high']:.2f}]"


def test_difference_interval_newcombe_example():
    # Newcombe (1998), Statistics in Medicine 17:873, Table II example (a): 56/70 − 48/80,
    # method 10 → [0.0524, 0.3339].
    lo, hi = difference_interval(56, 70, 48, 80)
    assert lo == pytest.approx(0.0524, abs=5e-5)
    assert hi == pytest.approx(0.3339, abs=5e-5)
    # Swapping the samples mirrors the interval.
    lo2, hi2 = difference_interval(48, 80, 56, 70)
    assert (lo2, hi2) == (pytest.approx(-hi), pytest.approx(-lo))


def test_paired_difference_interval_properties_and_coverage():
    import numpy as np

    from resvla.eval.metrics import paired_difference_interval

    a = [True] * 80 + [False] * 20
    b = [True] * 70 + [False] * 30  # fails on every episode a fails on, and 10 more
    lo, hi = paired_difference_interval(a, b)
    assert lo < 0.10 < hi and lo > 0  # 10 discordant pairs all one way: separated
    # Mirrored when the policies swap; narrower than the independent-samples interval.
    lo2, hi2 = paired_difference_interval(b, a)
    assert (lo2, hi2) == (pytest.approx(-hi), pytest.approx(-lo))
    ilo, ihi = difference_interval(80, 100, 70, 100)
    assert hi - lo < ihi - ilo and ilo < 0
    assert paired_difference_interval(a, a)[0] <= 0 <= paired_difference_interval(a, a)[1]
    assert paired_difference_interval([], []) == (-1.0, 1.0)
    with pytest.raises(ValueError):
        paired_difference_interval([True], [True, False])
    # Coverage near nominal for correlated pairs: P(both) 0.7, P(only first) 0.15, P(only second) 0.05.
    rng = np.random.default_rng(0)
    hits = 0
    reps = 1000
    for _ in range(reps):
        u = rng.random(100)
        x = u < 0.85
        y = (u < 0.70) | ((u >= 0.85) & (u < 0.90))
        lo, hi = paired_difference_interval(list(x), list(y))
        hits += lo <= 0.10 <= hi
    assert hits / reps > 0.92

