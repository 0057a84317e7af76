"""The bench's statistics against hand-computed values."""

import numpy as np
import pytest

from stgjax.bench import stats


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
    r = stats.key_spread(u, np.ones_like(u, bool), np.array([1.5, 4.0, 2.0]), np.ones(3, bool))
    assert r["spread"][0] == 1.0 and r["max"] == 2.0  # spreads 1, 0, 2
    assert r["median"] == [3.0, 2.0]
    assert r["below_mfp"] == pytest.approx([1 / 3, 1 / 3])  # 1 < 1.5; 1 < 2
    assert r["better_than_mfp"] == pytest.approx([1 / 3, 1 / 3])  # all feasible: the same
    row = stats.spread_markdown([0, 1], {"low": r}).splitlines()[-1]
    assert row.split(" | ")[2] == "2.0"  # the max spread, beside the median's interval
    # key 0's first plan infeasible, MFP's second and third infeasible: key 0 wins
    # scenarios 1 and 2 (only its plan is feasible), key 1 wins 1 and 2 as well
    ok = np.array([[False, True, True], [True, True, True]])
    r = stats.key_spread(u, ok, np.array([1.5, 4.0, 2.0]), np.array([True, False, False]))
    assert r["better_than_mfp"] == pytest.approx([2 / 3, 2 / 3])
    assert r["below_mfp"] == pytest.approx([1 / 3, 1 / 3])  # feasibility ignored
    assert r["median"] == [4.0, 2.0]  # key 0: the feasible 5 and 3


def test_closed_loop_pairs_runs_of_one_scenario_by_hand():
    from stgjax.bench import loop_report as cosim_report

    def run(planner, index, progress, gap):
        return dict(planner=planner, density="low", index=index, stress=None, progress=progress,
                    discomfort=1.0, max_accel_long=2.0, time_in_safety_gap=gap)  # fmt: skip

    runs = [run("STG", 0, 10.0, 0.0), run("STG", 1, 20.0, 0.5), run("STG", 2, 30.0, 0.0),
            run("MFP", 0, 9.0, 0.0), run("MFP", 1, 22.0, 0.0), run("MFP", 2, 27.0, 0.0),
            run("MFP", 3, 50.0, 0.0)]  # fmt: skip
    table = cosim_report.paired_markdown(runs).splitlines()[2:]
    rows = {line.split("|")[2].strip(): line for line in table}
    # progress differences 1, -2, 3 (MFP's scenario 3 has no STG run): median 1,
    # STG farther in 2 of 3 runs, shorter in 1 of 3
    cells = [c.strip() for c in rows["progress [m]"].split("|")]
    assert cells[3] == "3" and cells[4].startswith("1.00 [") and cells[6].startswith("67%")
    assert cells[7] == "33%"
    # time inside: 0.5 s more in one run, tied in two: better in none, worse in 1 of 3
    cells = [c.strip() for c in rows["time inside a lead's safe distance [s]"].split("|")]
    assert cells[6].startswith("0%") and cells[7] == "33%"
