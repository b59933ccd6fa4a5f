"""The label stage against a real llama.cpp server: llama-cpp-python[server] 0.3.36 (opt-in), two models.

Run with ``make test-llamacpp`` (tests/llamacpp/run.sh builds llama-cpp-python from its sdist
first, shared with ``make llm-server``). The first model is a tiny random-weight llama written by
tiny_gguf.py, so its answers are nonsense: what is checked is the protocol. The second is Gemma 3
270M where ``make llm-server`` assembled it: a real model labels only valid answers through the
grammar, under the chat and base prompt sets, and the exit code says whether every label exists. ``auto`` settles on json_object (the server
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

from pipeline.infra.llm_server import MODEL_ALIAS, LlmServerConfig, build_ready
from pipeline.records import Store

pytestmark = pytest.mark.llamacpp

REPO = Path(__file__).resolve().parents[2]
KEY = "sk-local-llamacpp-test"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(folder: Path, model: Path, alias: str, *extra: str):
    """``python -m llama_cpp.server`` of the shared build (`llmppo llm build`) on 127.0.0.1; (process, base, log)."""
    cfg = LlmServerConfig()
    if not build_ready(cfg):
        pytest.skip(f"llama-cpp-python[server] is not built in {cfg.venv} (make test-llamacpp builds it)")
    port = free_port()
    log = open(folder / "server.log", "w")
    proc = subprocess.Popen([str(cfg.python), "-m", "llama_cpp.server", "--model", str(model), "--model_alias", alias,
                             "--host", "127.0.0.1", "--port", str(port), "--n_ctx", "4096", "--n_threads", "1",
                             "--api_key", KEY, *extra],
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
    return proc, base, log


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory):
    """The tiny random-weight model, an API key and one alias."""
    pytest.importorskip("gguf")
    sys.path.insert(0, str(Path(__file__).parent))
    from tiny_gguf import write

    folder = tmp_path_factory.mktemp("llamacpp")
    proc, base, log = serve(folder, write(folder / "tiny.gguf"), "tiny", "--chat_format", "chatml")
    yield base, folder / "server.log"
    proc.terminate()
    proc.wait(timeout=30)
    log.close()


@pytest.fixture(scope="module")
def gemma_server(tmp_path_factory):
    """Gemma 3 270M as `make llm-server` assembled it (skipped where it did not)."""
    cfg = LlmServerConfig()
    if not cfg.model.exists():
        pytest.skip(f"no {cfg.model} (make llm-server assembles it)")
    folder = tmp_path_factory.mktemp("gemma")
    proc, base, log = serve(folder, cfg.model, MODEL_ALIAS)
    yield base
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
    with Store(Path(home) / "labels.duckdb", read_only=True) as s:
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


@pytest.mark.parametrize("prompts", ["base", "chat"])
def test_gemma_labels_only_valid_answers_and_the_exit_code_tells_the_truth(labelled_copy, gemma_server, prompts):
    code, err = label(labelled_copy, gemma_server, "--model", MODEL_ALIAS, "--structured", "json_object",
                      "--prompts", prompts, "--for", "il,rs", "--concurrency", "1", "--max-attempts", "1")
    print(err)
    teacher = f"http:{MODEL_ALIAS}"
    calls = q(labelled_copy, f"select status, reason, task from teacher_calls where teacher = '{teacher}'")
    states = q(labelled_copy, "select count(*) from states")[0][0]
    assert len(calls) == 2 * states and {c[2] for c in calls} == {"expert", "critic"}
    experts = q(labelled_copy, f"select action from expert_actions where teacher = '{teacher}'")
    critics = q(labelled_copy, f"select state_key, count(*), min(score), max(score) from critic_scores "
                               f"where teacher = '{teacher}' group by 1")
    ok = sum(c[0] == "ok" for c in calls)
    assert ok == len(experts) + len(critics) and ok > 0  # a real model answers (most) states
    assert all(0 <= a <= 4 for (a,) in experts)
    assert all(n == 5 and -1 <= lo <= hi <= 1 for _, n, lo, hi in critics)
    failed = [c for c in calls if c[0] == "failed"]
    assert all(c[1] in ("bad answer", "cut off") for c in failed), failed[:3]
    assert code == (1 if failed else 0), err
