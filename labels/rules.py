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

from labels.captioner import CaptionParseError, parse_caption
from labels.teacher import LabelRequest, TeacherAnswer, validate

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
RULES_VERSION = "rules-1"


def expert_action(slots: dict) -> int:
    """The rules' action for the coarse slots of a caption."""
    if slots["ahead"] != "clear":
        if slots["right"] == "free":
            return LANE_RIGHT
        if slots["left"] == "free":
            return LANE_LEFT
        return SLOWER
    if slots["right"] == "free":
        return LANE_RIGHT
    if slots["speed"] != "fast":
        return FASTER
    return IDLE


def critic_scores(slots: dict) -> list[float]:
    """A score in [-1, 1] for each of the five actions; the expert action scores 1."""
    ahead, danger = slots["ahead"], slots["ahead"] != "clear"
    scores = [0.0] * 5
    for action, side in ((LANE_LEFT, slots["left"]), (LANE_RIGHT, slots["right"])):
        scores[action] = {"blocked": -1.0, "none": -0.5, "free": 0.5 if danger else 0.2}[side]
    scores[FASTER] = {"close": -1.0, "closing": -0.8, "clear": 0.0 if slots["speed"] == "fast" else 0.6}[ahead]
    scores[IDLE] = {"close": -0.8, "closing": -0.4, "clear": 0.3}[ahead]
    scores[SLOWER] = 0.5 if danger else -0.3
    scores[expert_action(slots)] = 1.0
    return scores


class RulesTeacher:
    """Answers ``expert`` and ``critic`` requests from the caption alone."""

    name = "rules"
    model = "rules"

    def prompt_version(self, task: str) -> str:
        return RULES_VERSION  # no prompt: the version of the rules themselves

    def act(self, caption: str) -> int:
        return expert_action(parse_caption(caption))

    def answer(self, requests: Sequence[LabelRequest]) -> list[TeacherAnswer]:
        out = []
        for req in requests:
            start = time.perf_counter()
            try:
                slots = parse_caption(req.caption)
                if req.task == "expert":
                    value = validate("expert", expert_action(slots))
                    response = json.dumps({"action": value})
                elif req.task == "critic":
                    value = validate("critic", critic_scores(slots))
                    response = json.dumps({"scores": value})
                else:
                    raise ValueError(f"the rules teacher does not answer task {req.task!r}")
            except (CaptionParseError, ValueError) as exc:
                out.append(TeacherAnswer(req, ok=False, prompt=req.caption, error=str(exc), prompt_version=RULES_VERSION))
                continue
            ms = (time.perf_counter() - start) * 1000
            out.append(TeacherAnswer(req, ok=True, value=value, prompt=req.caption, response=response, latency_ms=ms,
                                     prompt_version=RULES_VERSION))
        return out
