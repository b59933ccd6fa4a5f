"""The continuous action captioner: a few phrases per dimension, the meta-action each caption reads as."""

import numpy as np
import pytest

from labels.caption import action as ac
from labels.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER


@pytest.mark.parametrize("action,text,meta", [
    ((0.0, 0.0), "keep straight and hold speed", IDLE),
    ((0.09, -0.019), "keep straight and hold speed", IDLE),
    ((0.1, 0.0), "keep straight and accelerate gently", FASTER),
    ((0.4, 0.0), "keep straight and accelerate hard", FASTER),
    ((-0.2, 0.01), "keep straight and brake gently", SLOWER),
    ((-1.0, 0.0), "keep straight and brake hard", SLOWER),
    ((0.0, -0.02), "steer slightly left and hold speed", LANE_LEFT),
    ((-0.9, -0.5), "steer hard left and brake hard", LANE_LEFT),  # steering decides: a lane change
    ((0.9, 0.05), "steer slightly right and accelerate hard", LANE_RIGHT),
    ((0.0, 0.1), "steer hard right and hold speed", LANE_RIGHT),
], ids=lambda v: str(v))
def test_caption_and_meta_action(action, text, meta):
    assert ac.caption(action) == text
    assert ac.meta_action(action) == meta


def test_meta_actions_reads_every_row_as_meta_action_does():
    """The array version on random actions and on every threshold, both signs."""
    from labels.caption.action import ACCEL_HARD, ACCEL_HOLD, STEER_HARD, STEER_STRAIGHT, meta_actions

    edges = [0.0, STEER_STRAIGHT, STEER_HARD, ACCEL_HOLD, ACCEL_HARD, 1.0]
    values = sorted({s * e for e in edges for s in (1, -1)} | {np.nextafter(e, 0) * s for e in edges for s in (1, -1)})
    grid = np.array([(a, b) for a in values for b in values])
    rows = np.concatenate([grid, np.random.default_rng(0).uniform(-1, 1, size=(5000, 2))])
    assert meta_actions(rows).tolist() == [ac.meta_action(r) for r in rows]
