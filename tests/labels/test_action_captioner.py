"""The continuous action captioner: a few phrases per dimension, the meta-action each caption reads as."""

import pytest

from labels import action_captioner as ac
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
