"""`llmppo llm start|stop`: the failures a user meets before any model runs, on real sockets and processes.

A fake venv stands in for the llama-cpp-python build: its ``python`` is a shell script that
prints the model package's sha256, or runs a tiny HTTP server that answers ``GET /v1/models``
and carries ``llama_cpp.server`` in its command line, as the real one does.
"""

from __future__ import annotations

import socket
import stat
import sys
from pathlib import Path

import pytest

from pipeline.infra import llm_server
from pipeline.infra.llm_server import LlmServerConfig, LlmServerError
from tests.cli_runner import llmppo

FAKE_SERVER = '''
import http.server, sys
port = int(sys.argv[sys.argv.index("--port") + 1])
class H(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        body = b'{"data": [{"id": "gemma-3-270m"}]}'
        self.send_response(200 if self.path == "/v1/models" else 404)
        self.end_headers(); self.wfile.write(body)
    def log_message(self, *a): pass
http.server.HTTPServer(("127.0.0.1", port), H).serve_forever()
'''


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fake_build(cfg: LlmServerConfig, sha: str, model_bytes: bytes | None = b"GGUF") -> None:
    """A venv whose python answers the sha256 query and runs FAKE_SERVER for `-m llama_cpp.server`."""
    cfg.python.parent.mkdir(parents=True)
    (cfg.root / "fake_server.py").write_text(FAKE_SERVER)
    cfg.python.write_text(f'''#!/bin/sh
case "$*" in
  *EXPECTED_SHA256*) echo {sha} ;;
  *"-m llama_cpp.server"*) shift 2; exec {sys.executable} {cfg.root / "fake_server.py"} llama_cpp.server "$@" ;;
  *) exit 0 ;;
esac
''')
    cfg.python.chmod(cfg.python.stat().st_mode | stat.S_IEXEC)
    if model_bytes is not None:
        cfg.model.parent.mkdir(parents=True)
        cfg.model.write_bytes(model_bytes)


@pytest.fixture
def cfg(tmp_path):
    return LlmServerConfig(cache=str(tmp_path / "cache"), port=free_port(), start_timeout_s=20)


def test_start_waits_for_the_server_then_stop_ends_it(cfg, monkeypatch):
    import hashlib

    fake_build(cfg, hashlib.sha256(b"GGUF").hexdigest())
    monkeypatch.setattr(llm_server, "build_ready", lambda _: True)
    lines: list[str] = []
    pid = llm_server.start(cfg, log=lines.append)
    try:
        assert llm_server.models_answer(cfg) and cfg.pid_file.read_text().strip() == str(pid)
        assert lines[-1] == llm_server.label_command(cfg) and f"--base-url {cfg.base_url}" in lines[-1]
        assert llm_server.start(cfg, log=lines.append) == pid  # a second start starts nothing
        assert "already running" in lines[-2]
    finally:
        assert llm_server.stop(cfg, log=lines.append)
    assert not Path(f"/proc/{pid}").exists() or b"llama_cpp" not in Path(f"/proc/{pid}/cmdline").read_bytes()
    assert not cfg.pid_file.exists() and not llm_server.models_answer(cfg)
    assert llm_server.stop(cfg, log=lines.append) is False and "no server running" in lines[-1]


def test_a_busy_port_is_refused_with_the_remedy(cfg, monkeypatch):
    monkeypatch.setattr(llm_server, "build_ready", lambda _: True)
    with socket.socket() as other:
        other.bind(("127.0.0.1", cfg.port))
        other.listen()
        with pytest.raises(LlmServerError, match=f"port {cfg.port} on 127.0.0.1 is busy.*LLM_PORT"):
            llm_server.start(cfg, log=lambda _: None)
    assert not cfg.pid_file.exists()


def test_a_wrong_sha256_is_refused_and_nothing_starts(cfg, monkeypatch):
    fake_build(cfg, "0" * 64)
    monkeypatch.setattr(llm_server, "build_ready", lambda _: True)
    with pytest.raises(LlmServerError, match="has sha256 .* the package says 000000000000.*delete the file"):
        llm_server.start(cfg, log=lambda _: None)
    assert not cfg.pid_file.exists()


def test_no_compiler_says_what_to_install(cfg, monkeypatch):
    monkeypatch.setattr(llm_server.shutil, "which", lambda tool: None if tool == "c++" else "/usr/bin/cc")
    with pytest.raises(LlmServerError, match=r"no C/C\+\+ compiler \(c\+\+ not found\).*build-essential"):
        llm_server.build(cfg, log=lambda _: None)
    assert not cfg.venv.exists()


def test_a_stale_pid_file_is_not_a_server(cfg):
    cfg.root.mkdir(parents=True)
    cfg.pid_file.write_text("1\n")  # init: alive, and not ours
    lines: list[str] = []
    assert llm_server.stop(cfg, log=lines.append) is False
    assert "removed a stale pid file" in lines[-1] and not cfg.pid_file.exists()


def test_cli_exit_codes(tmp_path):
    r = llmppo(tmp_path, "llm", "start", "--cache", str(tmp_path / "c"), "--port", "0")
    assert r.exit_code == 2 and r.stderr.strip() == "error: --port must be in 1..65535, got 0"
    with socket.socket() as other:  # a failed start: exit 1, one line, no exception class name
        other.bind(("127.0.0.1", 0))
        other.listen()
        busy = str(other.getsockname()[1])
        r = llmppo(tmp_path, "llm", "start", "--cache", str(tmp_path / "c"), "--port", busy)
    assert r.exit_code == 1 and r.stderr.startswith(f"error: port {busy} on 127.0.0.1 is busy"), r.stderr
    r = llmppo(tmp_path, "llm", "stop", "--cache", str(tmp_path / "c"), "--port", "8999")
    assert r.exit_code == 0 and "no server running on port 8999" in r.stderr


REAL = LlmServerConfig()


@pytest.mark.skipif(not REAL.model.exists() or not llm_server.build_ready(REAL),
                    reason="no llama-cpp-python build or Gemma GGUF (make llm-server)")
def test_the_real_model_starts_answers_one_call_and_stops():
    """Where `make llm-server` has built and assembled everything: one real call, a few seconds."""
    import httpx

    from labels.teachers.http import HttpTeacher, HttpTeacherConfig
    from labels.teachers.prompts import FEWSHOT_CAPTIONS, parse_answer

    cfg = LlmServerConfig(cache=REAL.cache, port=free_port(), start_timeout_s=60)
    pid = llm_server.start(cfg, log=lambda _: None)
    try:
        teacher = HttpTeacher(HttpTeacherConfig(base_url=cfg.base_url, model=llm_server.MODEL_ALIAS, prompts="base"))
        reply = httpx.post(teacher.url, json=teacher.body("expert", FEWSHOT_CAPTIONS[0], mode="json_object"), timeout=60)
        assert reply.status_code == 200, reply.text
        answer = parse_answer("expert", reply.json()["choices"][0]["message"]["content"])
        assert answer["expert"] in range(5)  # the grammar keeps it to the schema; which action is the model's
    finally:
        assert llm_server.stop(cfg, log=lambda _: None)
        cfg.log_file.unlink(missing_ok=True)  # the shared cache keeps no trace of the test
    assert not Path(f"/proc/{pid}/cmdline").exists() or b"llama_cpp" not in Path(f"/proc/{pid}/cmdline").read_bytes()


def test_a_pid_file_naming_another_servers_process_is_not_ours(cfg, monkeypatch):
    """A reused pid, or the server of another port: never signalled by this config's stop."""
    import hashlib
    import subprocess

    fake_build(cfg, hashlib.sha256(b"GGUF").hexdigest())
    other = subprocess.Popen([str(cfg.python), "-m", "llama_cpp.server", "--model", str(cfg.model),
                              "--port", str(free_port())])
    try:
        cfg.pid_file.write_text(f"{other.pid}\n")
        assert llm_server._pid(cfg) is None
        assert llm_server.stop(cfg, log=lambda _: None) is False and other.poll() is None  # still running
    finally:
        other.kill()
        other.wait()


def test_bad_threads_exit_2(cfg):
    r = llmppo(None, "llm", "start", "--cache", cfg.cache, "--port", str(cfg.port), "--threads", "0")
    assert r.exit_code == 2 and r.stderr.strip() == "error: --threads must be at least 1, got 0"


def test_another_openai_server_on_the_port_is_not_taken_for_ours(cfg, monkeypatch, teacher_server):
    """It answers GET /v1/models, but not with our model: start refuses the port instead of trusting it."""
    port = int(teacher_server.base_url.split(":")[-1].split("/")[0])
    cfg = LlmServerConfig(cache=cfg.cache, port=port)
    monkeypatch.setattr(llm_server, "build_ready", lambda _: True)
    assert not llm_server.models_answer(cfg)
    with pytest.raises(LlmServerError, match=f"port {port} on 127.0.0.1 is busy"):
        llm_server.start(cfg, log=lambda _: None)


def test_llm_label_never_sends_an_api_key_to_the_local_server(labelled_copy, teacher_server, monkeypatch):
    monkeypatch.setenv("LLMPPO_API_KEY", "sk-cloud-secret")
    monkeypatch.setenv("OPENAI_API_KEY", "sk-other-secret")
    port = teacher_server.base_url.split(":")[-1].split("/")[0]
    r = llmppo(labelled_copy, "llm", "label", "--cache", str(labelled_copy / "llm-cache"), "--port", port,
               "--prompts", "chat")
    assert r.exit_code == 0, r.stderr
    assert teacher_server.requests and {q["auth"] for q in teacher_server.requests} == {None}
    assert r.stderr.splitlines()[0].startswith("llm: llmppo label --teacher http --base-url http://127.0.0.1:")
    import os

    assert os.environ["LLMPPO_API_KEY"] == "sk-cloud-secret"  # given back to this process afterwards
