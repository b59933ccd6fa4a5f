import pytest

from labels.teachers.base import AnswerError, LabelRequest, validate
from labels.teachers.rules import (
    FASTER,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    SLOWER,
    RulesTeacher,
    critic_scores,
    expert_action,
)


def slots(ahead="clear", left="free", right="free", speed="moderate", lane=1, changing=False):
    return {"lanes_count": 3, "lane": lane, "speed": speed, "changing": changing, "ahead": ahead, "left": left,
            "right": right}


CASES = [
    ("danger-ahead-right-free", slots("close"), LANE_RIGHT),
    ("danger-ahead-only-left-free", slots("close", right="blocked"), LANE_LEFT),
    ("following-keeps-lane-and-speed", slots("closing", right="blocked"), IDLE),
    ("one-lane-change-at-a-time", slots("close", changing=True), SLOWER),
    ("changing-lanes-on-a-clear-road", slots(right="free", speed="slow", changing=True), FASTER),
    ("danger-ahead-boxed-in", slots("close", left="blocked", right="none"), SLOWER),
    ("clear-move-right", slots(), LANE_RIGHT),
    ("clear-rightmost-speed-up", slots(right="none", speed="slow"), FASTER),
    ("clear-rightmost-fast-keep", slots(right="none", speed="fast"), IDLE),
]


@pytest.mark.parametrize("s,action", [(c[1], c[2]) for c in CASES], ids=[c[0] for c in CASES])
def test_expert_action(s, action):
    assert expert_action(s) == action


@pytest.mark.parametrize("s", [c[1] for c in CASES], ids=[c[0] for c in CASES])
def test_critic_scores(s):
    scores = critic_scores(s)
    assert len(scores) == 5 and all(-1 <= x <= 1 for x in scores)
    assert scores[expert_action(s)] == 1.0 == max(scores)
    if s["left"] == "blocked":
        assert scores[LANE_LEFT] == -1.0
    if s["ahead"] == "close":
        assert scores[FASTER] == -1.0


def test_answers_from_caption_only():
    caption = ("You are in the middle lane of 3 lanes, driving at a fast speed. In your lane a car is dangerously "
               "close ahead. To your left the lane is free. To your right the lane is occupied.")
    t = RulesTeacher()
    expert, critic, bad = t.answer([LabelRequest("k1", caption, "expert"), LabelRequest("k1", caption, "critic"),
                                    LabelRequest("k2", "not a caption", "expert")])
    assert expert.ok and expert.value == LANE_LEFT and expert.response == '{"action": 0}'
    assert critic.ok and critic.value[LANE_LEFT] == 1.0 and critic.value[LANE_RIGHT] == -1.0
    assert not bad.ok and "not a caption" in bad.error and bad.value is None


@pytest.mark.parametrize("task,value", [("expert", 7), ("expert", True), ("critic", [0, 0, 0, 0]),
                                        ("critic", [7, 0, 0, 0, 0]), ("nope", 1)],
                         ids=["action-out-of-range", "bool-action", "four-scores", "score-7", "unknown-task"])
def test_validate_rejects(task, value):
    with pytest.raises(AnswerError):
        validate(task, value)
