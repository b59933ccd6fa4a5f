"""Prompts, answer schemas and strict parsers for the LLM teacher, one version per task.

The prompt version is part of every label key: change a prompt's text and bump its
version, and the label stage relabels under the new version while the old labels stay
queryable. A prompt gives the role, the caption, the legal actions with their sentences
and the exact answer format; answers must be one bare JSON object matching the schema.
"""

from __future__ import annotations

import json

from labels.captioner import ACTION_NAMES, ACTION_SENTENCES

PROMPT_VERSIONS = {"expert": "expert-1", "critic": "critic-1", "joint": "joint-1"}
JOINT_TASKS = ("expert", "critic")

SYSTEM = (
    "You are an expert highway driver advising the driver of an autonomous car. You are given a short "
    "description of the traffic around the car and answer only with one JSON object, no other text."
)

_ACTIONS = "\n".join(f"- {name}: {sentence}" for name, sentence in zip(ACTION_NAMES, ACTION_SENTENCES))

_TASK_TEXT = {
    "expert": (
        "Choose the single best action for the next second. Drive safely first (never crash), then fast, "
        "and prefer the rightmost lane.\n"
        'Answer format: {"action": "<one of LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER>"}'
    ),
    "critic": (
        "Score every action for the next second from -1 (dangerous or pointless) to 1 (the best choice). "
        "Drive safely first (never crash), then fast, and prefer the rightmost lane.\n"
        'Answer format: {"scores": {"LANE_LEFT": s, "IDLE": s, "LANE_RIGHT": s, "FASTER": s, "SLOWER": s}} '
        "with every s a number between -1 and 1."
    ),
    "joint": (
        "Choose the single best action for the next second, and score every action from -1 (dangerous or "
        "pointless) to 1 (the best choice). Drive safely first (never crash), then fast, and prefer the "
        "rightmost lane.\n"
        'Answer format: {"action": "<one of LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER>", "scores": '
        '{"LANE_LEFT": s, "IDLE": s, "LANE_RIGHT": s, "FASTER": s, "SLOWER": s}} with every s between -1 and 1.'
    ),
}

CAPTION_PREFIX = "Scene: "
TASK_PREFIX = "Task: "


def user_prompt(task: str, caption: str) -> str:
    """The user message; the scene and task lines are machine-findable (the test server reads them)."""
    return (
        f"{TASK_PREFIX}{task}\n{CAPTION_PREFIX}{caption}\n\nLegal actions:\n{_ACTIONS}\n\n{_TASK_TEXT[task]}"
    )


def messages(task: str, caption: str) -> list[dict]:
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user_prompt(task, caption)}]


def _scores_schema() -> dict:
    return {
        "type": "object",
        "properties": {name: {"type": "number", "minimum": -1, "maximum": 1} for name in ACTION_NAMES},
        "required": list(ACTION_NAMES),
        "additionalProperties": False,
    }


def answer_schema(task: str) -> dict:
    """JSON schema of the answer, sent as ``response_format`` where the server supports it."""
    props: dict = {}
    if task in ("expert", "joint"):
        props["action"] = {"type": "string", "enum": list(ACTION_NAMES)}
    if task in ("critic", "joint"):
        props["scores"] = _scores_schema()
    return {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}


def response_format(task: str) -> dict:
    return {"type": "json_schema", "json_schema": {"name": f"{task}_answer", "strict": True, "schema": answer_schema(task)}}


class ParseError(ValueError):
    """The model's text is not a valid answer; the raw text is kept in teacher_calls."""


def _action(value) -> int:
    if not isinstance(value, str) or value not in ACTION_NAMES:
        raise ParseError(f"action must be one of {', '.join(ACTION_NAMES)}, got {value!r}")
    return ACTION_NAMES.index(value)


def _scores(value) -> list[float]:
    if not isinstance(value, dict):
        raise ParseError(f"scores must be an object with the five actions, got {value!r}")
    missing, extra = set(ACTION_NAMES) - set(value), set(value) - set(ACTION_NAMES)
    if missing or extra:
        raise ParseError(f"scores must have exactly the five actions (missing {sorted(missing)}, extra {sorted(extra)})")
    out = []
    for name in ACTION_NAMES:
        s = value[name]
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not -1.0 <= float(s) <= 1.0:
            raise ParseError(f"score of {name} must be a number in [-1, 1], got {s!r}")
        out.append(float(s))
    return out


def parse_answer(task: str, text: str) -> dict[str, object]:
    """Strictly parse an answer: one JSON object, exactly the schema's fields.

    Returns ``{"expert": action}``, ``{"critic": scores}`` or both (joint).
    """
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, TypeError) as exc:
        raise ParseError(f"not a JSON object: {exc}") from None
    if not isinstance(obj, dict):
        raise ParseError("the answer must be a JSON object")
    wanted = set(answer_schema(task)["properties"])
    if set(obj) != wanted:
        raise ParseError(f"answer fields must be exactly {sorted(wanted)}, got {sorted(obj)}")
    out: dict[str, object] = {}
    if "action" in wanted:
        out["expert"] = _action(obj["action"])
    if "scores" in wanted:
        out["critic"] = _scores(obj["scores"])
    return out


def estimate_tokens(text: str) -> int:
    """Rough prompt-token count (about 4 characters a token for English), for --dry-run."""
    return max(1, round(len(text) / 4))
