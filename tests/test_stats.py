"""The bench's statistics against hand-computed values."""

import numpy as np
import pytest

from stgjax import stats


def test_wilson_interval_by_hand():
    # 8 of 10 at 95% (z = 1.959964): centre (0.8 + z²/20) / (1 + z²/10) = 0.71674,
    # half-width z sqrt(0.016 + z²/400) / (1 + z²/10) = 0.22658
    low, high = stats.wilson(8, 10)
    assert low == pytest.approx(0.71674 - 0.22658, abs=1e-4)
    assert high == pytest.approx(0.71674 + 0.22658, abs=1e-4)
    assert stats.wilson(0, 5)[0] == pytest.approx(0.0, abs=1e-12)


def test_paired_wilcoxon_and_win_rate_by_hand():
    # five differences of one sign, no ties: the exact two-sided p is 2 / 2^5
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    r = stats.paired(a, a + np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    assert r["p"] == pytest.approx(2 / 32)
    assert r["win"][0] == 1.0 and r["diff"][0] == -3.0
    assert r["diff"][1] <= -3.0 <= r["diff"][2]
    same = stats.paired(a, a)
    assert same["p"] is None and same["win"][0] == 0.0


def test_median_interval_covers_the_median_and_shrinks_with_n():
    rng = np.random.default_rng(1)
    small = stats.median_ci(rng.normal(size=20))
    large = stats.median_ci(rng.normal(size=2000))
    for m, low, high in (small, large):
        assert low <= m <= high
    assert large[2] - large[1] < (small[2] - small[1]) / 3  # ~ 1 / sqrt(n)
    assert stats.median_ci(np.full(7, 2.5)) == (2.5, 2.5, 2.5)
    assert stats.median_ci(np.array([])) is None


def test_key_spread_by_hand():
    u = np.array([[1.0, 5.0, 3.0], [2.0, 5.0, 1.0]])
    r = stats.key_spread(u, np.ones_like(u, bool), mfp_u_total=np.array([1.5, 4.0, 2.0]))
    assert r["spread"][0] == 1.0  # spreads 1, 0, 2
    assert r["median"] == [3.0, 2.0]
    assert r["below_mfp"] == pytest.approx([1 / 3, 1 / 3])  # 1 < 1.5; 1 < 2
