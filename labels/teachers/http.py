"""The ``http`` teacher: any OpenAI-compatible ``/v1/chat/completions`` server over httpx.

Works with vLLM, Ollama, a llama.cpp server, LM Studio and OpenAI. What a trusted client
does, and nothing clever:

- bounded concurrency (a semaphore, and a connection pool of the same size);
- an overall deadline per attempt (``asyncio.timeout``): httpx's read timeout restarts on
  every byte, so a slow-drip server would otherwise hold a request forever;
- retries on 408/409/429/5xx, timeouts and connection errors, exponential backoff with
  full jitter, ``Retry-After`` honoured (seconds or an HTTP date) and capped; never on
  other 4xx; at most ``max_attempts`` attempts;
- temperature 0 and a fixed seed; the answer schema as ``response_format`` in the shape the
  server takes (``--structured auto|json_schema|json_object|off``), and strict parsing either
  way (a grammar keeps the JSON's shape, not its number bounds);
- a preflight before the first state (``preflight``): ``GET /models`` and one probe call,
  so an unreachable server, a refused key or an unknown model stop the run at once with
  one line that says what to do, and ``auto`` settles on a mode once;
- a circuit breaker: after ``breaker`` calls in a row fail the same way (connection,
  timeout, one HTTP status) the run stops instead of working through every state.

Answers are yielded as they arrive, so the label stage can store each one at once. The
API key is sent in the Authorization header and is nowhere else: not in ``repr``, errors,
logs or ``teacher_calls`` (a server that echoes it in an error body is redacted).
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import os
import random
import socket
import ssl
import time
import uuid
from dataclasses import dataclass
from typing import AsyncIterator, Sequence

import httpx

from labels import vocab
from labels.teachers.base import LabelRequest, TeacherAnswer
from labels.teachers.http_errors import (
    CircuitBreaker,
    FinalError,
    RetryableError,
    StructuredRejected,
    TeacherUnavailable,
    error_message,
    mode_remedy,
    names_response_format,
    transport_cause,
)
from labels.teachers.prompts import (
    DEFAULT_PROMPT_SET,
    PROMPT_VERSIONS,
    STRUCTURED_MODES,
    ParseError,
    check_prompt_set,
    messages,
    parse_answer,
    prompt_version,
    response_format,
)

RETRY_STATUSES = {408, 409, 429} | set(range(500, 600))
STRUCTURED = ("auto",) + STRUCTURED_MODES
BODY_CHARS = 2000
"""Characters of a failed reply's body kept in ``teacher_calls.response``."""
PREFLIGHT_S = 5.0
"""Connect and read limit of ``GET /models``: nothing listening must stop a run within seconds."""


API_KEY_VARS = ("LLMPPO_API_KEY", "OPENAI_API_KEY")
"""Where the API key comes from, first set wins; nowhere else."""


def api_key_from_env() -> str | None:
    return next((os.environ[k] for k in API_KEY_VARS if os.environ.get(k)), None)


@dataclass
class HttpTeacherConfig:
    """Settings of the HTTP teacher (the API key comes from the environment only)."""

    base_url: str = "http://127.0.0.1:8000/v1"
    """Server root including /v1, e.g. http://localhost:11434/v1 for Ollama."""
    model: str = "default"
    """Model name the server knows (vLLM: the served model; Ollama: e.g. qwen2.5:7b)."""
    concurrency: int = 8
    """Requests in flight at once."""
    deadline_s: float = 60.0
    """Overall limit for one attempt (connect + send + the whole answer)."""
    max_attempts: int = 4
    backoff_base_s: float = 0.5
    backoff_max_s: float = 20.0
    retry_after_max_s: float = 60.0
    """Longest Retry-After we honour; longer values are capped."""
    structured: str = "auto"
    """How to send the answer schema: json_schema (OpenAI, vLLM, Ollama, llama-server), json_object
    (the schema beside ``type``: llama-cpp-python's server), off (the prompt only), or auto: the
    first of those the server accepts, settled by the preflight."""
    breaker: int = 10
    """Stop the run after this many calls in a row fail the same way (connection, timeout, one HTTP
    status); 0: never. Bad answers do not count."""
    max_tokens: int = 200
    seed: int = 0
    joint: bool = False
    """Ask for every task in one call per state (the caption is sent once, not once per task)."""
    k: int = 3
    """Suggestions per state for the PRLL suggest task."""
    prompts: str = DEFAULT_PROMPT_SET
    """The prompt set (labels/teachers/prompts.py PROMPT_SETS): chat for instruction-tuned models, base or
    base-fewshot-rules for a small base model; each has prompt versions of its own."""
    # No api_key field on purpose: configs are saved (runs table, JSON files), keys must not be.

    def validate(self) -> None:
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"base URL must start with http:// or https://, got {self.base_url!r}")
        if self.concurrency < 1 or self.max_attempts < 1 or self.deadline_s <= 0:
            raise ValueError("concurrency and max_attempts must be >= 1 and deadline_s > 0")
        if self.structured == "schema":  # the name before json_object existed
            self.structured = "json_schema"
        if self.structured not in STRUCTURED:
            raise ValueError(f"structured must be one of {', '.join(STRUCTURED)}, got {self.structured!r}")
        if self.breaker < 0:
            raise ValueError("breaker must be >= 0 (0: never stop early)")
        check_prompt_set(self.prompts, "joint" if self.joint else None)


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a Retry-After header: delta-seconds or an HTTP date."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (now if now is not None else time.time()))


@dataclass
class PreflightResult:
    structured: str
    """The mode the run uses (auto: the first one the server accepted)."""
    models: list[str] | None
    """What ``GET /models`` listed; None where the server has no such list."""
    notes: list[str]
    """Lines worth printing (why a mode was passed over, a model the list did not name)."""
    answers: list[TeacherAnswer]
    """The probe call's answers: it is a real request for the run's first state."""


_DONE = object()


class HttpTeacher:
    """Teacher over an OpenAI-compatible chat completions server."""

    def __init__(self, config: HttpTeacherConfig, api_key: str | None = None) -> None:
        config.validate()
        self.config = config
        self.__api_key = api_key if api_key is not None else api_key_from_env()  # never stored or printed
        self.name = f"http:{config.model}"
        self.model = config.model
        self.mode = "joint" if config.joint else "per-task"
        self.structured = STRUCTURED_MODES[0] if config.structured == "auto" else config.structured
        """The structured-output mode requests go out with now (auto moves past refused ones)."""
        self.rejected: dict[str, str] = {}
        """auto: the modes the server refused, with its answer."""
        self.breaker = CircuitBreaker(config.breaker)
        self._verify: ssl.SSLContext | bool | None = None
        self._listed: tuple[list[str] | None, list[str]] | None = None  # GET /models: (models, notes)

    def __repr__(self) -> str:
        return f"HttpTeacher(base_url={self.config.base_url!r}, model={self.model!r})"

    def prompt_version(self, task: str) -> str:
        if self.config.joint and task in ("expert", "critic", "joint"):
            return PROMPT_VERSIONS["joint"]
        return prompt_version(task, self.config.k, self.config.prompts)

    def wire_task(self, task: str) -> str:
        return "joint" if self.config.joint and task in ("expert", "critic") else task

    def prompt_text(self, task: str, caption: str, preference: str | None = None) -> str:
        """What the messages of a request say, joined (teacher_calls.prompt, --dry-run's token estimate)."""
        return "\n".join(m["content"] for m in messages(task, caption, self.config.k, preference, self.config.prompts))

    @property
    def url(self) -> str:
        return self.config.base_url.rstrip("/") + "/chat/completions"

    def body(self, task: str, caption: str, preference: str | None = None, mode: str | None = None) -> dict:
        wire_task = "joint" if task == "joint" else self.wire_task(task)
        body = {
            "model": self.model,
            "messages": messages(wire_task, caption, self.config.k, preference, self.config.prompts),
            "temperature": 0,
            "seed": self.config.seed,
            "max_tokens": self.config.max_tokens,
        }
        fmt = response_format(wire_task, self.config.k, mode or self.structured, self.config.prompts)
        if fmt is not None:
            body["response_format"] = fmt
        return body

    def _headers(self) -> dict:
        h = {"Content-Type": "application/json"}
        if self.__api_key:
            h["Authorization"] = f"Bearer {self.__api_key}"
        return h

    def _redact(self, text: str) -> str:
        """A server may echo the key in an error body; nothing we keep or print may hold it."""
        key = self.__api_key
        return text.replace(key, "[API key]") if key and text and key in text else text

    def _client(self) -> httpx.AsyncClient:
        """A client with one keep-alive connection (see ``stream``)."""
        if self._verify is None:
            # one TLS context for all workers: loading the CA bundle costs ~40 ms per client
            self._verify = ssl.create_default_context() if self.url.startswith("https://") else False
        # TCP_NODELAY: a request goes out as headers + body; Nagle would hold the body for an ACK
        transport = httpx.AsyncHTTPTransport(verify=self._verify,
                                             limits=httpx.Limits(max_connections=1, max_keepalive_connections=1),
                                             socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)])
        return httpx.AsyncClient(transport=transport, timeout=httpx.Timeout(self.config.deadline_s))

    # ------------------------------------------------------------ one request
    async def _attempt(self, client: httpx.AsyncClient, body: dict, mode: str) -> tuple[dict, str]:
        try:
            async with asyncio.timeout(self.config.deadline_s):
                resp = await client.post(self.url, json=body, headers=self._headers())
                text = resp.text
        except TimeoutError:
            raise RetryableError(f"no complete answer within the {self.config.deadline_s:g} s deadline",
                                 reason="timeout") from None
        except httpx.TimeoutException as exc:
            raise RetryableError(f"timeout ({type(exc).__name__})", reason="timeout") from None
        except httpx.TransportError as exc:
            raise RetryableError(self._redact(f"connection error ({type(exc).__name__}: {exc})"),
                                 reason="connection") from None
        status = resp.status_code
        if status >= 400:
            text = self._redact(text)
            what = f"HTTP {status}: {error_message(text)}"
            if mode != "off" and status in (400, 422, 500) and names_response_format(text):
                raise StructuredRejected(mode, what, text)
            if status in RETRY_STATUSES:
                raise RetryableError(what, parse_retry_after(resp.headers.get("retry-after")), reason=f"HTTP {status}",
                                     response_text=text)
            raise FinalError(what, text, reason=f"HTTP {status}", status=status)
        try:
            payload = resp.json()
        except ValueError:
            raise FinalError("the server's reply is not JSON", self._redact(text), reason="bad reply") from None
        return payload, text

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(retry_after, self.config.retry_after_max_s)
        cap = min(self.config.backoff_max_s, self.config.backoff_base_s * 2 ** (attempt - 1))
        return random.uniform(cap / 2, cap)  # jitter keeps retries of many requests apart

    def _downgrade(self, rejected: str, why: str) -> bool:
        """auto only: move past a mode the server refused; True if the request should go out again.

        Requests in flight may be refused together: only the first moves the mode on, the
        others are simply sent again in the mode that is current by then.
        """
        if self.config.structured != "auto":
            return False
        if STRUCTURED_MODES.index(self.structured) <= STRUCTURED_MODES.index(rejected):
            self.structured = STRUCTURED_MODES[STRUCTURED_MODES.index(rejected) + 1]
            self.rejected[rejected] = why
        return True

    async def ask(self, client: httpx.AsyncClient, req: LabelRequest) -> list[TeacherAnswer]:
        """One state: the answers for its task (or for every task, in joint mode)."""
        started = time.perf_counter()
        attempts, error, raw, reason = 0, None, "", None
        payload = None
        mode = self.structured
        while attempts < self.config.max_attempts:
            attempts += 1
            mode = self.structured
            try:
                payload, raw = await self._attempt(client, self.body(req.task, req.caption, req.preference, mode), mode)
                break
            except StructuredRejected as exc:
                if self._downgrade(mode, str(exc)):
                    attempts -= 1  # the mode was wrong, not the request: send it again in the next mode
                    continue
                error, raw, reason = f"{exc}{mode_remedy(mode)}", exc.response_text, "structured output rejected"
                break
            except RetryableError as exc:
                error, raw, reason = str(exc), exc.response_text, exc.reason
                if attempts < self.config.max_attempts:
                    await asyncio.sleep(self._backoff(attempts, exc.retry_after))
            except FinalError as exc:
                error, raw, reason = str(exc), exc.response_text, exc.reason
                break
        latency = (time.perf_counter() - started) * 1000
        if payload is None:
            return self.interpret(req, None, raw[:BODY_CHARS], attempts, latency,
                                  f"failed after {attempts} attempt(s): {error}", reason=reason, structured=mode)
        return self.interpret(req, payload, raw, attempts, latency, structured=mode)

    def interpret(self, req: LabelRequest, payload: dict | None, raw: str, attempts: int, latency: float,
                  error: str | None = None, prompt_version: str | None = None, reason: str | None = None,
                  structured: str | None = None) -> list[TeacherAnswer]:
        """Turn a chat-completions reply (or a transport failure) into validated answers or failures.

        Shared by live requests and ``--import-batch`` results. A request whose task is
        ``joint`` (or any request in joint mode) yields one answer per task.
        """
        wire_task = "joint" if req.task == "joint" else self.wire_task(req.task)
        prompt = self.prompt_text(wire_task, req.caption, req.preference)
        tasks = ("expert", "critic") if wire_task == "joint" else (req.task,)
        structured = structured or self.structured

        call_id, pv = str(uuid.uuid4()), prompt_version or self.prompt_version(wire_task)
        call_task = vocab.call_task(wire_task, req.preference)

        def fail(msg: str, why: str, response: str = raw, usage: dict | None = None) -> list[TeacherAnswer]:
            return [TeacherAnswer(LabelRequest(req.state_key, req.caption, t, req.preference), ok=False, prompt=prompt,
                                  response=response, error=msg, attempts=attempts, latency_ms=latency,
                                  prompt_tokens=(usage or {}).get("prompt_tokens"),
                                  completion_tokens=(usage or {}).get("completion_tokens"),
                                  prompt_version=pv, call_id=call_id, wire_task=call_task, structured=structured,
                                  reason=why) for t in tasks]

        if payload is None:
            return fail(error or "no reply", reason or "bad reply")
        usage = payload.get("usage") or {} if isinstance(payload, dict) else {}
        try:
            choice = payload["choices"][0]
            message = choice.get("message") or {}
            content = message.get("content")
            finish = choice.get("finish_reason")
        except (KeyError, IndexError, TypeError, AttributeError):
            return fail("the reply has no choices[0].message", "bad reply", usage=usage)
        if message.get("refusal"):
            return fail(f"the model refused: {message['refusal']}", "refused", json.dumps(message), usage)
        if finish == "length":
            return fail("the answer was cut off (finish_reason = length)", "cut off", content or "", usage)
        if not isinstance(content, str):
            return fail("the reply has no text content", "bad reply", json.dumps(message), usage)
        try:
            values = parse_answer(wire_task, content, self.config.k)
        except ParseError as exc:
            return fail(f"bad answer: {exc}", "bad answer", content, usage)
        return [TeacherAnswer(LabelRequest(req.state_key, req.caption, t, req.preference), ok=True, value=values[t],
                              prompt=prompt, response=content, attempts=attempts, latency_ms=latency,
                              prompt_tokens=usage.get("prompt_tokens"), completion_tokens=usage.get("completion_tokens"),
                              prompt_version=pv, call_id=call_id, wire_task=call_task, structured=structured)
                for t in tasks]

    # ------------------------------------------------------------ preflight
    async def preflight(self, req: LabelRequest) -> PreflightResult:
        """Before any other state is sent: can this server do the job, and in which mode?

        ``GET {base}/models`` (where the server has it) finds a server that is not there, or
        refuses the key, within seconds; then ``req`` goes out as the probe call (a real
        request: its answer is kept), trying the structured modes in order under ``auto``.
        Raises TeacherUnavailable with a one-line cause and remedy.
        """
        if self._listed is None:
            await self.list_models()
        models, notes = self._listed
        notes = list(notes)
        async with self._client() as client:
            answers = await self._probe(client, req, models)
        for mode, why in self.rejected.items():
            notes.append(f"the server refused response_format {mode} ({why})")
        if models is not None and self.model not in models:
            notes.append(f"the server lists {', '.join(models[:5]) or 'no models'}, not {self.model!r}, and answered "
                         "anyway (llama.cpp serves its one model under any name)")
        return PreflightResult(self.structured, models, notes, answers)

    def _auth_message(self, where: str, status: int, text: str) -> str:
        if self.__api_key:
            remedy = "the key in LLMPPO_API_KEY (or OPENAI_API_KEY) was refused: set one this server accepts"
        else:
            remedy = "this server wants an API key: set LLMPPO_API_KEY (or OPENAI_API_KEY)"
        return f"the server refused the request ({where}: HTTP {status}: {error_message(text)}); {remedy}"

    async def list_models(self) -> list[str] | None:
        """``GET {base}/models``, the preflight's first half: an unreachable server or a refused key
        raises TeacherUnavailable within ~PREFLIGHT_S; None where the server has no such list."""
        notes: list[str] = []
        async with self._client() as client:
            models = await self._list_models(client, notes)
        self._listed = (models, notes)
        return models

    async def _list_models(self, client: httpx.AsyncClient, notes: list[str]) -> list[str] | None:
        url = self.config.base_url.rstrip("/") + "/models"
        try:
            async with asyncio.timeout(2 * PREFLIGHT_S):  # a slow drip as well
                resp = await client.get(url, headers=self._headers(), timeout=httpx.Timeout(PREFLIGHT_S))
                text = resp.text
        except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
            raise TeacherUnavailable(self._redact(
                f"cannot reach the teacher server at {self.config.base_url} ({transport_cause(exc)}); start the "
                "server, or fix --base-url / LLMPPO_BASE_URL")) from None
        except (TimeoutError, httpx.TransportError) as exc:
            notes.append(f"GET {url} did not answer ({type(exc).__name__}); the first call decides")
            return None
        if resp.status_code in (401, 403):
            raise TeacherUnavailable(self._auth_message(f"GET {url}", resp.status_code, self._redact(text)))
        if resp.status_code != 200:
            return None  # not every server lists its models: the probe call decides
        try:
            return [str(m["id"]) for m in resp.json()["data"]]
        except (ValueError, KeyError, TypeError):
            return None

    async def _probe(self, client: httpx.AsyncClient, req: LabelRequest, models: list[str] | None) -> list[TeacherAnswer]:
        """The first request, sent as any other (auto moves past refused modes in ``ask``); what
        no other state could fix stops the run. Anything else is that state's answer or failure."""
        answers = await self.ask(client, req)
        a = answers[0]
        said = error_message(a.response)
        if a.reason in ("HTTP 401", "HTTP 403"):
            raise TeacherUnavailable(self._auth_message(f"POST {self.url}", int(a.reason[5:]), a.response))
        if a.reason == "HTTP 404":
            if models:
                raise TeacherUnavailable(f"the server does not serve model {self.model!r} (HTTP 404: {said}); it "
                                         f"serves {', '.join(models[:10])}: pass one as --model")
            raise TeacherUnavailable(f"the server does not serve model {self.model!r}, or there is no {self.url} "
                                     f"(HTTP 404: {said}); check --model and that --base-url ends in /v1")
        if a.reason == "structured output rejected":  # its error ends with the remedy
            detail = a.error.removeprefix(f"failed after {a.attempts} attempt(s): ")
            raise TeacherUnavailable(f"the server does not take response_format {a.structured}: {detail}")
        self.breaker.record(answers)
        return answers

    # ------------------------------------------------------------ many requests
    async def stream(self, requests: Sequence[LabelRequest]) -> AsyncIterator[list[TeacherAnswer]]:
        """Yield each state's answers as soon as they arrive (completion order).

        ``concurrency`` workers pull requests from one queue, each over its own client with a
        single keep-alive connection. One shared pool of N connections would do the same job,
        but httpcore matches queued requests to connections in O(N^2) per event: at N = 16
        that cost more CPU than the requests themselves (measured in benchmarks/).

        When the circuit breaker trips, the workers take no new request; the answers of the
        calls in flight are still yielded, then TeacherUnavailable is raised.
        """
        queue: asyncio.Queue = asyncio.Queue()
        for r in requests:
            queue.put_nowait(r)
        results: asyncio.Queue = asyncio.Queue()
        n = min(self.config.concurrency, max(len(requests), 1))

        async def worker() -> None:
            try:
                async with self._client() as client:
                    while not self.breaker.open:
                        try:
                            req = queue.get_nowait()
                        except asyncio.QueueEmpty:
                            break
                        answers = await self.ask(client, req)
                        self.breaker.record(answers)  # here, not in the consumer: it may be busy committing
                        results.put_nowait(answers)
            except BaseException as exc:  # surface a bug instead of hanging the consumer
                results.put_nowait(exc)
                raise
            results.put_nowait(_DONE)

        workers = [asyncio.ensure_future(worker()) for _ in range(n)]
        try:
            done = 0
            while done < n:
                item = await results.get()
                if item is _DONE:
                    done += 1
                    continue
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            for w in workers:
                w.cancel()
            await asyncio.gather(*workers, return_exceptions=True)
        if self.breaker.open:
            raise TeacherUnavailable(self.breaker.message(queue.qsize()))

    def answer(self, requests: Sequence[LabelRequest]) -> list[TeacherAnswer]:
        """Synchronous batch interface (the ``Teacher`` protocol)."""

        async def collect():
            out = []
            async for answers in self.stream(requests):
                out.extend(answers)
            return out

        return asyncio.run(collect())
