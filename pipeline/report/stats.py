"""Statistics over training seeds, with the field's library (rliable, Agarwal et al. 2021).

A method's score per training seed is its final evaluation's mean env return. Each method
gets the interquartile mean (IQM) with a 95% stratified bootstrap confidence interval; a
method against its baseline gets the interval of the difference of IQMs (the two seed
samples bootstrapped independently) and the probability of improvement, P(X > Y) over
seeds, with its interval. A method is *better* only when the interval of the difference
excludes 0 on the positive side, *worse* when it excludes it on the negative side.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from rliable import library as rly
from rliable import metrics

REPS = 2000
"""Bootstrap resamples. Measured on five-seed samples of env return: the end points of a difference's
interval move by up to ~0.15 between bootstrap seeds, and one judgement (three intervals) takes
seconds on this machine; read an interval that ends within ~0.2 of 0 as a near call."""
CONFIDENCE = 0.95
NEAR_CALL = 0.2
"""A better or worse verdict whose interval ends closer to 0 than this is reported as a near call: the
bootstrap alone moves end points by about that much (REPS)."""
BOOTSTRAP_SEED = 0
"""The bootstrap's own random seed, so a report repeats."""


@dataclass(frozen=True)
class Interval:
    point: float
    low: float
    high: float

    def text(self, digits: int = 2) -> str:
        return f"{self.point:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _matrix(scores) -> np.ndarray:
    """Seeds as runs of one task: rliable's (num_runs, num_tasks) layout."""
    return np.asarray(scores, dtype=np.float64).reshape(-1, 1)


def _estimate(scores: tuple, func) -> Interval:

    # rliable 1.2's stratified bootstraps draw their indices from numpy's global generator
    # (``np.random.choice`` in ``update_indices``), whatever ``random_state`` says: seed it for the
    # call, then give the caller's state back, so a report repeats and nobody else's draws change.
    saved = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        with warnings.catch_warnings():  # arch's notice about RandomState
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = rly.get_interval_estimates({"x": scores}, func, reps=REPS, confidence_interval_size=CONFIDENCE,
                                                   random_state=np.random.RandomState(BOOTSTRAP_SEED))
    finally:
        np.random.set_state(saved)
    return Interval(float(point["x"][0]), float(ci["x"][0][0]), float(ci["x"][1][0]))


def iqm(scores) -> Interval:
    """IQM of the seeds' scores with its 95% stratified bootstrap interval."""

    return _estimate((_matrix(scores),), lambda x: np.array([metrics.aggregate_iqm(x)]))


def iqm_difference(scores, base) -> Interval:
    """IQM(scores) - IQM(base), each seed sample resampled on its own."""

    return _estimate((_matrix(scores), _matrix(base)),
                     lambda x, y: np.array([metrics.aggregate_iqm(x) - metrics.aggregate_iqm(y)]))


def probability_of_improvement(scores, base) -> Interval:
    """P(a seed of ``scores`` beats a seed of ``base``) (Mann-Whitney U / (n m)), with its interval."""

    return _estimate((_matrix(scores), _matrix(base)),
                     lambda x, y: np.array([metrics.probability_of_improvement(x, y)]))


@dataclass(frozen=True)
class Judgement:
    iqm: Interval
    base_iqm: Interval
    difference: Interval
    improvement: Interval

    @property
    def verdict(self) -> str:
        """better | worse | not distinguishable, by whether the difference's interval excludes 0."""
        if self.difference.low > 0:
            return "better"
        if self.difference.high < 0:
            return "worse"
        return "not distinguishable"

    @property
    def near_call(self) -> bool:
        """A better or worse verdict whose interval ends within ``NEAR_CALL`` of 0."""
        d = self.difference
        return (d.low > 0 and d.low < NEAR_CALL) or (d.high < 0 and d.high > -NEAR_CALL)


def judge(scores, base) -> Judgement | None:
    """A method's seeds against its baseline's; None with fewer than two seeds on either side."""
    if len(scores) < 2 or len(base) < 2:
        return None
    return Judgement(iqm(scores), iqm(base), iqm_difference(scores, base), probability_of_improvement(scores, base))
