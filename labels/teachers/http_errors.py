"""What went wrong with an HTTP teacher call, said so that a user can act on it.

Error bodies come in several shapes (OpenAI's, vLLM's, Ollama's, FastAPI's); ``error_message``
finds the server's own words in any of them. The exceptions say what the client does next:
retry (``RetryableError``), give up on this call (``FinalError``), change the structured-output
mode (``StructuredRejected``) or stop the run (``TeacherUnavailable``). ``CircuitBreaker``
turns a run of same-kind failures into a stop.
"""

from __future__ import annotations

import json
from typing import Sequence

from labels.teachers.base import TeacherAnswer

ERROR_CHARS = 300
"""Characters of a server's error message kept in ``teacher_calls.error`` and printed."""
BREAKER_REASONS = ("connection", "timeout", "structured output rejected") + tuple(f"HTTP {s}" for s in range(400, 600))
"""Failures that say the server or the request settings (not the state, not the model's answer)
are the problem: a run of them trips the breaker. Bad answers never do."""
_FORMAT_WORDS = ("response_format", "json_schema", "json_object")


def error_message(text: str, limit: int = ERROR_CHARS) -> str:
    """The message of an error body, on one line and truncated.

    OpenAI, llama.cpp and Ollama put it in ``error.message``, vLLM (before 0.8) in
    ``message``, vLLM's auth check and older Ollama in ``error`` (a string), FastAPI (llama-cpp-python's
    auth) in ``detail``; anything else is kept as it came.
    """
    msg: object = text
    try:
        obj = json.loads(text)
    except (ValueError, TypeError):
        obj = None
    if isinstance(obj, dict):
        err = obj.get("error")
        if isinstance(err, dict) and err.get("message"):
            msg = err["message"]
        elif isinstance(err, str) and err:
            msg = err
        elif obj.get("message"):
            msg = obj["message"]
        elif obj.get("detail"):
            msg = obj["detail"]
    if not isinstance(msg, str):
        msg = json.dumps(msg)
    msg = " ".join(msg.split()) or "(empty body)"
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


def names_response_format(text: str) -> bool:
    """Does an error body blame the response_format we sent? (llama-cpp-python 0.3.36: HTTP 500
    "Input should be 'text' or 'json_object'" at ``('body', 'response_format', 'type')``.)"""
    low = text.lower()
    return any(word in low for word in _FORMAT_WORDS)


def mode_remedy(mode: str) -> str:
    alt = "json_object (llama-cpp-python's server), " if mode == "json_schema" else ""
    return f"; use --structured auto, or {alt}off"


def transport_cause(exc: Exception) -> str:
    text = str(exc) or type(exc).__name__
    if "refused" in text.lower() or "all connection attempts failed" in text.lower():
        return "connection refused: nothing listens there"
    return f"{type(exc).__name__}: {text}"


class RetryableError(Exception):
    def __init__(self, message: str, retry_after: float | None = None, reason: str = "connection",
                 response_text: str = "") -> None:
        super().__init__(message)
        self.retry_after = retry_after
        self.reason = reason
        self.response_text = response_text


class FinalError(Exception):
    """A failure that another attempt would not fix (4xx, a bad answer)."""

    def __init__(self, message: str, response_text: str = "", reason: str = "bad reply",
                 status: int | None = None) -> None:
        super().__init__(message)
        self.response_text = response_text
        self.reason = reason
        self.status = status


class StructuredRejected(Exception):
    """The server refused the ``response_format`` we sent (a 400, 422 or 500 whose body names it).

    Another attempt in the same mode would get the same answer: ``auto`` moves to the next
    mode, an explicit mode fails the call at once.
    """

    def __init__(self, mode: str, message: str, response_text: str) -> None:
        super().__init__(message)
        self.mode = mode
        self.response_text = response_text


class TeacherUnavailable(Exception):
    """This server cannot do the run's job (unreachable, key refused, unknown model, a run of
    failures of one kind): the label stage stops and exits 1 with this one-line message."""


class CircuitBreaker:
    """Trips after ``limit`` calls in a row failed with the same server-side reason.

    Each call has already had all its attempts (with backoff) when it counts here, so a run of
    them means the server (or a setting every request shares), not one state, is the problem.
    Bad answers never count: a weak model failing validation is worth recording state by state.
    """

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.reason: str | None = None
        self.count = 0
        self.first_error: str | None = None
        self.open = False

    def record(self, answers: Sequence[TeacherAnswer]) -> None:
        a = answers[0]
        if a.ok or a.reason not in BREAKER_REASONS:
            self.reason, self.count = None, 0
            return
        if a.reason != self.reason:
            self.reason, self.count, self.first_error = a.reason, 0, a.error
        self.count += 1
        if self.limit and self.count >= self.limit:
            self.open = True

    def message(self, unsent: int) -> str:
        return (f"stopped after {self.count} calls in a row failed with {self.reason} (first: {self.first_error}); "
                f"{unsent} calls were not sent. Fix the server, then run again with --retry-failed to ask the "
                "failed ones again")
