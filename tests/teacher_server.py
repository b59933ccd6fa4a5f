"""A real OpenAI-compatible chat completions server for tests and benchmarks (127.0.0.1 only).

It answers ``POST /v1/chat/completions`` from the caption in the prompt using the rules
teacher, so an ``http`` label must equal the ``rules`` label of the same state. It can be
told to misbehave, per caption or for every request, one fault per attempt:

``500``, ``400``, ``429`` (Retry-After: seconds), ``429date`` (Retry-After: HTTP date),
``reset`` (connection closed with no reply), ``drip`` (a slow body, one byte at a time),
``hang`` (never answers), ``malformed`` (broken JSON content), ``bad_action``, ``score7``,
``length`` (finish_reason length), ``prose`` (JSON inside extra text), ``refusal``,
``no_schema`` (400 if response_format is sent, like servers without structured output).

Every request is recorded (caption, task, fault, time), and so is the peak concurrency.
"""

from __future__ import annotations

import email.utils
import json
import socket
import struct
import sys
import threading
import time
from collections import defaultdict, deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labels.captioner import ACTION_NAMES, parse_caption  # noqa: E402
from labels.prompts import CAPTION_PREFIX, COUNT_PREFIX, PREFERENCE_PREFIX, TASK_PREFIX  # noqa: E402
from labels.rules import critic_scores, expert_action, preference_verdicts, suggestions  # noqa: E402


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


class _Server(ThreadingHTTPServer):
    request_queue_size = 128  # socketserver's default of 5 drops SYNs when 16 clients connect at once


class TeacherServer:
    def __init__(self, latency_s: float = 0.0, port: int = 0) -> None:
        self.latency_s = latency_s
        self.faults: dict[str, deque] = defaultdict(deque)  # caption -> faults, one per attempt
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

        self.httpd = _Server(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        self.httpd.block_on_close = False
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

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

    # ------------------------------------------------------------ the handler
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
        with self.lock:
            queue = self.faults.get(caption)
            fault = queue.popleft() if queue else self.default_fault
            self.in_flight += 1
            self.peak = max(self.peak, self.in_flight)
            self.requests.append({"caption": caption, "task": task, "fault": fault, "time": time.time(),
                                  "auth": h.headers.get("Authorization"), "schema": "response_format" in body})
        try:
            if self.latency_s:
                time.sleep(self.latency_s)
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
        elif fault == "score7":
            obj = json.loads(content)
            obj.setdefault("scores", dict.fromkeys(ACTION_NAMES, 0.0))["IDLE"] = 7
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
    a = p.parse_args()
    srv = TeacherServer(a.latency, a.port).start()
    print(srv.base_url, flush=True)
    try:
        srv.thread.join()
    except KeyboardInterrupt:
        srv.stop()
