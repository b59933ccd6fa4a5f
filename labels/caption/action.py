"""The continuous action captioner: highway-env ``ContinuousAction`` -> caption -> meta-action.

SAC drives with ``ContinuousAction``: ``a = (acceleration, steering)`` in [-1, 1]^2, which
highway-env scales linearly to ``acceleration_range`` (-5, 5) m/s^2 and ``steering_range``
(-pi/4, pi/4) rad (``highway_env/envs/common/action.py``). The labels were made for the
five meta-actions: ``action_similarity`` holds T(s, a) for their five sentences
(labels/vocab.py). So a continuous action is captioned with a few phrases per dimension,
and the caption reads as the meta-action it paraphrases; T(s, a) is then the stored row's
entry for that meta-action. No new sentence is embedded and no teacher is asked.

Thresholds (on the normalised action, both signs):

============  =========================  ==========================================
dimension     ``|a|`` band               phrase
============  =========================  ==========================================
steering      < ``STEER_STRAIGHT`` 0.02   "keep straight"
steering      < ``STEER_HARD`` 0.1        "steer slightly left/right"
steering      >= 0.1                      "steer hard left/right"
acceleration  < ``ACCEL_HOLD`` 0.1        "hold speed"
acceleration  < ``ACCEL_HARD`` 0.4        "accelerate gently" / "brake gently"
acceleration  >= 0.4                      "accelerate hard" / "brake hard"
============  =========================  ==========================================

Why these numbers: 0.02 of 45 degrees is 0.9 degrees of wheel angle; held for one policy
step (1 s) at 25 m/s it turns the car by ~0.08 rad and moves it ~1 m sideways, a quarter of
a 4 m lane, so anything beyond it is a lane change under way; 0.1 (4.5 degrees) moves it
5.5 m, more than a lane, in that second (measured on highway-v0). 0.1 of 5 m/s^2 changes the speed by 0.5 m/s in a step,
a tenth of the 5 m/s between DiscreteMetaAction's target speeds; 0.4 (2 m/s^2) is a
firm brake or a full-throttle pull.

The meta-action of a caption: steering decides when it is not straight (LANE_LEFT /
LANE_RIGHT: a meta-action cannot change lane and speed at once either, and steering is what
makes it a lane change), else the speed phrase (FASTER / SLOWER / IDLE). The five regions
are products of intervals, so a factorised action distribution gives each one a closed-
form probability (trainer/algos/prll_sac.py uses that).
"""

from __future__ import annotations

import numpy as np

from labels.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER

ACCEL, STEER = 0, 1
"""Dimensions of highway-env's ContinuousAction (longitudinal first, then lateral)."""
STEER_STRAIGHT = 0.02
STEER_HARD = 0.1
ACCEL_HOLD = 0.1
ACCEL_HARD = 0.4


def steer_phrase(x: float) -> str:
    if abs(x) < STEER_STRAIGHT:
        return "keep straight"
    return f"steer {'hard' if abs(x) >= STEER_HARD else 'slightly'} {'left' if x < 0 else 'right'}"


def speed_phrase(x: float) -> str:
    if abs(x) < ACCEL_HOLD:
        return "hold speed"
    return f"{'brake' if x < 0 else 'accelerate'} {'hard' if abs(x) >= ACCEL_HARD else 'gently'}"


def caption(action) -> str:
    """``[acceleration, steering]`` -> e.g. "steer slightly left and brake gently"."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    return f"{steer_phrase(a[STEER])} and {speed_phrase(a[ACCEL])}"


def meta_action(action) -> int:
    """The meta-action a continuous action's caption paraphrases (see the module docstring).

    Steering is negative to the left: lane 0 is the leftmost and y grows to the right, and a
    negative steering angle turns the heading towards -y.
    """
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a[STEER] <= -STEER_STRAIGHT:
        return LANE_LEFT
    if a[STEER] >= STEER_STRAIGHT:
        return LANE_RIGHT
    if a[ACCEL] >= ACCEL_HOLD:
        return FASTER
    if a[ACCEL] <= -ACCEL_HOLD:
        return SLOWER
    return IDLE


def meta_actions(actions: np.ndarray) -> np.ndarray:
    """``meta_action`` of each row of an (n, 2) array at once (the same rules, as array operations)."""
    a = np.asarray(actions, dtype=np.float64)
    steer, accel = a[:, STEER], a[:, ACCEL]
    out = np.full(len(a), IDLE, dtype=np.int64)
    out[accel <= -ACCEL_HOLD] = SLOWER
    out[accel >= ACCEL_HOLD] = FASTER
    out[steer >= STEER_STRAIGHT] = LANE_RIGHT
    out[steer <= -STEER_STRAIGHT] = LANE_LEFT
    return out
