import itertools

import numpy as np
import pytest

from labels.caption.scene import ACTION_SENTENCES
from labels.similarity import SentenceEncoder, max_cosine
from labels.teachers.rules import expert_action, suggestions


@pytest.fixture(scope="module")
def encoder():
    return SentenceEncoder()


def test_an_action_sentence_is_identical_to_itself(encoder):
    v = encoder.encode(["change to the left lane", "change to the left lane", "brake to drive slower"])
    assert float(v[0] @ v[1]) == pytest.approx(1.0, abs=1e-5)
    assert float(v[0] @ v[2]) < 0.8
    assert np.linalg.norm(v, axis=1) == pytest.approx(np.ones(3), abs=1e-5)


def test_max_cosine_takes_the_best_suggestion(encoder):
    actions = encoder.encode(ACTION_SENTENCES)
    T = max_cosine(actions, encoder.encode(["change to the left lane", "drive carefully"]))
    assert T.shape == (5,) and T[0] == pytest.approx(1.0, abs=1e-5) and int(np.argmax(T)) == 0


def coarse_states():
    for lane, ahead, left, right, speed, changing in itertools.product(
            [0, 1, 2], ["clear", "closing", "close"], ["free", "blocked"], ["free", "blocked"], ["slow", "moderate", "fast"],
            [False, True]):
        yield dict(lanes_count=3, lane=lane, ahead=ahead, speed=speed, changing=changing,
                   left="none" if lane == 0 else left, right="none" if lane == 2 else right)


def test_rules_suggestions_point_at_the_rules_action(encoder):
    """The similarity regulariser then pulls towards the same action the rules would take."""
    actions = encoder.encode(ACTION_SENTENCES)
    for s in coarse_states():
        T = max_cosine(actions, encoder.encode(suggestions(s, 3)))
        assert int(np.argmax(T)) == expert_action(s), s
