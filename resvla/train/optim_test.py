"""The learning-rate schedule (the optimizer's parameter groups are tested on a real run's policy in
trainer_test.py)."""

import pytest

from resvla.train.optim import WarmupCosine


def test_warmup_then_cosine_to_the_floor():
    f = WarmupCosine(warmup=10, total=110, min_ratio=0.1)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0) and f(60) == pytest.approx(0.55) and f(110) == pytest.approx(0.1)
    values = [f(s) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(values, values[1:]))
    assert WarmupCosine(0, 100, 0.0, cosine=False)(50) == 1.0
