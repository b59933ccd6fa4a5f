"""The label stage with the http teacher, against a real server on 127.0.0.1."""

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path

import httpx
import pytest
from cli_runner import EntryPoint
from click.testing import CliRunner
from teacher_server import TeacherServer

from labels.teachers.http import HttpTeacherConfig
from pipeline.records import Store
from pipeline.stages.label import LabelConfig, run

REPO = Path(__file__).resolve().parents[2]
QUIET = lambda m: None  # noqa: E731


def http_cfg(home, server, **kw):
    extra = {k: kw.pop(k) for k in list(kw) if k in HttpTeacherConfig.__dataclass_fields__}
    http = HttpTeacherConfig(base_url=server.base_url, model="test", concurrency=4, deadline_s=2.0,
                             backoff_base_s=0.01, backoff_max_s=0.05, **extra)
    return LabelConfig(home=str(home), teacher="http", http=http, **kw)


def labels(home, teacher):
    with Store(Path(home) / "labels.duckdb", read_only=True) as s:
        expert = s.query(f"select state_key, action from expert_actions where teacher = '{teacher}' order by 1")[1]
        critic = s.query(f"select state_key, action, score from critic_scores where teacher = '{teacher}' order by 1, 2")[1]
    return expert, critic


def one(home, q):
    with Store(Path(home) / "labels.duckdb", read_only=True) as s:
        return s.query(q)[1]


def test_http_labels_equal_rules_labels_and_rerun_asks_nothing(labelled_copy, teacher_server):
    summary = run(http_cfg(labelled_copy, teacher_server), log=QUIET)
    rules_expert, rules_critic = labels(labelled_copy, "rules")
    assert labels(labelled_copy, "http:test") == (rules_expert, rules_critic)
    assert summary["calls"] == 2 * len(rules_expert) == len(teacher_server.requests)
    assert summary["prompt_tokens"] > 0
    n = len(teacher_server.requests)
    again = run(http_cfg(labelled_copy, teacher_server), log=QUIET)
    assert again["calls"] == 0 and len(teacher_server.requests) == n  # 0 HTTP requests
    pvs = one(labelled_copy, "select distinct prompt_version from expert_actions where teacher = 'http:test'")
    assert pvs == [("expert-1",)]


def test_failures_are_recorded_and_retried_only_when_asked(labelled_copy, teacher_server):
    caption = one(labelled_copy, "select caption from states order by state_key limit 1")[0][0]
    teacher_server.faults[caption].extend(["500"] * 3 + ["bad_action"])
    run(http_cfg(labelled_copy, teacher_server, tasks=["expert"], max_attempts=3), log=QUIET)
    row = one(labelled_copy, "select c.status, c.attempts, c.error from teacher_calls c join states s using (state_key)"
                             f" where s.caption = '{caption}' and c.teacher = 'http:test'")
    assert row == [("failed", 3, "failed after 3 attempt(s): HTTP 500: injected 500")]  # the server's words kept
    missing = one(labelled_copy, "select count(*) from states where state_key not in "
                                 "(select state_key from expert_actions where teacher = 'http:test')")
    assert missing == [(1,)]
    n = len(teacher_server.requests)
    assert run(http_cfg(labelled_copy, teacher_server, tasks=["expert"]), log=QUIET)["calls"] == 0
    assert len(teacher_server.requests) == n
    retry = run(http_cfg(labelled_copy, teacher_server, tasks=["expert"], retry_failed=True), log=QUIET)
    assert retry["calls"] == 1 and retry["failed"] == 1  # the bad_action answer: failed again, raw kept
    raw = one(labelled_copy, "select response from teacher_calls where error like 'bad answer%'")[0][0]
    assert "FLY" in raw
    retry = run(http_cfg(labelled_copy, teacher_server, tasks=["expert"], retry_failed=True), log=QUIET)
    assert retry["calls"] == 1 and retry["failed"] == 0
    assert labels(labelled_copy, "http:test")[0] == labels(labelled_copy, "rules")[0]


def test_dry_run_counts_match_the_real_run(labelled_copy, teacher_server):
    dry = run(http_cfg(labelled_copy, teacher_server, dry_run=True), log=QUIET)
    assert len(teacher_server.requests) == 0
    real = run(http_cfg(labelled_copy, teacher_server), log=QUIET)
    assert dry["calls"] == real["calls"] == len(teacher_server.requests)
    assert 0.5 < dry["prompt_tokens_estimate"] / real["prompt_tokens"] < 2


def test_joint_mode_saves_calls_and_tokens(labelled_copy, teacher_server, tmp_path):
    import shutil

    per_task_home = tmp_path / "per-task"
    shutil.copytree(labelled_copy, per_task_home)
    per_task = run(http_cfg(per_task_home, teacher_server), log=QUIET)
    joint = run(http_cfg(labelled_copy, teacher_server, joint=True), log=QUIET)
    assert joint["calls"] * 2 == per_task["calls"]
    assert joint["prompt_tokens"] < 0.7 * per_task["prompt_tokens"]
    expert, critic = labels(labelled_copy, "http:test")
    assert (expert, critic) == labels(labelled_copy, "rules")
    assert one(labelled_copy, "select distinct task from teacher_calls where teacher = 'http:test'") == [("joint",)]


def test_batch_export_and_import(labelled_copy, teacher_server, tmp_path):
    batch = tmp_path / "batch.jsonl"
    out = run(http_cfg(labelled_copy, teacher_server, export_batch=str(batch)), log=QUIET)
    lines = [json.loads(x) for x in batch.read_text().splitlines()]
    assert out["exported"] == len(lines) > 0 and len(teacher_server.requests) == 0
    assert set(lines[0]) == {"custom_id", "method", "url", "body"} and lines[0]["url"] == "/v1/chat/completions"
    assert len({x["custom_id"] for x in lines}) == len(lines)
    # play the batch service: send each body, write OpenAI Batch output lines in a shuffled order
    results = []
    with httpx.Client() as client:
        for i, line in enumerate(lines):
            if i == 0:
                results.append({"id": "r0", "custom_id": line["custom_id"], "response": None,
                                "error": {"code": "server_error", "message": "batch worker died"}})
                continue
            r = client.post(teacher_server.base_url + "/chat/completions", json=line["body"])
            results.append({"id": f"r{i}", "custom_id": line["custom_id"],
                            "response": {"status_code": r.status_code, "body": r.json()}, "error": None})
    random.Random(0).shuffle(results)
    output = tmp_path / "output.jsonl"
    output.write_text("\n".join(json.dumps(r) for r in results) + "\n")
    imported = run(http_cfg(labelled_copy, teacher_server, import_batch=str(output)), log=QUIET)
    assert imported["imported"] == len(lines) and imported["failed"] == 1
    expert, critic = labels(labelled_copy, "http:test")
    rules_expert, rules_critic = labels(labelled_copy, "rules")
    assert len(expert) + len(critic) // 5 == len(lines) - 1
    assert set(expert) <= set(rules_expert) and set(critic) <= set(rules_critic)
    again = run(http_cfg(labelled_copy, teacher_server, import_batch=str(output)), log=QUIET)
    assert again["imported"] == 0


def test_bad_batch_file_changes_nothing(labelled_copy, teacher_server, tmp_path):
    from pipeline.infra.common import BadInput

    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"custom_id": "expert|expert-1|nope", "response": {"status_code": 200, "body": {}}}\n')
    before = one(labelled_copy, "select count(*) from teacher_calls")
    with pytest.raises(BadInput, match="states this store does not have"):
        run(http_cfg(labelled_copy, teacher_server, import_batch=str(bad)), log=QUIET)
    bad.write_text("not json\n")
    with pytest.raises(BadInput, match="not a batch output line"):
        run(http_cfg(labelled_copy, teacher_server, import_batch=str(bad)), log=QUIET)
    assert one(labelled_copy, "select count(*) from teacher_calls") == before


def cli(home, server, *args, **popen):
    env = dict(os.environ, LLMPPO_HOME=str(home), PYTHONPATH=str(REPO), LLMPPO_API_KEY="sk-test-SECRET-9000")
    cmd = [sys.executable, "-m", "pipeline.cli", "label", "--teacher", "http", "--model", "test",
           "--base-url", getattr(server, "base_url", server), *args]
    return subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def label_in_process(home, base_url, *args, key=None):
    """``llmppo label --teacher http ...`` in this process: (exit code, stderr)."""
    env = {"LLMPPO_HOME": str(home), "LLMPPO_API_KEY": key, "OPENAI_API_KEY": None}
    r = CliRunner().invoke(EntryPoint(), ["label", "--teacher", "http", "--model", "test", "--base-url", base_url,
                                          "--concurrency", "2", *args], env=env, catch_exceptions=False)
    return r.exit_code, r.stderr


def test_llama_cpp_python_auto_json_object_exit_1_by_reason_then_retry(labelled_copy, server_as):
    """llama-cpp-python 0.3.36: json_schema gets HTTP 500, json_object + schema works, numbers can break bounds."""
    srv = server_as("llama-cpp-python", models=["tiny.gguf"])
    captions = [c for (c,) in one(labelled_copy, "select caption from states order by state_key")]
    for c in captions[-3:]:
        srv.faults[c].append("huge_score")  # grammar-valid JSON, a score of 3030303030303030.5
    for c in captions[-5:-3]:
        srv.faults[("expert", c)].extend(["500", "500"])  # both attempts of the expert call: its label is lost
    code, err = label_in_process(labelled_copy, srv.base_url, "--max-attempts", "2")
    assert code == 1, err
    assert "structured output: json_object (auto; refused json_schema)" in err
    assert "5 requested labels are missing: 5 after failed calls (--retry-failed asks them again)" in err
    assert "3 bad answer (first: bad answer: " in err  # the score, or the scores grafted onto an expert answer
    assert "2 HTTP 500 (first: failed after 2 attempt(s): HTTP 500: injected 500)" in err
    assert srv.formats().count("json_schema") == 1  # probed once, never sent again
    calls = one(labelled_copy, "select structured, status, reason, count(*) from teacher_calls "
                               "where teacher = 'http:test' group by all order by all")
    assert calls == [("json_object", "failed", "HTTP 500", 2), ("json_object", "failed", "bad answer", 3),
                     ("json_object", "ok", None, 2 * len(captions) - 5)]
    assert one(labelled_copy, "select max(abs(score)) from critic_scores")[0][0] <= 1  # only valid labels stored
    run_status = one(labelled_copy, "select status from runs where stage = 'label' order by started_at desc limit 1")
    assert run_status == [("incomplete",)]

    n = len(srv.requests)
    code, err = label_in_process(labelled_copy, srv.base_url)  # nothing new: says so, and why it is not done
    assert code == 1 and len(srv.requests) == n
    assert "0 teacher calls: no state is new to http:test, but 5 requested labels are missing because their " \
           "earlier calls failed (below); --retry-failed asks them again" in err

    code, err = label_in_process(labelled_copy, srv.base_url, "--retry-failed")
    assert code == 0, err
    assert labels(labelled_copy, "http:test") == labels(labelled_copy, "rules")


@pytest.mark.parametrize("profile,attrs,args,message", [
    ("vllm", {"models": ["Qwen/Qwen2.5-7B-Instruct"]}, (), "error: the server does not serve model 'test'"),
    ("ollama", {"models": ["qwen2.5:7b"]}, (), "try pulling it first"),
    ("vllm", {"api_key": "sk-right"}, (), "this server wants an API key: set LLMPPO_API_KEY"),
    ("llama-cpp-python", {}, ("--structured", "json_schema"), "does not take response_format json_schema"),
], ids=["vllm-unknown-model", "ollama-unknown-model", "vllm-key-missing", "llama-cpp-python-json-schema"])
def test_preflight_failure_exits_1_with_one_line(labelled_copy, server_as, profile, attrs, args, message):
    srv = server_as(profile, **attrs)
    before = one(labelled_copy, "select count(*) from teacher_calls")
    code, err = label_in_process(labelled_copy, srv.base_url, *args)
    assert code == 1 and err.count("\n") == 1 and err.startswith("error: ") and message in err, err
    assert srv.count() <= 1  # the probe call at most
    assert one(labelled_copy, "select count(*) from teacher_calls") == before  # a probe that stops the run is no label
    assert one(labelled_copy, "select status from runs where stage = 'label' order by started_at desc limit 1") == [
        ("failed",)]


def test_nothing_listening_exits_1_within_10_s(labelled_copy):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    p = cli(labelled_copy, f"http://127.0.0.1:{port}/v1")
    out, err = p.communicate(timeout=60)
    elapsed = time.monotonic() - start
    assert p.returncode == 1 and elapsed < 10, (p.returncode, elapsed, err)
    assert err.count("\n") == 1 and err.startswith("error: cannot reach the teacher server at http://127.0.0.1:")
    assert "connection refused" in err and "--base-url" in err and "Traceback" not in err
    assert one(labelled_copy, "select count(*) from teacher_calls where teacher = 'http:test'") == [(0,)]


def test_breaker_stops_the_run_and_the_next_run_finishes_the_job(labelled_copy, teacher_server):
    teacher_server.healthy_for = 6  # then HTTP 500 to everything
    code, err = label_in_process(labelled_copy, teacher_server.base_url, "--max-attempts", "1", "--breaker", "3")
    assert code == 1 and "error: stopped after " in err and " calls in a row failed with HTTP 500" in err, err
    failed = one(labelled_copy, "select count(*) from teacher_calls where status = 'failed'")[0][0]
    # 3 in a row, plus what the other worker had in flight at the stop and before a late success reset the count
    assert 3 <= failed <= 3 + 2 and len(teacher_server.requests) == 6 + failed
    assert one(labelled_copy, "select status from runs where stage = 'label' order by started_at desc limit 1") == [
        ("failed",)]
    teacher_server.healthy_for = None  # the server is mended
    code, err = label_in_process(labelled_copy, teacher_server.base_url)
    assert code == 1 and f"{failed} requested labels are missing: {failed} after failed calls (--retry-failed" in err
    code, err = label_in_process(labelled_copy, teacher_server.base_url, "--retry-failed")
    assert code == 0, err
    assert labels(labelled_copy, "http:test") == labels(labelled_copy, "rules")


# docs_http_recipes.md, one recipe per server: the llmppo flags as written there, against that server's profile
RECIPES = [
    ("vllm", ["Qwen/Qwen2.5-7B-Instruct"], "local-key",
     ["--model", "Qwen/Qwen2.5-7B-Instruct", "--concurrency", "16"], "json_schema"),
    ("ollama", ["qwen2.5:7b"], None, ["--model", "qwen2.5:7b", "--concurrency", "4"], "json_schema"),
    ("llama-cpp-python", ["qwen2.5-7b"], None,
     ["--model", "qwen2.5-7b", "--structured", "json_object", "--concurrency", "1"], "json_object"),
    ("llama-server", ["qwen2.5-7b-instruct-q4_k_m.gguf"], None, ["--model", "qwen2.5-7b", "--concurrency", "4"],
     "json_schema"),
    ("openai", ["gpt-4o-mini"], "sk-test-key",
     ["--model", "gpt-4o-mini", "--structured", "json_schema", "--concurrency", "8"], "json_schema"),
]


@pytest.mark.parametrize("profile,models,key,args,mode", RECIPES, ids=[r[0] for r in RECIPES])
def test_recipes(labelled_copy, server_as, profile, models, key, args, mode):
    srv = server_as(profile, models=models, api_key=key)
    code, err = label_in_process(labelled_copy, srv.base_url, *args, key=key)
    assert code == 0, err
    assert f"structured output: {mode}" in err
    teacher = "http:" + args[1]
    assert labels(labelled_copy, teacher) == labels(labelled_copy, "rules")
    assert one(labelled_copy, f"select distinct structured from teacher_calls where teacher = '{teacher}'") == [(mode,)]


def test_bad_structured_or_breaker_is_bad_usage(labelled_copy, teacher_server):
    for args, message in ((("--structured", "grammar"), "structured must be one of auto, json_schema"),
                          (("--breaker", "-1"), "breaker must be >= 0")):
        code, err = label_in_process(labelled_copy, teacher_server.base_url, *args)
        assert code == 2 and message in err, err
    assert teacher_server.count() == 0


def test_api_key_never_leaves_the_header(labelled_copy, teacher_server):
    p = cli(labelled_copy, teacher_server, "--max-attempts", "1")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert teacher_server.requests and all(r["auth"] == "Bearer sk-test-SECRET-9000" for r in teacher_server.requests)
    assert "SECRET" not in out + err
    for path in Path(labelled_copy).rglob("*"):
        if path.is_file():
            assert b"SECRET" not in path.read_bytes(), path
    # a failing run (server gone) prints no key and no traceback either
    teacher_server.stop()
    p = cli(labelled_copy, teacher_server, "--retry-failed", "--max-attempts", "1", "--tasks", "expert")
    out, err = p.communicate(timeout=120)
    assert "SECRET" not in out + err
    # a server that echoes the key it refused (in its 401 body), with tracebacks on: redacted everywhere
    with TeacherServer(profile="openai") as echo:
        echo.api_key, echo.echo_key, echo.healthy_for, echo.broken_fault = "sk-other", True, 0, "500"
        code, err = label_in_process(labelled_copy, echo.base_url, "--model", "echo", key="sk-test-SECRET-9000")
        assert code == 1 and "[API key]" in err and "SECRET" not in err
        r = CliRunner().invoke(EntryPoint(), ["--debug", "label", "--teacher", "http", "--base-url", echo.base_url],
                               env={"LLMPPO_HOME": str(labelled_copy), "LLMPPO_API_KEY": "sk-test-SECRET-9000"})
        trace = "".join(traceback.format_exception(r.exception))
        assert r.exit_code == 1 and "TeacherUnavailable" in trace and "[API key]" in trace
        assert "SECRET" not in r.stderr + r.stdout + trace
    for path in Path(labelled_copy).rglob("*"):
        if path.is_file():
            assert b"SECRET" not in path.read_bytes(), path


def test_sigkill_mid_run_then_resume(labelled_copy, teacher_server):
    teacher_server.latency_s = 0.15
    total = 2 * one(labelled_copy, "select count(*) from states")[0][0]
    # nothing is committed before the kill: what the killed run received lives in the journal only
    p = cli(labelled_copy, teacher_server, "--concurrency", "2", "--batch-size", "1000", "--commit-seconds", "1000")
    deadline = time.time() + 60
    while len(teacher_server.completed) < total // 3 and time.time() < deadline:
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    killed_at = time.time()
    p.wait()
    delivered_before_kill = {(c["caption"], c["task"]) for c in teacher_server.completed if c["time"] < killed_at - 0.05}
    assert 0 < len(delivered_before_kill) < total
    teacher_server.latency_s = 0.0
    n_before = len(teacher_server.requests)
    p = cli(labelled_copy, teacher_server)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert "recovered" in err  # the journal kept what the killed run had received
    asked_again = [(r["caption"], r["task"]) for r in teacher_server.requests[n_before:]]
    assert not set(asked_again) & delivered_before_kill  # nothing already paid for is asked again
    assert len(asked_again) == len(set(asked_again))  # and nothing twice within the run
    assert labels(labelled_copy, "http:test") == labels(labelled_copy, "rules")  # no duplicates, none missing
    assert one(labelled_copy, "select status, count(*) from runs where stage = 'label' group by 1 order by 1") == [
        ("abandoned", 1), ("ok", 2)]  # the killed run's row (and the fixture's rules run)
    assert one(labelled_copy, "select distinct structured from teacher_calls where teacher = 'http:test'") == [
        ("json_schema",)]  # the mode survives the journal's replay
    dup = one(labelled_copy, "select count(*) from (select state_key, task from teacher_calls where teacher = "
                             "'http:test' and status = 'ok' group by all having count(*) > 1)")
    assert dup == [(0,)]


def test_retrain_reads_http_labels_by_teacher_and_prompt_version(labelled_copy, teacher_server):
    from pipeline.infra.common import Artifacts, BadInput
    from pipeline.stages.retrain import RetrainConfig, load_labels

    run(http_cfg(labelled_copy, teacher_server), log=QUIET)
    art = Artifacts(str(labelled_copy))
    http_table, pvs = load_labels(RetrainConfig(home=str(labelled_copy), env_id="highway-fast-v0", method="il+rs", teacher="http:test"), art)
    rules_table, _ = load_labels(RetrainConfig(home=str(labelled_copy), env_id="highway-fast-v0", method="il+rs"), art)
    assert pvs == {"expert": "expert-1", "critic": "critic-1"}
    assert http_table.expert == rules_table.expert and http_table.digest == rules_table.digest
    with pytest.raises(BadInput, match="no expert labels of teacher 'http:other'"):
        load_labels(RetrainConfig(home=str(labelled_copy), env_id="highway-fast-v0", method="il", teacher="http:other"), art)
    run(http_cfg(labelled_copy, teacher_server, joint=True), log=QUIET)  # a second prompt version
    with pytest.raises(BadInput, match="several prompt versions"):
        load_labels(RetrainConfig(home=str(labelled_copy), env_id="highway-fast-v0", method="il", teacher="http:test"), art)
    table, pvs = load_labels(RetrainConfig(home=str(labelled_copy), env_id="highway-fast-v0", method="il", teacher="http:test",
                                           prompt_version="joint-1"), art)
    assert pvs == {"expert": "joint-1"} and table.expert == rules_table.expert
