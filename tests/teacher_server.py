"""A real OpenAI-compatible chat completions server for tests and benchmarks (127.0.0.1 only).

It answers ``POST /v1/chat/completions`` from the caption in the prompt using the rules
teacher, so an ``http`` label must equal the ``rules`` label of the same state. It can be
told to misbehave, per caption or for every request, one fault per attempt:

``500``, ``400``, ``429`` (Retry-After: seconds), ``429date`` (Retry-After: HTTP date),
``reset`` (connection closed with no reply), ``drip`` (a slow body, one byte at a time),
``hang`` (never answers), ``malformed`` (broken JSON content), ``bad_action``, ``score7``,
``length`` (finish_reason length), ``prose`` (JSON inside extra text), ``refusal``,
``no_schema`` (400 if response_format is sent, like servers without structured output).

``huge_score`` (a critic score of 3030303030303030.5, as llama-cpp-python's grammar let through).

``profile`` makes it answer as a given server software does, from its documentation and
what we measured (status codes, error bodies, which ``response_format`` shapes it takes,
whether it checks the model name and the API key); see ``PROFILES``. ``GET /v1/models``
lists ``models`` (None: no such endpoint, a 404). ``api_key`` makes it demand that key.

Every request is recorded (caption, task, fault, time, the response_format type and model
sent), and so is the peak concurrency; ``GET`` requests go to ``gets``.
"""

from __future__ import annotations

import email.utils
import json
import re
import socket
import struct
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labels.caption.scene import ACTION_NAMES, parse_caption  # noqa: E402
from labels.teachers.preferences import PREFERENCES  # noqa: E402
from labels.teachers.prompts import CAPTION_PREFIX, COUNT_PREFIX, PREFERENCE_PREFIX, TASK_PREFIX  # noqa: E402
from labels.teachers.rules import critic_scores, expert_action, preference_verdicts, suggestions  # noqa: E402


def rules_content(task: str, caption: str, k: int = 3, preference: str = "") -> str:
    slots = parse_caption(caption)
    out = {}
    if task == "suggest":
        out["suggestions"] = suggestions(slots, k)
    if task == "prefer":
        out["verdicts"] = {n: "yes" if v else "no" for n, v in zip(ACTION_NAMES, preference_verdicts(slots, preference))}
    if task in ("expert", "joint"):
        out["action"] = ACTION_NAMES[expert_action(slots)]
    if task in ("critic", "joint"):
        out["scores"] = dict(zip(ACTION_NAMES, critic_scores(slots)))
    return json.dumps(out)


def _openai_error(message: str, type_: str, code=None, param=None) -> dict:
    return {"error": {"message": message, "type": type_, "param": param, "code": code}}


# llama-cpp-python 0.3.36 validates response_format.type against Literal["text", "json_object"]
# (llama_types.ChatCompletionRequestResponseFormat); its route handler turns the pydantic error
# into an HTTP 500 internal_server_error carrying str(error) (llama_cpp/server/errors.py).
_LLAMA_CPP_PYTHON_REJECT = (
    "1 validation error:\n  {'type': 'literal_error', 'loc': ('body', 'response_format', 'type'), "
    "'msg': \"Input should be 'text' or 'json_object'\", 'input': 'json_schema', "
    "'ctx': {'expected': \"'text' or 'json_object'\"}}\n")


@dataclass(frozen=True)
class Profile:
    """How one server software answers the requests the http teacher sends."""

    formats: frozenset
    """response_format types it takes."""
    reject: Callable[[str], tuple[int, dict]]
    """status and body for a response_format type it does not take."""
    checks_model: bool
    """404 for a model it does not serve (llama.cpp serves its one model under any name)."""
    not_found: Callable[[str], dict]
    unauthorized: Callable[[str], tuple[int, dict]] | None
    """status and body for a missing or wrong key (given the key sent); None: keys are ignored."""


ALL_FORMATS = frozenset({"text", "json_object", "json_schema"})
PROFILES = {
    # our own: answers anything with the rules (the default)
    "rules": Profile(ALL_FORMATS, lambda t: (400, _openai_error(f"response_format {t} is not supported", "bad")),
                     False, lambda m: _openai_error(f"no model {m}", "not_found"),
                     lambda key: (401, _openai_error("invalid api key", "auth"))),
    "llama-cpp-python": Profile(
        frozenset({"text", "json_object"}),
        lambda t: (500, _openai_error(_LLAMA_CPP_PYTHON_REJECT.replace("json_schema", t), "internal_server_error")),
        False,  # LlamaProxy falls back to the default model for any unknown name
        lambda m: _openai_error(f"The model `{m}` does not exist", "invalid_request_error"),
        lambda key: (401, {"detail": "Invalid API key"})),  # FastAPI HTTPException in authenticate()
    "llama-server": Profile(  # llama.cpp's C++ server (tools/server): json_object + schema and json_schema
        ALL_FORMATS, lambda t: (400, {"error": {"code": 400, "message": f"Unsupported response_format type {t}",
                                                "type": "invalid_request_error"}}),
        False, lambda m: {},
        lambda key: (401, {"error": {"code": 401, "message": "Invalid API Key", "type": "authentication_error"}})),
    "vllm": Profile(  # json_object ignores "schema" (extra fields allowed); --api-key gives a bare 401
        ALL_FORMATS, lambda t: (400, _openai_error("Input should be 'text', 'json_object' or 'json_schema'", "BadRequestError", 400)),
        True, lambda m: _openai_error(f"The model `{m}` does not exist.", "NotFoundError", 404, "model"),
        lambda key: (401, {"error": "Unauthorized"})),
    "ollama": Profile(  # /v1 compatibility layer: any key is accepted
        ALL_FORMATS, lambda t: (400, _openai_error(f"invalid response_format type {t}", "invalid_request_error")),
        True, lambda m: _openai_error(f'model "{m}" not found, try pulling it first', "api_error"),
        None),
    "openai": Profile(
        ALL_FORMATS, lambda t: (400, _openai_error(f"Invalid value: '{t}'.", "invalid_request_error", None,
                                                    "response_format.type")),
        True, lambda m: _openai_error(f"The model `{m}` does not exist or you do not have access to it.",
                                      "invalid_request_error", "model_not_found"),
        lambda key: (401, _openai_error(f"Incorrect API key provided: {key[:3]}{'*' * max(len(key) - 7, 0)}{key[-4:]}. "
                                        "You can find your API key at https://platform.openai.com/account/api-keys.",
                                        "invalid_request_error", "invalid_api_key"))),
    # a server with no structured output at all (an old server, a thin proxy)
    "plain": Profile(frozenset({"text"}), lambda t: (400, _openai_error("response_format is not supported", "bad")),
                     False, lambda m: {}, None),
}


class _Server(ThreadingHTTPServer):
    request_queue_size = 128  # socketserver's default of 5 drops SYNs when 16 clients connect at once


class TeacherServer:
    def __init__(self, latency_s: float = 0.0, port: int = 0, profile: str = "rules") -> None:
        self.latency_s = latency_s
        self.profile = PROFILES[profile]
        self.models: list[str] | None = ["test"]
        self.api_key: str | None = None
        self.echo_key = False  # a careless proxy: its 401 body repeats the whole key it was sent
        self.healthy_for: int | None = None  # after this many chat requests, every one gets broken_fault
        self.broken_fault = "500"
        self.gets: list[str] = []
        self.faults: dict = defaultdict(deque)  # caption or (task, caption) -> faults, one per attempt
        self.default_fault: str | None = None  # applies to every request without a caption fault
        self.retry_after = "1"
        self.requests: list[dict] = []
        self.completed: list[dict] = []  # replies fully written: (caption, task, time)
        self.lock = threading.Lock()
        self.in_flight = 0
        self.peak = 0
        self.stopping = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True  # headers and body go in two writes: no 40 ms delayed-ACK stalls

            def log_message(self, *args):  # quiet
                pass

            def do_POST(self):
                server._handle(self)

            def do_GET(self):
                server._handle_get(self)

        self.httpd = _Server(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        self.httpd.block_on_close = False
        # shutdown() waits for the loop's next poll: 0.5 s by default, per test that starts a server
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def start(self) -> "TeacherServer":
        self.thread.start()
        return self

    def stop(self) -> None:
        self.stopping.set()
        self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------ views for tests
    def answered(self) -> list[tuple[str, str]]:
        """(caption, task) of every reply fully written with status 200."""
        return [(r["caption"], r["task"]) for r in self.completed]

    def count(self, caption: str | None = None) -> int:
        return sum(1 for r in self.requests if caption is None or r["caption"] == caption)

    def formats(self) -> list:
        """The response_format type of every chat request, in order (None: none sent)."""
        return [r["format"] for r in self.requests]

    # ------------------------------------------------------------ the handler
    def _refuse_key(self, h) -> bool:
        if self.api_key is None or self.profile.unauthorized is None:
            return False
        sent = h.headers.get("Authorization") or ""
        if sent == f"Bearer {self.api_key}":
            return False
        key = sent.removeprefix("Bearer ")
        status, payload = self.profile.unauthorized(key)
        if self.echo_key:
            payload = {"error": {"message": f"key {key!r} is not valid here"}}
        self._send(h, status, payload)
        return True

    def _handle_get(self, h: BaseHTTPRequestHandler) -> None:
        with self.lock:
            self.gets.append(h.path)
        if self._refuse_key(h):
            return
        if h.path.rstrip("/") != "/v1/models" or self.models is None:
            return self._send(h, 404, {"error": {"message": "not found"}})
        self._send(h, 200, {"object": "list", "data": [{"id": m, "object": "model", "owned_by": "me"}
                                                       for m in self.models]})

    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        length = int(h.headers.get("Content-Length", 0))
        body = json.loads(h.rfile.read(length) or b"{}")
        if h.path.rstrip("/") != "/v1/chat/completions":
            return self._send(h, 404, {"error": {"message": "not found"}})
        user = next((m["content"] for m in body.get("messages", []) if m.get("role") == "user"), "")
        task = caption = preference = ""
        k = 3
        for line in user.splitlines():
            if line.startswith(TASK_PREFIX):
                task = line[len(TASK_PREFIX):].strip()
            elif line.startswith(CAPTION_PREFIX):
                caption = line[len(CAPTION_PREFIX):].strip()
            elif line.startswith(COUNT_PREFIX):
                k = int(line[len(COUNT_PREFIX):])
            elif line.startswith(PREFERENCE_PREFIX):
                preference = line[len(PREFERENCE_PREFIX):].strip()
        if not task:  # a base prompt (labels/teachers/prompts.py base_prompt): the last scene, the question names the task
            lines = user.splitlines()
            caption = next((line[len(CAPTION_PREFIX):] for line in reversed(lines) if line.startswith(CAPTION_PREFIX)), "")
            fields = {'{"action"': "expert", '{"scores"': "critic", '{"suggestions"': "suggest", '{"verdicts"': "prefer"}
            task = next((t for f, t in fields.items() if lines and f in lines[-1]), "")
            k = int(re.search(r"(\d+) short", lines[-1])[1]) if task == "suggest" else 3
            preference = next((p for p, text in PREFERENCES.items() if task == "prefer" and text in lines[-1]), "")
        fmt = body.get("response_format")
        fmt_type = fmt.get("type") if isinstance(fmt, dict) else None
        # a request refused for its response_format never reaches the model: it uses up no injected
        # fault (else which caption the format probe carries, an accident of scheduling, would decide
        # how many faults the real attempts meet)
        format_refused = fmt_type is not None and fmt_type not in self.profile.formats
        with self.lock:
            # faults for one task of a caption (key (task, caption)) go first: a caption's tasks run
            # concurrently, so faults keyed by the caption alone reach whichever task asks first
            queue = self.faults.get((task, caption)) or self.faults.get(caption)
            fault = queue.popleft() if queue and not format_refused else self.default_fault
            if self.healthy_for is not None and len(self.requests) >= self.healthy_for:
                fault = self.broken_fault
            self.in_flight += 1
            self.peak = max(self.peak, self.in_flight)
            self.requests.append({"caption": caption, "task": task, "fault": fault, "time": time.time(),
                                  "auth": h.headers.get("Authorization"), "schema": "response_format" in body,
                                  "format": fmt_type, "model": body.get("model")})
        try:
            if self.latency_s:
                time.sleep(self.latency_s)
            if self._refuse_key(h):
                return
            if self.profile.checks_model and self.models is not None and body.get("model") not in self.models:
                return self._send(h, 404, self.profile.not_found(body.get("model")))
            if format_refused:
                return self._send(h, *self.profile.reject(fmt_type))
            self._respond(h, body, task, caption, fault, k, preference)
        finally:
            with self.lock:
                self.in_flight -= 1

    def _respond(self, h, body, task, caption, fault, k=3, preference="") -> None:
        if fault == "hang":
            self.stopping.wait(120)
            return
        if fault == "reset":
            h.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            h.close_connection = True
            h.connection.close()
            return
        if fault in ("500", "400"):
            return self._send(h, int(fault), {"error": {"message": f"injected {fault}"}})
        if fault == "no_schema" and "response_format" in body:
            return self._send(h, 400, {"error": {"message": "response_format json_schema is not supported"}})
        if fault == "429":
            return self._send(h, 429, {"error": {"message": "slow down"}}, {"Retry-After": self.retry_after})
        if fault == "429date":
            when = email.utils.formatdate(time.time() + float(self.retry_after), usegmt=True)
            return self._send(h, 429, {"error": {"message": "slow down"}}, {"Retry-After": when})
        try:
            content = rules_content(task, caption, k, preference)
        except Exception as exc:  # noqa: BLE001
            return self._send(h, 400, {"error": {"message": f"cannot answer: {exc}"}})
        finish, message = "stop", {"role": "assistant", "content": content}
        if fault == "malformed":
            message["content"] = content[: len(content) // 2]
        elif fault == "bad_action":
            message["content"] = json.dumps({**json.loads(content), "action": "FLY"}) if "action" in content \
                else json.dumps({"scores": {n: 0 for n in ACTION_NAMES[:4]}})
        elif fault in ("score7", "huge_score"):
            obj = json.loads(content)
            obj.setdefault("scores", dict.fromkeys(ACTION_NAMES, 0.0))["IDLE"] = 7 if fault == "score7" \
                else 3030303030303030.5
            message["content"] = json.dumps(obj)
        elif fault == "length":
            finish, message["content"] = "length", content[:5]
        elif fault == "prose":
            message["content"] = f"Sure! Here is my answer: {content} Drive safely."
        elif fault == "refusal":
            message = {"role": "assistant", "content": None, "refusal": "I cannot help with driving."}
        payload = {
            "id": "chatcmpl-test", "object": "chat.completion", "created": int(time.time()),
            "model": body.get("model", "test"),
            "choices": [{"index": 0, "message": message, "finish_reason": finish}],
            "usage": {"prompt_tokens": sum(len(m.get("content", "")) for m in body.get("messages", [])) // 4,
                      "completion_tokens": len(content) // 4},
        }
        if self._send(h, 200, payload, drip_s=0.5 if fault == "drip" else 0.0):
            with self.lock:
                self.completed.append({"caption": caption, "task": task, "time": time.time()})

    def _send(self, h, status: int, payload: dict, headers: dict | None = None, drip_s: float = 0.0) -> bool:
        data = json.dumps(payload).encode()
        try:
            h.send_response(status)
            h.send_header("Content-Type", "application/json")
            h.send_header("Content-Length", str(len(data)))
            for k, v in (headers or {}).items():
                h.send_header(k, v)
            h.end_headers()
            if drip_s:
                for i in range(len(data)):
                    if self.stopping.wait(drip_s):
                        return False
                    h.wfile.write(data[i : i + 1])
                    h.wfile.flush()
            else:
                h.wfile.write(data)
                h.wfile.flush()
            return True
        except (BrokenPipeError, ConnectionResetError):
            return False


if __name__ == "__main__":  # a standalone server for benchmarks and manual tries
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--latency", type=float, default=0.0)
    p.add_argument("--profile", default="rules", choices=sorted(PROFILES))
    a = p.parse_args()
    srv = TeacherServer(a.latency, a.port, a.profile).start()
    print(srv.base_url, flush=True)
    try:
        srv.thread.join()
    except KeyboardInterrupt:
        srv.stop()
