"""The label stage against a real llama.cpp server: llama-cpp-python[server] 0.3.36 (opt-in).

Run with ``make test-llamacpp`` (tests/llamacpp/run.sh builds llama-cpp-python from its sdist
first). The model is a tiny random-weight llama written by tiny_gguf.py, so its answers are
nonsense: what is checked is the protocol. ``auto`` settles on json_object (the server
answers HTTP 500 to json_schema), every stored label is valid, every other call is failed
with its reason and not retried in vain, and the exit code says whether every label exists.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from labels.store import LabelStore

pytestmark = pytest.mark.llamacpp

REPO = Path(__file__).resolve().parents[2]
KEY = "sk-local-llamacpp-test"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory):
    """``python -m llama_cpp.server`` on 127.0.0.1 with the tiny model, an API key and one alias."""
    pytest.importorskip("llama_cpp.server.app", reason="llama-cpp-python[server] is not installed (make test-llamacpp)")
    pytest.importorskip("gguf")
    sys.path.insert(0, str(Path(__file__).parent))
    from tiny_gguf import write

    folder = tmp_path_factory.mktemp("llamacpp")
    model = write(folder / "tiny.gguf")
    port = free_port()
    log = open(folder / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "llama_cpp.server", "--model", str(model), "--model_alias", "tiny",
                             "--host", "127.0.0.1", "--port", str(port), "--n_ctx", "4096", "--n_threads", "1",
                             "--chat_format", "chatml", "--api_key", KEY],
                            stdout=log, stderr=subprocess.STDOUT, cwd=folder)
    base = f"http://127.0.0.1:{port}/v1"
    deadline = time.time() + 120
    while True:
        try:
            if httpx.get(f"{base}/models", headers={"Authorization": f"Bearer {KEY}"}, timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.time() > deadline:
            log.close()
            pytest.fail(f"llama_cpp.server did not start:\n{(folder / 'server.log').read_text()[-3000:]}")
        time.sleep(0.5)
    yield base, folder / "server.log"
    proc.terminate()
    proc.wait(timeout=30)
    log.close()


def label(home, base, *args, key=KEY, timeout=600):
    env = dict(os.environ, LLMPPO_HOME=str(home), PYTHONPATH=str(REPO))
    env.pop("OPENAI_API_KEY", None)
    if key:
        env["LLMPPO_API_KEY"] = key
    else:
        env.pop("LLMPPO_API_KEY", None)
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "label", "--teacher", "http", "--base-url", base, *args],
                       env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stderr


def q(home, sql):
    with LabelStore(Path(home) / "labels.duckdb", read_only=True) as s:
        return s.query(sql)[1]


def test_auto_picks_json_object_and_the_exit_code_tells_the_truth(labelled_copy, llama_server):
    base, server_log = llama_server
    seen = len(server_log.read_text())
    code, err = label(labelled_copy, base, "--model", "qwen2.5-7b", "--max-attempts", "2", "--concurrency", "2")
    print(err)
    assert "structured output: json_object (auto; refused json_schema)" in err, err
    assert "Input should be 'text' or 'json_object'" in err  # the real server's words, kept
    assert "answered anyway" in err  # llama-cpp-python serves its one model under any name
    teacher = "http:qwen2.5-7b"
    calls = q(labelled_copy, f"select status, reason, structured, attempts, error from teacher_calls where teacher = '{teacher}'")
    states = q(labelled_copy, "select count(*) from states")[0][0]
    assert len(calls) == 2 * states  # every state asked once per task, the probe included
    assert {c[2] for c in calls} == {"json_object"}
    assert all(c[3] == 1 for c in calls)  # bad answers are not retried, nothing else went wrong
    failed = [c for c in calls if c[0] == "failed"]
    assert all(c[1] in ("bad answer", "cut off") and c[4] for c in failed), failed[:3]
    # every stored label is valid (the store's CHECKs and the parser agree), and only ok calls made one
    ok_calls = {(r[0], r[1]) for r in q(labelled_copy, f"select state_key, task from teacher_calls "
                                                       f"where teacher = '{teacher}' and status = 'ok'")}
    experts = q(labelled_copy, f"select state_key, action from expert_actions where teacher = '{teacher}'")
    critics = q(labelled_copy, f"select state_key, count(*), min(score), max(score) from critic_scores "
                               f"where teacher = '{teacher}' group by 1")
    assert {(k, "expert") for k, _ in experts} | {(k, "critic") for k, *_ in critics} == ok_calls
    assert all(0 <= a <= 4 for _, a in experts)
    assert all(n == 5 and -1 <= lo <= hi <= 1 for _, n, lo, hi in critics)
    if failed:
        assert code == 1 and f"{len(failed)} requested labels are missing" in err and "--retry-failed" in err
    else:
        assert code == 0
    posts = [line for line in server_log.read_text()[seen:].splitlines()  # uvicorn's access log
             if line.startswith("INFO:") and '"POST /v1/chat/completions' in line]
    assert len(posts) == len(calls) + 1 and sum(" 500 " in line for line in posts) == 1  # json_schema sent once


def test_explicit_json_schema_stops_at_once(labelled_copy, llama_server):
    base, _ = llama_server
    code, err = label(labelled_copy, base, "--model", "tiny", "--structured", "json_schema")
    assert code == 1 and err.count("\n") == 1, err
    assert "does not take response_format json_schema: HTTP 500: " in err and "json_object" in err
    assert q(labelled_copy, "select count(*) from teacher_calls where teacher = 'http:tiny'") == [(0,)]


def test_missing_key_stops_at_once(labelled_copy, llama_server):
    base, _ = llama_server
    code, err = label(labelled_copy, base, "--model", "tiny", key=None)
    assert code == 1 and err.count("\n") == 1, err
    assert "HTTP 401: Invalid API key" in err and "set LLMPPO_API_KEY" in err
    for path in Path(labelled_copy).rglob("*"):
        if path.is_file():
            assert KEY.encode() not in path.read_bytes(), path
