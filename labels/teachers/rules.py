"""The rules teacher: a deterministic, hand-written driving expert (not an LLM).

It reads the caption, exactly as an LLM teacher would, recovers the coarse decision slots
and applies a few driving rules: get out of the way of danger ahead (right lane first,
then left, else brake), otherwise move right (highway-env rewards the rightmost lane) and
drive at the top speed. It exists so the whole pipeline runs offline, fast and repeatably;
every label it writes carries ``teacher = rules``.
"""

from __future__ import annotations

import json
import time
from typing import Sequence

from labels.caption.scene import CaptionParseError, parse_caption
from labels.teachers.base import LabelRequest, TeacherAnswer, validate
from labels.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER, call_task

RULES_VERSION = "rules-2"
"""2: reads captioner revision 2 (time to collision, headway, cars behind and cutting in);
speeds up only on a clear road and keeps following a slower car instead of swerving."""


def expert_action(slots: dict) -> int:
    """The rules' action for the coarse slots of a caption.

    Danger ahead: leave it for a free side lane (right first), else brake. Otherwise move
    right where the lane is free (highway-env rewards the rightmost lane), speed up only
    on a clear road, and keep the lane and speed behind a car we are following.
    """
    can_change = not slots["changing"]  # one lane change at a time
    if slots["ahead"] == "close":
        if can_change and slots["right"] == "free":
            return LANE_RIGHT
        if can_change and slots["left"] == "free":
            return LANE_LEFT
        return SLOWER
    if can_change and slots["right"] == "free":
        return LANE_RIGHT
    if slots["ahead"] == "clear" and slots["speed"] != "fast":
        return FASTER
    return IDLE


def critic_scores(slots: dict) -> list[float]:
    """A score in [-1, 1] for each of the five actions; the expert action scores 1."""
    ahead, danger = slots["ahead"], slots["ahead"] == "close"
    scores = [0.0] * N_ACTIONS
    for action, side in ((LANE_LEFT, slots["left"]), (LANE_RIGHT, slots["right"])):
        scores[action] = {"blocked": -1.0, "none": -0.5, "free": 0.5 if danger else 0.2}[side]
    scores[FASTER] = {"close": -1.0, "closing": -0.6, "clear": 0.0 if slots["speed"] == "fast" else 0.6}[ahead]
    scores[IDLE] = {"close": -0.8, "closing": 0.3, "clear": 0.3}[ahead]
    scores[SLOWER] = {"close": 0.5, "closing": 0.0, "clear": -0.3}[ahead]
    scores[expert_action(slots)] = 1.0
    return scores


PARAPHRASES = {  # coarse suggestions per expert action, best first, none a copy of the action sentence
    LANE_LEFT: ["change to the left lane to overtake", "move over into the left lane", "pass on the left side"],
    IDLE: ["keep your lane and your speed", "stay in this lane at this speed", "hold your current lane"],
    LANE_RIGHT: ["change to the right lane", "move over into the right lane", "go back to the right lane"],
    FASTER: ["accelerate on the clear road", "speed up to drive faster", "drive faster while it is clear"],
    SLOWER: ["brake to drive slower behind the car", "slow down to keep a safe distance", "brake and slow down"],
}


def suggestions(slots: dict, k: int = 3) -> list[str]:
    """k coarse suggestions in plain words, best first (PRLL's "suggest" task).

    They paraphrase the rules' own choice, so the expert action's sentence is the nearest to
    them in MiniLM space (tests/labels/test_similarity.py checks it for every coarse state).
    """
    return (PARAPHRASES[expert_action(slots)] * k)[:k] if k > 3 else PARAPHRASES[expert_action(slots)][:k]


def preference_verdicts(slots: dict, preference: str) -> list[bool]:
    """Yes/no per action: does it fit the preference (PRLL's "prefer" task)?"""
    scores = critic_scores(slots)
    safe = [sc > -0.5 for sc in scores]
    kind = preference.rsplit("-", 1)[0]
    if kind == "cautious":
        yes = [safe[a] and a != FASTER for a in range(N_ACTIONS)]
        yes[FASTER] = safe[FASTER] and slots["ahead"] == "clear" and slots["speed"] == "slow"
        yes[SLOWER] = True
        if slots["ahead"] == "clear":
            yes[LANE_LEFT] = False  # no needless lane changes
        return yes
    if kind == "urgent":
        yes = [safe[a] and a != SLOWER for a in range(N_ACTIONS)]
        yes[SLOWER] = slots["ahead"] == "close" and "free" not in (slots["left"], slots["right"])
        yes[IDLE] = safe[IDLE] and slots["speed"] == "fast"
        return yes
    raise ValueError(f"the rules teacher knows no preference {preference!r}")


class RulesTeacher:
    """Answers ``expert`` and ``critic`` requests from the caption alone."""

    name = "rules"
    model = "rules"

    def __init__(self, k: int = 3) -> None:
        self.k = k

    def prompt_version(self, task: str) -> str:
        # no prompt: the version of the rules themselves (k is part of what suggest answers)
        return f"{RULES_VERSION}-k{self.k}" if task == "suggest" else RULES_VERSION

    @staticmethod
    def call_task(req: LabelRequest) -> str:
        """``teacher_calls.task``: the preference is part of a prefer call's task."""
        return call_task(req.task, req.preference)

    def act(self, slots: dict) -> int:
        """The expert action for a state's coarse slots (``coarse_slots`` of its features)."""
        return expert_action(slots)

    def answer(self, requests: Sequence[LabelRequest]) -> list[TeacherAnswer]:
        out = []
        for req in requests:
            start = time.perf_counter()
            try:
                slots = req.slots if req.slots is not None else parse_caption(req.caption)
                if req.task == "expert":
                    value = validate("expert", expert_action(slots))
                    response = json.dumps({"action": value})
                elif req.task == "critic":
                    value = validate("critic", critic_scores(slots))
                    response = json.dumps({"scores": value})
                elif req.task == "suggest":
                    value = validate("suggest", suggestions(slots, self.k))
                    response = json.dumps({"suggestions": value})
                elif req.task == "prefer":
                    value = validate("prefer", preference_verdicts(slots, req.preference or ""))
                    response = json.dumps({"verdicts": value})
                else:
                    raise ValueError(f"the rules teacher does not answer task {req.task!r}")
            except (CaptionParseError, ValueError) as exc:
                out.append(TeacherAnswer(req, ok=False, prompt=req.caption, error=str(exc),
                                         prompt_version=self.prompt_version(req.task), wire_task=self.call_task(req)))
                continue
            ms = (time.perf_counter() - start) * 1000
            out.append(TeacherAnswer(req, ok=True, value=value, prompt=req.caption, response=response, latency_ms=ms,
                                     prompt_version=self.prompt_version(req.task), wire_task=self.call_task(req)))
        return out
