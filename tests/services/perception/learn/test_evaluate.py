from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn import evaluate


def test_conacc_is_the_lag1_autocorrelation() -> None:
    x = np.sin(np.linspace(0, 3, 200))
    assert evaluate.conacc(x) > 0.95
    alt = np.array([1.0, -1.0] * 50)
    assert evaluate.conacc(alt) == pytest.approx(-0.99, abs=0.02)
    assert evaluate.conacc([2.0, 2.0, 2.0, 2.0]) == 1.0
    assert np.isnan(evaluate.conacc([1.0, 2.0]))
    # the formula of the notes on a hand-computed series
    a = np.array([1.0, 2.0, 3.0, 2.0])
    d = a - a.mean()
    assert evaluate.conacc(a) == pytest.approx((d[:-1] * d[1:]).sum() / (d * d).sum())
