"""Confidence intervals against hand-computed Student-t values."""

import math

import pytest

from gamps_cli.report.stats import mean_ci


def test_student_t_interval_hand_values():
    # n = 2: t_{0.975, 1} = 12.7062047; s = sqrt(2)/... for values 1, 3: mean 2, s = sqrt(2)
    m, h, n = mean_ci([1.0, 3.0])
    assert (m, n) == (2.0, 2)
    assert h == pytest.approx(12.7062047 * math.sqrt(2) / math.sqrt(2), rel=1e-7)
    # n = 10: t_{0.975, 9} = 2.2621572
    vals = list(range(10))
    m, h, n = mean_ci(vals)
    s = math.sqrt(sum((v - 4.5) ** 2 for v in vals) / 9)
    assert h == pytest.approx(2.2621572 * s / math.sqrt(10), rel=1e-7)


def test_degenerate_inputs():
    assert math.isnan(mean_ci([])[0])
    m, h, n = mean_ci([5.0])
    assert m == 5.0 and math.isnan(h) and n == 1
    assert mean_ci([1.0, 1.0, 1.0])[1] == 0.0
