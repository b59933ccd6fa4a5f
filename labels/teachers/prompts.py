"""Prompts, answer schemas and strict parsers for the LLM teacher, one version per task.

The prompt version is part of every label key: change a prompt's text and bump its
version, and the label stage relabels under the new version while the old labels stay
queryable. A prompt gives the role, the caption, the legal actions with their sentences
and the exact answer format; answers must be one bare JSON object matching the schema.
"""

from __future__ import annotations

import json

from labels.caption.scene import ACTION_NAMES, ACTION_SENTENCES, parse_caption
from labels.teachers import rules
from labels.teachers.preferences import PREFERENCES

PROMPT_VERSIONS = {"expert": "expert-1", "critic": "critic-1", "joint": "joint-1", "suggest": "suggest-1",
                   "prefer": "prefer-1"}
"""The ``chat`` prompt set: a system role and instructions, for instruction-tuned models."""
JOINT_TASKS = ("expert", "critic")
PROMPT_SETS = ("chat", "base", "base-fewshot-rules")
DEFAULT_PROMPT_SET = PROMPT_SETS[0]
BASE_REVISIONS = {"critic": 2, "suggest": 2}
"""Revision 2 of the base sets' critic and suggest: the grammar allows only the SCORE_STEPS (a
270M model wrote scores of 2 and 4 into 103 of 104 answers under revision 1's bounds) and
suggestions of at most SHORT_SUGGESTION characters (revision 1's ran to ~160 tokens a call)."""
SCORE_STEPS = (-1, -0.5, 0, 0.5, 1)
SHORT_SUGGESTION = 80
"""How a request is worded (``llmppo label --prompts``): ``chat`` for instruction-tuned models;
``base`` a short zero-shot document for a small base model (Gemma 3 270M), one user turn, no
system role; ``base-fewshot-rules`` the same after five worked examples whose answers are the
*rules teacher's* (labels/teachers/rules.py), so its labels are partly the rules, as its name says."""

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


def prompt_version(task: str, k: int = 3, prompts: str = DEFAULT_PROMPT_SET) -> str:
    """Label prompt version; k is part of what a suggest answer is, so it is part of the version."""
    check_prompt_set(prompts, task)
    base = PROMPT_VERSIONS[task] if prompts == DEFAULT_PROMPT_SET else f"{task}-{prompts}-{BASE_REVISIONS.get(task, 1)}"
    return f"{base}-k{k}" if task == "suggest" else base


def check_prompt_set(prompts: str, task: str | None = None) -> None:
    if prompts not in PROMPT_SETS:
        raise ValueError(f"unknown prompt set {prompts!r}; use one of {', '.join(PROMPT_SETS)}")
    if task == "joint" and prompts != DEFAULT_PROMPT_SET:
        raise ValueError(f"joint calls have chat prompts only, not {prompts!r}")


def user_prompt(task: str, caption: str, k: int = 3, preference: str | None = None) -> str:
    """The user message; the task, scene, count and preference lines are machine-findable."""

    head = f"{TASK_PREFIX}{task}\n{CAPTION_PREFIX}{caption}\n"
    text = _TASK_TEXT[task]
    if task == "suggest":
        head += f"{COUNT_PREFIX}{k}\n"
        text = text.format(k=k)
    elif task == "prefer":
        head += f"{PREFERENCE_PREFIX}{preference}\n"
        text = text.format(preference_text=PREFERENCES[preference])
    return f"{head}\nLegal actions:\n{_ACTIONS}\n\n{text}"


def messages(task: str, caption: str, k: int = 3, preference: str | None = None,
             prompts: str = DEFAULT_PROMPT_SET) -> list[dict]:
    check_prompt_set(prompts, task)
    if prompts == DEFAULT_PROMPT_SET:
        return [{"role": "system", "content": SYSTEM},
                {"role": "user", "content": user_prompt(task, caption, k, preference)}]
    return [{"role": "user", "content": base_prompt(task, caption, k, preference, prompts == "base-fewshot-rules")}]


BASE_HEADER = (
    "Highway driving notes. An expert driver never crashes, then drives fast, then keeps to the rightmost lane.\n"
    "Actions: " + "; ".join(f"{name} = {sentence.rstrip('.').lower()}" for name, sentence in zip(ACTION_NAMES, ACTION_SENTENCES))
    + ".\n"
)
BASE_QUESTIONS = {  # the last line of a base prompt: it names the task and the answer's shape
    "expert": 'The expert\'s action, as {{"action": NAME}}:',
    "critic": 'How good each action is, from -1 (crash or pointless) to 1 (best), as {{"scores": {{NAME: -1, -0.5, 0, 0.5 or 1}}}}:',
    "suggest": 'The expert\'s {k} short driving suggestions, best first, as {{"suggestions": [sentence, ...]}}:',
    "prefer": 'Whether each action fits {preference_text}, as {{"verdicts": {{NAME: "yes" or "no"}}}}:',
}
FEWSHOT_CAPTIONS = (
    "You are in the rightmost lane of 4 lanes, driving at a moderate speed. In your lane a car is dangerously close "
    "ahead. To your left the lane is free. To your right there is no lane.",
    "You are in the leftmost lane of 4 lanes, driving at a fast speed. In your lane the road ahead is clear. "
    "To your left there is no lane. To your right the lane is free.",
    "You are in the rightmost lane of 4 lanes, driving at a moderate speed. In your lane the road ahead is clear. "
    "To your left the lane is occupied. To your right there is no lane.",
    "You are in the lane 2 from the left of 4 lanes, driving at a moderate speed. In your lane a car is dangerously "
    "close ahead. To your left the lane is occupied. To your right the lane is occupied.",
    "You are in the lane 3 from the left of 4 lanes, driving at a fast speed. In your lane you are following a "
    "slower or nearby car. To your left the lane is occupied. To your right the lane is occupied.",
)
"""The worked examples of ``base-fewshot-rules``: written in the coarse captioner's words;
their answers are computed by the rules teacher (tests/labels/test_prompts.py checks that
they parse and cover every action)."""


def base_prompt(task: str, caption: str, k: int = 3, preference: str | None = None, fewshot: bool = False) -> str:
    """A short document a base model continues: header, optional rules examples, the scene, the question."""

    question = BASE_QUESTIONS[task].format(k=k, preference_text=PREFERENCES[preference] if task == "prefer" else "")
    text = BASE_HEADER
    if fewshot:
        for example in FEWSHOT_CAPTIONS:
            text += f"\n{CAPTION_PREFIX}{example}\n{question} {json.dumps(rules_answer(task, example, k, preference))}\n"
    return text + f"\n{CAPTION_PREFIX}{caption}\n{question}"


def rules_answer(task: str, caption: str, k: int = 3, preference: str | None = None) -> dict:
    """The rules teacher's answer to a caption, in the answer schema (the few-shot examples)."""

    slots = parse_caption(caption)
    if task == "expert":
        return {"action": ACTION_NAMES[rules.expert_action(slots)]}
    if task == "critic":
        return {"scores": dict(zip(ACTION_NAMES, rules.critic_scores(slots)))}
    if task == "suggest":
        return {"suggestions": rules.suggestions(slots, k)}
    verdicts = rules.preference_verdicts(slots, preference or "")
    return {"verdicts": {name: "yes" if v else "no" for name, v in zip(ACTION_NAMES, verdicts)}}


def _scores_schema(steps: bool = False) -> dict:
    score = {"enum": list(SCORE_STEPS)} if steps else {"type": "number", "minimum": -1, "maximum": 1}
    return {
        "type": "object",
        "properties": {name: dict(score) for name in ACTION_NAMES},
        "required": list(ACTION_NAMES),
        "additionalProperties": False,
    }


def answer_schema(task: str, k: int = 3, prompts: str = DEFAULT_PROMPT_SET) -> dict:
    """JSON schema of the answer, sent as ``response_format`` where the server supports it.

    The base sets' schema is tighter (BASE_REVISIONS): a grammar keeps a small model inside it."""
    base = prompts != DEFAULT_PROMPT_SET
    props: dict = {}
    if task == "suggest":
        props["suggestions"] = {"type": "array", "minItems": k, "maxItems": k, "items": {
            "type": "string", "minLength": 1, "maxLength": SHORT_SUGGESTION if base else 300}}
    if task == "prefer":
        props["verdicts"] = {"type": "object", "additionalProperties": False, "required": list(ACTION_NAMES),
                             "properties": {n: {"type": "string", "enum": ["yes", "no"]} for n in ACTION_NAMES}}
    if task in ("expert", "joint"):
        props["action"] = {"type": "string", "enum": list(ACTION_NAMES)}
    if task in ("critic", "joint"):
        props["scores"] = _scores_schema(base)
    return {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}


STRUCTURED_MODES = ("json_schema", "json_object", "off")
"""How the answer schema is sent, most constrained first (``--structured auto`` tries them in this order)."""


def response_format(task: str, k: int = 3, mode: str = "json_schema", prompts: str = DEFAULT_PROMPT_SET) -> dict | None:
    """The ``response_format`` of a request, or None (mode ``off``: the prompt alone asks for JSON).

    ``json_schema`` is OpenAI's shape (vLLM, Ollama, llama-server and OpenAI take it);
    ``json_object`` carries the schema beside the type, the shape llama-cpp-python's server
    turns into a grammar (its 0.3.36 answers HTTP 500 to ``json_schema``). A grammar does
    not enforce number bounds, so the parser below still checks every value.
    """
    if mode == "off":
        return None
    if mode == "json_object":
        return {"type": "json_object", "schema": answer_schema(task, k, prompts)}
    if mode == "json_schema":
        return {"type": "json_schema",
                "json_schema": {"name": f"{task}_answer", "strict": True, "schema": answer_schema(task, k, prompts)}}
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
    return [" ".join(t.split()) for t in value]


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
        obj = json.loads(text, strict=False)  # a raw newline inside a string (a grammar lets one through) is kept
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
