"""Statistics over training seeds, with the field's library (rliable, Agarwal et al. 2021).

A method's score per training seed is its final evaluation's mean env return. Each method
gets the interquartile mean (IQM) with a 95% stratified bootstrap confidence interval; a
method against its baseline gets the interval of the difference of IQMs (the two seed
samples bootstrapped independently) and the probability of improvement, P(X > Y) over
seeds, with its interval. A method is *better* only when the interval of the difference
excludes 0 on the positive side, *worse* when it excludes it on the negative side.

Those intervals are uncorrected: with several methods against one baseline, some "better" is expected by
chance. The verdicts the report draws (``holm_comparisons``) are therefore made by a test per comparison on
the per-seed mean env returns, Welch's t-test (``welch_p``), with Holm's step-down correction (``holm``)
across the comparisons of one family at family-wise ``ALPHA``; the IQM intervals stay beside them as numbers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rliable import library as rly
from rliable import metrics
from scipy import stats as scipy_stats

from pipeline.protocols import ALPHA  # the family-wise error rate of the corrected verdicts, declared once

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
BETTER, WORSE, NO_DIFFERENCE = "better", "worse", "no difference at the corrected level"
"""The corrected verdicts of a ``Comparison``."""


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


def welch_p(scores: Sequence[float], reference: Sequence[float] | float) -> float:
    """Two-sided p-value of "the mean of ``scores`` equals the mean of ``reference``" over training seeds.

    Welch's t-test (``scipy.stats.ttest_ind(equal_var=False)``): Colas, Sigaud & Oudeyer (2018, "How many
    random seeds?") recommend it for comparing RL algorithms over seeds, because two methods' seed samples
    need not share a variance (a guided method can be far steadier, or wilder, than its baseline), which
    Student's test assumes. A reference given as one value (one run, no seeds of its own) is tested with the
    one-sample t-test against that value. Samples without any spread (every seed alike) have no t
    statistic: p is 1 where the means are equal, and scipy's 0 (the limit) where they differ.
    """
    x = np.asarray(scores, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    with warnings.catch_warnings():  # scipy warns on (nearly) constant samples; handled below
        warnings.simplefilter("ignore", RuntimeWarning)
        if ref.size == 1:
            p = scipy_stats.ttest_1samp(x, ref[0]).pvalue
        else:
            p = scipy_stats.ttest_ind(x, ref, equal_var=False).pvalue
    p = float(p)
    if math.isnan(p):
        return 1.0 if x.mean() == ref.mean() else 0.0
    return p


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given.

    Sorted ascending, the i-th smallest of m p-values (i from 0) is multiplied by m - i, capped at 1, and
    made non-decreasing along the order; a hypothesis is rejected at family-wise level alpha when its
    adjusted p is at most alpha, the same as Holm's sequential rule ``p_(i) <= alpha / (m - i)``.
    """
    p = [float(x) for x in pvalues]
    m = len(p)
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda j: p[j])):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    return adjusted


@dataclass(frozen=True)
class Comparison:
    """One method against one reference on per-seed mean env return, within a family of ``family`` comparisons."""

    method: str
    reference: str
    difference: float
    """mean(method's seeds) - mean(reference's seeds or value)."""
    p: float
    """Welch's two-sided p (``welch_p``), uncorrected."""
    adjusted_p: float
    """Holm-adjusted across the family (``holm``)."""
    family: int
    alpha: float = ALPHA

    def _word(self, p: float, none: str) -> str:
        if p <= self.alpha and self.difference > 0:
            return BETTER
        if p <= self.alpha and self.difference < 0:
            return WORSE
        return none

    @property
    def uncorrected(self) -> str:
        """better | worse | no difference, by the raw p alone."""
        return self._word(self.p, "no difference")

    @property
    def verdict(self) -> str:
        """better | worse | no difference at the corrected level, by the Holm-adjusted p."""
        return self._word(self.adjusted_p, NO_DIFFERENCE)

    @property
    def lost(self) -> bool:
        """An uncorrected better or worse that does not survive the correction."""
        return self.uncorrected != "no difference" and self.verdict == NO_DIFFERENCE


def holm_comparisons(pairs: dict[str, tuple[str, Sequence[float], Sequence[float] | float]],
                     alpha: float = ALPHA) -> dict[str, Comparison]:
    """One family: method -> (reference name, its seeds' scores, the reference's seeds or one value).

    Each pair gets Welch's p; Holm corrects them across the family. A pair with fewer than two seeds on
    the method's side, or an empty reference, cannot be tested and is left out of the family."""
    testable = {m: (ref, list(x), y) for m, (ref, x, y) in pairs.items()
                if len(x) >= 2 and np.asarray(y, dtype=np.float64).size >= 1}
    raw = {m: welch_p(x, y) for m, (_, x, y) in testable.items()}
    adjusted = dict(zip(raw, holm(list(raw.values()))))
    return {m: Comparison(m, ref, float(np.mean(x) - np.mean(np.asarray(y, dtype=np.float64))), raw[m],
                          adjusted[m], len(raw), alpha)
            for m, (ref, x, y) in testable.items()}


def best_against(scores: dict[str, Sequence[float]], reference: str, values: Sequence[float] | float,
                 alpha: float = ALPHA) -> Comparison | None:
    """The family "the best method vs ``reference``": every method of ``scores`` (with at least 2 seeds)
    against the reference's per-seed values (or its one value), Holm-corrected across all of them, since
    picking the highest mean first and testing it alone would inflate the error rate; returns the best
    method's comparison (its adjusted p is the family's)."""
    candidates = {m: v for m, v in scores.items() if len(v) >= 2}
    ref = np.asarray(values, dtype=np.float64).reshape(-1)
    if not candidates or ref.size == 0:
        return None
    ref_value = ref.tolist() if ref.size > 1 else float(ref[0])
    family = holm_comparisons({m: (reference, v, ref_value) for m, v in candidates.items()}, alpha)
    best = max(candidates, key=lambda m: (float(np.mean(candidates[m])), m))
    return family[best]
