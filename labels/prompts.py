"""Prompts, answer schemas and strict parsers for the LLM teacher, one version per task.

The prompt version is part of every label key: change a prompt's text and bump its
version, and the label stage relabels under the new version while the old labels stay
queryable. A prompt gives the role, the caption, the legal actions with their sentences
and the exact answer format; answers must be one bare JSON object matching the schema.
"""

from __future__ import annotations

import json

from labels.captioner import ACTION_NAMES, ACTION_SENTENCES

PROMPT_VERSIONS = {"expert": "expert-1", "critic": "critic-1", "joint": "joint-1", "suggest": "suggest-1",
                   "prefer": "prefer-1"}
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
    "suggest": (
        "Give {k} short, coarse driving suggestions for the next few seconds, best first, each a plain "
        "sentence of a few words (for example \"slow down and keep your distance\").\n"
        'Answer format: {{"suggestions": ["<sentence>", ...]}} with exactly {k} sentences.'
    ),
    "prefer": (
        "The driver is {preference_text}. For every action say whether it fits this driver in this "
        "situation.\n"
        'Answer format: {{"verdicts": {{"LANE_LEFT": v, "IDLE": v, "LANE_RIGHT": v, "FASTER": v, "SLOWER": v}}}} '
        'with every v either "yes" or "no".'
    ),
}

CAPTION_PREFIX = "Scene: "
TASK_PREFIX = "Task: "
PREFERENCE_PREFIX = "Preference: "
COUNT_PREFIX = "Count: "


def prompt_version(task: str, k: int = 3) -> str:
    """Label prompt version; k is part of what a suggest answer is, so it is part of the version."""
    base = PROMPT_VERSIONS[task]
    return f"{base}-k{k}" if task == "suggest" else base


def user_prompt(task: str, caption: str, k: int = 3, preference: str | None = None) -> str:
    """The user message; the task, scene, count and preference lines are machine-findable."""
    from labels.preferences import PREFERENCES

    head = f"{TASK_PREFIX}{task}\n{CAPTION_PREFIX}{caption}\n"
    text = _TASK_TEXT[task]
    if task == "suggest":
        head += f"{COUNT_PREFIX}{k}\n"
        text = text.format(k=k)
    elif task == "prefer":
        head += f"{PREFERENCE_PREFIX}{preference}\n"
        text = text.format(preference_text=PREFERENCES[preference])
    return f"{head}\nLegal actions:\n{_ACTIONS}\n\n{text}"


def messages(task: str, caption: str, k: int = 3, preference: str | None = None) -> list[dict]:
    return [{"role": "system", "content": SYSTEM},
            {"role": "user", "content": user_prompt(task, caption, k, preference)}]


def _scores_schema() -> dict:
    return {
        "type": "object",
        "properties": {name: {"type": "number", "minimum": -1, "maximum": 1} for name in ACTION_NAMES},
        "required": list(ACTION_NAMES),
        "additionalProperties": False,
    }


def answer_schema(task: str, k: int = 3) -> dict:
    """JSON schema of the answer, sent as ``response_format`` where the server supports it."""
    props: dict = {}
    if task == "suggest":
        props["suggestions"] = {"type": "array", "items": {"type": "string", "minLength": 1, "maxLength": 300},
                                "minItems": k, "maxItems": k}
    if task == "prefer":
        props["verdicts"] = {"type": "object", "additionalProperties": False, "required": list(ACTION_NAMES),
                             "properties": {n: {"type": "string", "enum": ["yes", "no"]} for n in ACTION_NAMES}}
    if task in ("expert", "joint"):
        props["action"] = {"type": "string", "enum": list(ACTION_NAMES)}
    if task in ("critic", "joint"):
        props["scores"] = _scores_schema()
    return {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}


STRUCTURED_MODES = ("json_schema", "json_object", "off")
"""How the answer schema is sent, most constrained first (``--structured auto`` tries them in this order)."""


def response_format(task: str, k: int = 3, mode: str = "json_schema") -> dict | None:
    """The ``response_format`` of a request, or None (mode ``off``: the prompt alone asks for JSON).

    ``json_schema`` is OpenAI's shape (vLLM, Ollama, llama-server and OpenAI take it);
    ``json_object`` carries the schema beside the type, the shape llama-cpp-python's server
    turns into a grammar (its 0.3.36 answers HTTP 500 to ``json_schema``). A grammar does
    not enforce number bounds, so the parser below still checks every value.
    """
    if mode == "off":
        return None
    if mode == "json_object":
        return {"type": "json_object", "schema": answer_schema(task, k)}
    if mode == "json_schema":
        return {"type": "json_schema",
                "json_schema": {"name": f"{task}_answer", "strict": True, "schema": answer_schema(task, k)}}
    raise ValueError(f"unknown structured-output mode {mode!r}; use one of {', '.join(STRUCTURED_MODES)}")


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


def _suggestions(value, k: int) -> list[str]:
    if not isinstance(value, list) or len(value) != k:
        raise ParseError(f"suggestions must be a list of exactly {k} sentences, got {value!r}")
    if not all(isinstance(t, str) and t.strip() and len(t) <= 300 for t in value):
        raise ParseError("every suggestion must be a non-empty sentence of at most 300 characters")
    return [t.strip() for t in value]


def _verdicts(value) -> list[bool]:
    if not isinstance(value, dict) or set(value) != set(ACTION_NAMES):
        raise ParseError(f"verdicts must be an object with exactly the five actions, got {value!r}")
    out = []
    for name in ACTION_NAMES:
        v = value[name]
        if v not in ("yes", "no"):
            raise ParseError(f"verdict of {name} must be \"yes\" or \"no\", got {v!r}")
        out.append(v == "yes")
    return out


def parse_answer(task: str, text: str, k: int = 3) -> dict[str, object]:
    """Strictly parse an answer: one JSON object, exactly the schema's fields.

    Returns ``{"expert": action}``, ``{"critic": scores}``, both (joint),
    ``{"suggest": sentences}`` or ``{"prefer": verdicts}``.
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
    if "suggestions" in wanted:
        out["suggest"] = _suggestions(obj["suggestions"], k)
    if "verdicts" in wanted:
        out["prefer"] = _verdicts(obj["verdicts"])
    return out


def estimate_tokens(text: str) -> int:
    """Rough prompt-token count (about 4 characters a token for English), for --dry-run."""
    return max(1, round(len(text) / 4))
