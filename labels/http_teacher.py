"""The ``http`` teacher: any OpenAI-compatible ``/v1/chat/completions`` server over httpx.

Works with vLLM, Ollama, a llama.cpp server, LM Studio and OpenAI. What a trusted client
does, and nothing clever:

- bounded concurrency (a semaphore, and a connection pool of the same size);
- an overall deadline per attempt (``asyncio.timeout``): httpx's read timeout restarts on
  every byte, so a slow-drip server would otherwise hold a request forever;
- retries on 408/409/429/5xx, timeouts and connection errors, exponential backoff with
  full jitter, ``Retry-After`` honoured (seconds or an HTTP date) and capped; never on
  other 4xx; at most ``max_attempts`` attempts;
- temperature 0 and a fixed seed; a JSON schema as ``response_format`` unless the server
  rejects it (then plain JSON instructions), and strict parsing either way.

Answers are yielded as they arrive, so the label stage can store each one at once. The
API key is sent in the Authorization header and is nowhere else: not in ``repr``, errors,
logs or ``teacher_calls``.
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

from labels.prompts import PROMPT_VERSIONS, ParseError, messages, parse_answer, prompt_version, response_format, user_prompt
from labels.teacher import LabelRequest, TeacherAnswer

RETRY_STATUSES = {408, 409, 429} | set(range(500, 600))


def api_key_from_env() -> str | None:
    return os.environ.get("LLMPPO_API_KEY") or os.environ.get("OPENAI_API_KEY") or None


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
    """auto (JSON schema, falling back if the server rejects it) | schema | off."""
    max_tokens: int = 200
    seed: int = 0
    joint: bool = False
    """Ask for every task in one call per state (the caption is sent once, not once per task)."""
    k: int = 3
    """Suggestions per state for the PRLL suggest task."""
    # No api_key field on purpose: configs are saved (runs table, JSON files), keys must not be.

    def validate(self) -> None:
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"base URL must start with http:// or https://, got {self.base_url!r}")
        if self.concurrency < 1 or self.max_attempts < 1 or self.deadline_s <= 0:
            raise ValueError("concurrency and max_attempts must be >= 1 and deadline_s > 0")
        if self.structured not in ("auto", "schema", "off"):
            raise ValueError(f"structured must be auto, schema or off, got {self.structured!r}")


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


class RetryableError(Exception):
    def __init__(self, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class FinalError(Exception):
    """A failure that another attempt would not fix (4xx, a bad answer)."""

    def __init__(self, message: str, response_text: str = "") -> None:
        super().__init__(message)
        self.response_text = response_text


class HttpTeacher:
    """Teacher over an OpenAI-compatible chat completions server."""

    def __init__(self, config: HttpTeacherConfig, api_key: str | None = None) -> None:
        config.validate()
        self.config = config
        self.__api_key = api_key if api_key is not None else api_key_from_env()  # never stored or printed
        self.name = f"http:{config.model}"
        self.model = config.model
        self.mode = "joint" if config.joint else "per-task"
        self._schema_ok = config.structured != "off"

    def __repr__(self) -> str:
        return f"HttpTeacher(base_url={self.config.base_url!r}, model={self.model!r})"

    def prompt_version(self, task: str) -> str:
        if self.config.joint and task in ("expert", "critic", "joint"):
            return PROMPT_VERSIONS["joint"]
        return prompt_version(task, self.config.k)

    def wire_task(self, task: str) -> str:
        return "joint" if self.config.joint and task in ("expert", "critic") else task

    @property
    def url(self) -> str:
        return self.config.base_url.rstrip("/") + "/chat/completions"

    def body(self, task: str, caption: str, preference: str | None = None) -> dict:
        wire_task = "joint" if task == "joint" else self.wire_task(task)
        body = {
            "model": self.model,
            "messages": messages(wire_task, caption, self.config.k, preference),
            "temperature": 0,
            "seed": self.config.seed,
            "max_tokens": self.config.max_tokens,
        }
        if self._schema_ok:
            body["response_format"] = response_format(wire_task, self.config.k)
        return body

    def _headers(self) -> dict:
        h = {"Content-Type": "application/json"}
        if self.__api_key:
            h["Authorization"] = f"Bearer {self.__api_key}"
        return h

    # ------------------------------------------------------------ one request
    async def _attempt(self, client: httpx.AsyncClient, body: dict) -> tuple[dict, str]:
        try:
            async with asyncio.timeout(self.config.deadline_s):
                resp = await client.post(self.url, json=body, headers=self._headers())
                text = resp.text
        except TimeoutError:
            raise RetryableError(f"no complete answer within the {self.config.deadline_s:g} s deadline") from None
        except httpx.TimeoutException as exc:
            raise RetryableError(f"timeout ({type(exc).__name__})") from None
        except httpx.TransportError as exc:
            raise RetryableError(f"connection error ({type(exc).__name__}: {exc})") from None
        if resp.status_code in RETRY_STATUSES:
            raise RetryableError(f"HTTP {resp.status_code}", parse_retry_after(resp.headers.get("retry-after")))
        if resp.status_code >= 400:
            if resp.status_code == 400 and "response_format" in body and self.config.structured == "auto" \
                    and ("response_format" in text or "json_schema" in text):
                raise _SchemaRejected()
            raise FinalError(f"HTTP {resp.status_code}: {text[:300]}", text)
        try:
            payload = resp.json()
        except ValueError:
            raise FinalError("the server's reply is not JSON", text) from None
        return payload, text

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(retry_after, self.config.retry_after_max_s)
        cap = min(self.config.backoff_max_s, self.config.backoff_base_s * 2 ** (attempt - 1))
        return random.uniform(cap / 2, cap)  # jitter keeps retries of many requests apart

    async def ask(self, client: httpx.AsyncClient, req: LabelRequest) -> list[TeacherAnswer]:
        """One state: the answers for its task (or for every task, in joint mode)."""
        started = time.perf_counter()
        attempts, error, raw = 0, None, ""
        payload = None
        while attempts < self.config.max_attempts:
            attempts += 1
            try:
                payload, raw = await self._attempt(client, self.body(req.task, req.caption, req.preference))
                break
            except _SchemaRejected:
                self._schema_ok = False  # this server takes no JSON schema: plain JSON from now on
                attempts -= 1
                continue
            except RetryableError as exc:
                error = str(exc)
                if attempts < self.config.max_attempts:
                    await asyncio.sleep(self._backoff(attempts, exc.retry_after))
            except FinalError as exc:
                error, raw = str(exc), exc.response_text
                break
        latency = (time.perf_counter() - started) * 1000
        if payload is None:
            return self.interpret(req, None, raw, attempts, latency, f"failed after {attempts} attempt(s): {error}")
        return self.interpret(req, payload, raw, attempts, latency)

    def interpret(self, req: LabelRequest, payload: dict | None, raw: str, attempts: int, latency: float,
                  error: str | None = None, prompt_version: str | None = None) -> list[TeacherAnswer]:
        """Turn a chat-completions reply (or a transport failure) into validated answers or failures.

        Shared by live requests and ``--import-batch`` results. A request whose task is
        ``joint`` (or any request in joint mode) yields one answer per task.
        """
        wire_task = "joint" if req.task == "joint" else self.wire_task(req.task)
        prompt = user_prompt(wire_task, req.caption, self.config.k, req.preference)
        tasks = ("expert", "critic") if wire_task == "joint" else (req.task,)

        call_id, pv = str(uuid.uuid4()), prompt_version or self.prompt_version(wire_task)
        call_task = f"prefer:{req.preference}" if wire_task == "prefer" else wire_task

        def fail(msg: str, response: str = raw, usage: dict | None = None) -> list[TeacherAnswer]:
            return [TeacherAnswer(LabelRequest(req.state_key, req.caption, t, req.preference), ok=False, prompt=prompt,
                                  response=response, error=msg, attempts=attempts, latency_ms=latency,
                                  prompt_tokens=(usage or {}).get("prompt_tokens"),
                                  completion_tokens=(usage or {}).get("completion_tokens"),
                                  prompt_version=pv, call_id=call_id, wire_task=call_task) for t in tasks]

        if payload is None:
            return fail(error or "no reply")
        usage = payload.get("usage") or {} if isinstance(payload, dict) else {}
        try:
            choice = payload["choices"][0]
            message = choice.get("message") or {}
            content = message.get("content")
            finish = choice.get("finish_reason")
        except (KeyError, IndexError, TypeError, AttributeError):
            return fail("the reply has no choices[0].message", usage=usage)
        if message.get("refusal"):
            return fail(f"the model refused: {message['refusal']}", json.dumps(message), usage)
        if finish == "length":
            return fail("the answer was cut off (finish_reason = length)", content or "", usage)
        if not isinstance(content, str):
            return fail("the reply has no text content", json.dumps(message), usage)
        try:
            values = parse_answer(wire_task, content, self.config.k)
        except ParseError as exc:
            return fail(f"bad answer: {exc}", content, usage)
        return [TeacherAnswer(LabelRequest(req.state_key, req.caption, t, req.preference), ok=True, value=values[t],
                              prompt=prompt, response=content, attempts=attempts, latency_ms=latency,
                              prompt_tokens=usage.get("prompt_tokens"), completion_tokens=usage.get("completion_tokens"),
                              prompt_version=pv, call_id=call_id, wire_task=call_task) for t in tasks]

    # ------------------------------------------------------------ many requests
    async def stream(self, requests: Sequence[LabelRequest]) -> AsyncIterator[list[TeacherAnswer]]:
        """Yield each state's answers as soon as they arrive (completion order).

        ``concurrency`` workers pull requests from one queue, each over its own client with a
        single keep-alive connection. One shared pool of N connections would do the same job,
        but httpcore matches queued requests to connections in O(N^2) per event: at N = 16
        that cost more CPU than the requests themselves (measured in benchmarks/).
        """
        queue: asyncio.Queue = asyncio.Queue()
        for r in requests:
            queue.put_nowait(r)
        results: asyncio.Queue = asyncio.Queue()
        n = min(self.config.concurrency, max(len(requests), 1))
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        timeout = httpx.Timeout(self.config.deadline_s)

        # one TLS context for all workers: loading the CA bundle costs ~40 ms per client
        verify = ssl.create_default_context() if self.url.startswith("https://") else False

        async def worker() -> None:
            # TCP_NODELAY: a request goes out as headers + body; Nagle would hold the body for an ACK
            transport = httpx.AsyncHTTPTransport(verify=verify, limits=limits,
                                                 socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)])
            async with httpx.AsyncClient(transport=transport, timeout=timeout) as client:
                while True:
                    try:
                        req = queue.get_nowait()
                    except asyncio.QueueEmpty:
                        return
                    try:
                        results.put_nowait(await self.ask(client, req))
                    except BaseException as exc:  # surface a bug instead of hanging the consumer
                        results.put_nowait(exc)
                        raise

        workers = [asyncio.ensure_future(worker()) for _ in range(n)]
        try:
            for _ in range(len(requests)):
                item = await results.get()
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            for w in workers:
                w.cancel()
            await asyncio.gather(*workers, return_exceptions=True)

    def answer(self, requests: Sequence[LabelRequest]) -> list[TeacherAnswer]:
        """Synchronous batch interface (the ``Teacher`` protocol)."""

        async def collect():
            out = []
            async for answers in self.stream(requests):
                out.extend(answers)
            return out

        return asyncio.run(collect())


class _SchemaRejected(Exception):
    """The server answered 400 to response_format: retry once without the schema."""
