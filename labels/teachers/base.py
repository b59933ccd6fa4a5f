"""The teacher interface: a batch of (state_key, caption, task) in, validated answers out.

Every backend (the embedded rules teacher, an OpenAI-compatible HTTP server) implements
``Teacher.answer``. An answer is either a validated value or a failure with a reason; a
failure is recorded in ``teacher_calls`` and never becomes a label.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from typing import Protocol, Sequence

from labels.vocab import N_ACTIONS

TASKS = ("expert", "critic", "suggest", "prefer")
PRLL_TASKS = ("suggest", "prefer")
MAX_SUGGESTIONS = 10


@dataclass(frozen=True)
class LabelRequest:
    """One question to the teacher about one state."""

    state_key: str
    caption: str
    task: str
    preference: str | None = None
    """``prefer`` only: the preference id (e.g. ``cautious-1``, see labels/teachers/preferences.py)."""
    gate: str | None = None
    """PRLL tasks: the gate the state was asked under (``all`` when asked at every state); recorded per call."""
    slots: dict | None = field(default=None, compare=False, repr=False)
    """The state's coarse slots (``coarse_slots`` of its features, what the caption shows): the rules teacher
    and the gates read them instead of parsing the caption back. None for a request rebuilt from a file."""


@dataclass
class TeacherAnswer:
    """The outcome of one request: ``value`` is set iff ``ok``.

    ``value`` is an action index for ``expert``, a list of five scores in [-1, 1] for
    ``critic``, a list of k sentences for ``suggest`` and five yes/no booleans for ``prefer``. ``prompt`` and ``response`` are kept verbatim for ``teacher_calls``.
    """

    request: LabelRequest
    ok: bool
    value: object = None
    prompt: str = ""
    response: str = ""
    error: str | None = None
    attempts: int = 1
    latency_ms: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    prompt_version: str = ""
    call_id: str = field(default_factory=lambda: str(uuid.uuid4()))
    """One id per request sent; the answers of a joint call share it (one ``teacher_calls`` row)."""
    wire_task: str | None = None
    """The task as asked (``joint`` for a joint call); default: the request's task."""
    structured: str | None = None
    """How the answer schema was sent (json_schema, json_object, off); None for the rules teacher."""
    reason: str | None = None
    """A failure's kind, for summaries and the circuit breaker: ``connection``, ``timeout``,
    ``HTTP <status>``, ``structured output rejected``, ``bad answer``, ``bad reply``, ``cut off``,
    ``refused``, ``batch``."""


class Teacher(Protocol):
    name: str
    """The label key's ``teacher`` column, e.g. ``rules`` or ``http:qwen2.5-7b``."""
    model: str

    def prompt_version(self, task: str) -> str:
        """The label key's prompt version for answers to ``task``."""
        ...

    def answer(self, requests: Sequence[LabelRequest]) -> list[TeacherAnswer]: ...


class AnswerError(ValueError):
    """A teacher's answer failed validation."""


def validate(task: str, value: object) -> object:
    """Strictly validate an answer value for a task; raise AnswerError otherwise."""
    if task == "expert":
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < N_ACTIONS:
            raise AnswerError(f"expert action must be an integer in 0..{N_ACTIONS - 1}, got {value!r}")
        return value
    if task == "critic":
        if not isinstance(value, (list, tuple)) or len(value) != N_ACTIONS:
            raise AnswerError(f"critic answer must be {N_ACTIONS} scores, got {value!r}")
        out = []
        for s in value:
            if isinstance(s, bool) or not isinstance(s, (int, float)) or not -1.0 <= float(s) <= 1.0:
                raise AnswerError(f"critic scores must be numbers in [-1, 1], got {s!r}")
            out.append(float(s))
        return out
    if task == "suggest":
        if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= MAX_SUGGESTIONS:
            raise AnswerError(f"suggestions must be a list of 1..{MAX_SUGGESTIONS} sentences, got {value!r}")
        if not all(isinstance(t, str) and t.strip() and len(t) <= 300 for t in value):
            raise AnswerError("every suggestion must be a non-empty sentence of at most 300 characters")
        return [t.strip() for t in value]
    if task == "prefer":
        if not isinstance(value, (list, tuple)) or len(value) != N_ACTIONS or not all(isinstance(v, bool) for v in value):
            raise AnswerError(f"preference verdicts must be {N_ACTIONS} booleans, got {value!r}")
        return list(value)
    raise AnswerError(f"unknown task {task!r}")
