"""The report's statistics (pipeline/report/stats.py, rliable) against cases with known answers."""

import numpy as np
import pytest

from pipeline.report import stats


def test_iqm_is_the_mean_of_the_middle_half():
    # 8 seeds: rliable's IQM trims a quarter at each end, leaving the middle four
    scores = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 100.0]
    assert stats.iqm(scores).point == pytest.approx((3 + 4 + 5 + 6) / 4)


def test_constant_samples_have_point_intervals_and_a_sure_improvement():
    better, base = [2.0] * 5, [1.0] * 5
    j = stats.judge(better, base)
    assert (j.iqm.point, j.iqm.low, j.iqm.high) == (2.0, 2.0, 2.0)
    assert (j.difference.point, j.difference.low, j.difference.high) == pytest.approx((1.0, 1.0, 1.0))
    assert (j.improvement.point, j.improvement.low, j.improvement.high) == (1.0, 1.0, 1.0)
    assert j.verdict == "better" and stats.judge(base, better).verdict == "worse"


def test_the_same_seeds_are_not_distinguishable():
    scores = [19.0, 20.5, 21.0, 19.5, 22.0]
    j = stats.judge(scores, list(reversed(scores)))
    assert j.difference.point == 0.0 and j.difference.low < 0 < j.difference.high
    assert j.improvement.point == 0.5
    assert j.verdict == "not distinguishable"


def test_a_shift_beyond_the_spread_is_better_and_the_interval_is_the_bootstrap_percentiles():
    rng = np.random.default_rng(0)
    base = 20 + rng.normal(0, 0.3, 10)
    j = stats.judge(base + 3.0, base)
    assert j.verdict == "better" and j.difference.point == pytest.approx(3.0)
    # independent resampling of both samples: the interval holds the point and stays within the max spread
    spread = base.max() - base.min()
    assert j.difference.low < 3.0 < j.difference.high and j.difference.high - j.difference.low < 2 * spread
    assert j.improvement.point == 1.0


def test_a_verdict_whose_interval_ends_near_0_is_a_near_call():
    def judgement(low, high):
        difference = stats.Interval((low + high) / 2, low, high)
        return stats.Judgement(difference, difference, difference, difference)

    assert judgement(0.16, 1.74).verdict == "better" and judgement(0.16, 1.74).near_call
    assert judgement(-1.2, -0.05).verdict == "worse" and judgement(-1.2, -0.05).near_call
    assert not judgement(0.45, 1.63).near_call and not judgement(-1.0, -0.3).near_call
    assert not judgement(-0.1, 0.9).near_call  # not distinguishable is never a near call


def test_fewer_than_two_seeds_cannot_be_judged():
    assert stats.judge([1.0], [0.0, 1.0]) is None


def test_an_interval_repeats_whatever_state_numpy_global_generator_is_in():
    """rliable 1.2 draws its bootstrap indices from numpy's global generator: the interval must not
    depend on who drew from it before, and the caller's draws must not change."""
    scores, base = [20.07, 22.10, 21.4], [20.07, 18.20, 19.9]
    np.random.seed(1)
    first = (stats.probability_of_improvement(scores, base), stats.iqm_difference(scores, base))
    np.random.seed(2)
    np.random.rand(17)
    assert (stats.probability_of_improvement(scores, base), stats.iqm_difference(scores, base)) == first
    np.random.seed(3)
    expected = np.random.rand()
    np.random.seed(3)
    stats.iqm(scores)
    assert np.random.rand() == expected
