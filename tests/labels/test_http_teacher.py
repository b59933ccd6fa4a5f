"""The http teacher against a real server on 127.0.0.1 that answers with the rules teacher,
as itself or as llama-cpp-python, llama-server, vLLM, Ollama or OpenAI answer (tests/teacher_server.py)."""

import asyncio
import socket
import time

import pytest

from labels.caption.scene import parse_caption
from labels.teachers.base import LabelRequest, TeacherAnswer
from labels.teachers.http import HttpTeacher, HttpTeacherConfig, TeacherUnavailable, parse_retry_after
from labels.teachers.http_errors import CircuitBreaker, error_message
from labels.teachers.prompts import answer_schema
from labels.teachers.rules import critic_scores, expert_action

CAPTION = ("You are in the middle lane of 3 lanes, driving at a fast speed. In your lane a car is dangerously "
           "close ahead. To your left the lane is free. To your right the lane is occupied.")
OTHER = ("You are in the leftmost lane of 3 lanes, driving at a slow speed. In your lane the road ahead is clear. "
         "To your left there is no lane. To your right the lane is free.")


def teacher(server, api_key=None, **kw):
    cfg = dict(base_url=server.base_url if hasattr(server, "base_url") else server, model="test", concurrency=4,
               deadline_s=1.0, max_attempts=4, backoff_base_s=0.01, backoff_max_s=0.05)
    cfg.update(kw)
    return HttpTeacher(HttpTeacherConfig(**cfg), api_key=api_key)


def preflight(t: HttpTeacher, req: LabelRequest | None = None):
    return asyncio.run(t.preflight(req or LabelRequest("k", CAPTION, "critic")))


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


FAULTS = [
    # id, faults in order (one per attempt), task, ok, attempts, error text
    ("500-then-ok", ["500"], "expert", True, 2, None),
    ("500-every-time", ["500"] * 4, "expert", False, 4, "HTTP 500"),
    ("429-retry-after-seconds", ["429"], "expert", True, 2, None),
    ("429-retry-after-date", ["429date"], "critic", True, 2, None),
    ("connection-reset", ["reset"], "expert", True, 2, None),
    ("slow-drip-hits-deadline", ["drip"], "expert", True, 2, None),
    ("hang-hits-deadline", ["hang"], "expert", True, 2, None),
    ("hang-every-time", ["hang"] * 4, "expert", False, 4, "deadline"),
    ("400-not-retried", ["400"], "expert", False, 1, "HTTP 400"),
    ("malformed-json", ["malformed"], "expert", False, 1, "not a JSON"),
    ("action-outside-the-five", ["bad_action"], "expert", False, 1, "action must be one of"),
    ("score-of-7", ["score7"], "critic", False, 1, "score of IDLE"),
    ("grammar-valid-score-out-of-bounds", ["huge_score"], "critic", False, 1, "got 3030303030303030.5"),
    ("finish-reason-length", ["length"], "expert", False, 1, "finish_reason = length"),
    ("extra-prose", ["prose"], "expert", False, 1, "not a JSON"),
    ("refusal", ["refusal"], "critic", False, 1, "refused"),
]


@pytest.mark.parametrize("faults,task,ok,attempts,error", [f[1:] for f in FAULTS], ids=[f[0] for f in FAULTS])
def test_fault_modes(teacher_server, faults, task, ok, attempts, error):
    teacher_server.retry_after = "0.2"
    teacher_server.faults[CAPTION].extend(faults)
    start = time.monotonic()
    [answer] = teacher(teacher_server).answer([LabelRequest("k", CAPTION, task)])
    elapsed = time.monotonic() - start
    assert answer.ok is ok and answer.attempts == attempts
    assert teacher_server.count(CAPTION) == attempts  # bounded: exactly the attempts we report
    if ok:
        slots = parse_caption(CAPTION)
        assert answer.value == (critic_scores(slots) if task == "critic" else expert_action(slots))
    else:
        assert error in answer.error and answer.value is None
        if faults[0] in ("malformed", "prose", "bad_action", "score7"):
            assert answer.response  # the raw text is kept for teacher_calls
    if faults[0] == "429":
        assert elapsed >= 0.2  # Retry-After honoured
    assert elapsed < 6  # nothing hangs: at most 4 attempts of a 1 s deadline


def test_retry_after_is_capped(teacher_server):
    teacher_server.retry_after = "3600"
    teacher_server.faults[CAPTION].append("429")
    start = time.monotonic()
    [a] = teacher(teacher_server, retry_after_max_s=0.3).answer([LabelRequest("k", CAPTION, "expert")])
    assert a.ok and 0.3 <= time.monotonic() - start < 2


def test_parse_retry_after():
    assert parse_retry_after("2.5") == 2.5
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == pytest.approx(10.0)
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None


def test_schema_fallback_when_the_server_rejects_it(teacher_server):
    teacher_server.default_fault = "no_schema"
    t = teacher(teacher_server)
    answers = t.answer([LabelRequest("a", CAPTION, "expert"), LabelRequest("b", OTHER, "expert")])
    assert all(a.ok for a in answers)
    assert teacher_server.requests[0]["schema"] and not teacher_server.requests[-1]["schema"]


def test_concurrency_is_bounded(teacher_server):
    teacher_server.latency_s = 0.05
    reqs = [LabelRequest(f"k{i}", CAPTION if i % 2 else OTHER, "expert") for i in range(24)]
    answers = teacher(teacher_server, concurrency=4).answer(reqs)
    assert all(a.ok for a in answers) and len(answers) == 24
    assert 2 <= teacher_server.peak <= 4


def test_joint_answers_both_tasks_in_one_call(teacher_server):
    [expert, critic] = teacher(teacher_server, joint=True).answer([LabelRequest("k", CAPTION, "joint")])
    assert teacher_server.count() == 1
    assert (expert.request.task, expert.value) == ("expert", 0)
    assert critic.request.task == "critic" and critic.value[0] == 1.0
    assert expert.call_id == critic.call_id and expert.prompt_version == "joint-1"


def test_temperature_zero_seed_and_schema_in_the_body(teacher_server):
    body = teacher(teacher_server).body("critic", CAPTION)
    assert body["temperature"] == 0 and body["seed"] == 0
    assert body["response_format"]["json_schema"]["schema"]["required"] == ["scores"]
    assert CAPTION in body["messages"][1]["content"]


def test_api_key_only_in_the_header(teacher_server, monkeypatch):
    monkeypatch.setenv("LLMPPO_API_KEY", "sk-test-SECRET-42")
    t = teacher(teacher_server)
    [a] = t.answer([LabelRequest("k", CAPTION, "expert")])
    assert teacher_server.requests[0]["auth"] == "Bearer sk-test-SECRET-42"
    text = repr(t) + repr(t.config) + repr(a) + str(vars(t.config))
    assert "SECRET" not in text


def test_body_per_structured_mode():
    t = teacher("http://127.0.0.1:1/v1")
    assert t.body("critic", CAPTION, mode="json_object")["response_format"] == {
        "type": "json_object", "schema": answer_schema("critic")}  # the llama.cpp shape: schema beside type
    assert t.body("critic", CAPTION, mode="json_schema")["response_format"]["json_schema"]["schema"] == \
        answer_schema("critic")
    assert "response_format" not in t.body("critic", CAPTION, mode="off")
    assert teacher("http://x/v1", structured="schema").structured == "json_schema"  # the old name still works
    with pytest.raises(ValueError, match="structured must be one of auto, json_schema, json_object, off"):
        teacher("http://x/v1", structured="grammar")


AUTO = [
    # profile, the mode auto settles on, the response_format types sent by the probe call
    ("llama-cpp-python", "json_object", ["json_schema", "json_object"]),  # HTTP 500 to json_schema (0.3.36)
    ("llama-server", "json_schema", ["json_schema"]),
    ("vllm", "json_schema", ["json_schema"]),
    ("ollama", "json_schema", ["json_schema"]),
    ("openai", "json_schema", ["json_schema"]),
    ("plain", "off", ["json_schema", "json_object", None]),
]


@pytest.mark.parametrize("profile,mode,sent", AUTO, ids=[a[0] for a in AUTO])
def test_auto_settles_on_the_first_mode_the_server_takes(server_as, profile, mode, sent):
    srv = server_as(profile)
    t = teacher(srv)
    pre = preflight(t)
    assert pre.structured == t.structured == mode
    assert srv.formats() == sent  # one request per refused mode: nothing retried in vain
    [a] = pre.answers
    assert a.ok and a.attempts == 1 and a.structured == mode  # the probe is a real, kept answer
    assert pre.models == ["test"]
    if len(sent) > 1:
        assert "refused response_format json_schema" in pre.notes[0]
    [b] = t.answer([LabelRequest("b", OTHER, "expert")])
    assert b.ok and srv.formats()[-1] == sent[-1] and b.structured == mode  # the run goes on in that mode


def test_a_refused_explicit_mode_stops_at_once(server_as):
    srv = server_as("llama-cpp-python")
    with pytest.raises(TeacherUnavailable, match="does not take response_format json_schema: HTTP 500: .*Input should be "
                                                 "'text' or 'json_object'.*--structured auto, or json_object"):
        preflight(teacher(srv, structured="json_schema"))
    assert srv.formats() == ["json_schema"]  # a 500 that names response_format is not retried
    [a] = teacher(srv, structured="json_schema").answer([LabelRequest("k", CAPTION, "expert")])
    assert not a.ok and a.attempts == 1 and a.reason == "structured output rejected"
    assert "HTTP 500" in a.error and "literal_error" in a.response
    [b] = teacher(srv, structured="json_object").answer([LabelRequest("k", CAPTION, "expert")])
    assert b.ok and srv.formats()[-1] == "json_object"


STOPS = [
    # id, profile (None: nothing listening), server attributes, teacher settings, message
    ("nothing-listening", None, {}, {}, r"cannot reach the teacher server at .*connection refused.*--base-url"),
    ("vllm-no-key", "vllm", {"api_key": "sk-right"}, {}, r"HTTP 401: Unauthorized\); this server wants an API key"),
    ("vllm-wrong-key", "vllm", {"api_key": "sk-right"}, {"api_key": "sk-wrong"}, r"401.*was refused"),
    ("llama-cpp-python-wrong-key", "llama-cpp-python", {"api_key": "sk-right"}, {"api_key": "sk-wrong"},
     r"HTTP 401: Invalid API key"),
    ("llama-server-wrong-key", "llama-server", {"api_key": "sk-right"}, {"api_key": "sk-wrong"},
     r"HTTP 401: Invalid API Key"),
    ("openai-wrong-key", "openai", {"api_key": "sk-right"}, {"api_key": "sk-wrong-1234"},
     r"Incorrect API key provided: sk-\*+1234"),
    ("vllm-unknown-model", "vllm", {"models": ["Qwen/Qwen2.5-7B-Instruct"]}, {},
     r"does not serve model 'test' \(HTTP 404: The model `test` does not exist.\); it serves Qwen/Qwen2.5-7B"),
    ("ollama-unknown-model", "ollama", {"models": ["qwen2.5:7b"]}, {},
     r"model \"test\" not found, try pulling it first.*pass one as --model"),
    ("openai-unknown-model-no-list", "openai", {"models": ["gpt-4o-mini"]}, {"model": "gpt-5o"},
     r"does not serve model 'gpt-5o'"),
    ("no-v1-in-base-url", "vllm", {"models": None}, {"path": ""}, r"there is no .*ends in /v1"),
]


@pytest.mark.parametrize("profile,attrs,settings,message", [s[1:] for s in STOPS], ids=[s[0] for s in STOPS])
def test_preflight_stops_with_cause_and_remedy(server_as, profile, attrs, settings, message):
    settings = dict(settings)
    key = settings.pop("api_key", None)
    if profile is None:
        base = f"http://127.0.0.1:{closed_port()}/v1"
    else:
        srv = server_as(profile, **attrs)
        base = srv.base_url.removesuffix("/v1") + settings.pop("path", "/v1")
    start = time.monotonic()
    with pytest.raises(TeacherUnavailable, match=message) as info:
        preflight(teacher(base, api_key=key, **settings))
    assert time.monotonic() - start < 3  # at once: no retries, no backoff
    assert "\n" not in str(info.value)  # one line
    if profile is not None:
        assert srv.count() <= 1  # at most the probe call


def test_llama_cpp_serves_any_model_name_and_says_so(server_as):
    srv = server_as("llama-cpp-python", models=["tiny.gguf"])
    pre = preflight(teacher(srv, model="qwen"))
    assert pre.structured == "json_object" and pre.answers[0].ok
    assert any("lists tiny.gguf, not 'qwen', and answered anyway" in n for n in pre.notes)


def test_no_model_list_is_fine(server_as):
    srv = server_as("ollama", models=None)  # GET /v1/models answers 404: the probe call decides
    srv.profile = srv.profile.__class__(**{**vars(srv.profile), "checks_model": False})
    pre = preflight(teacher(srv))
    assert pre.models is None and pre.answers[0].ok and srv.gets == ["/v1/models"]


ERROR_BODIES = [
    ('{"error": {"message": "The model `x` does not exist.", "type": "NotFoundError", "code": 404}}',
     "The model `x` does not exist."),
    ('{"object": "error", "message": "old vLLM", "type": "BadRequestError", "code": 400}', "old vLLM"),
    ('{"error": "Unauthorized"}', "Unauthorized"),
    ('{"detail": "Invalid API key"}', "Invalid API key"),
    ('{"detail": [{"loc": ["body", "model"], "msg": "field required"}]}', '[{"loc": ["body", "model"], "msg": "field required"}]'),
    ("<html>\n  <h1>502 Bad Gateway</h1>\n</html>", "<html> <h1>502 Bad Gateway</h1> </html>"),
    ("", "(empty body)"),
    ("x" * 500, "x" * 297 + "..."),
]


@pytest.mark.parametrize("body,message", ERROR_BODIES, ids=["openai", "vllm-old", "vllm-auth", "fastapi", "fastapi-422",
                                                            "proxy-html", "empty", "long"])
def test_error_message_finds_the_servers_words(body, message):
    assert error_message(body) == message


def test_the_servers_error_body_is_kept(teacher_server):
    teacher_server.faults[CAPTION].extend(["500"] * 2)
    [a] = teacher(teacher_server, max_attempts=2).answer([LabelRequest("k", CAPTION, "expert")])
    assert a.error == "failed after 2 attempt(s): HTTP 500: injected 500" and a.reason == "HTTP 500"
    assert '"injected 500"' in a.response


def _failure(reason):
    return [TeacherAnswer(LabelRequest("k", "c", "expert"), ok=reason is None, reason=reason, error=reason)]


@pytest.mark.parametrize("reasons,trips", [
    (["HTTP 500"] * 3, True),
    (["connection"] * 3, True),
    (["HTTP 500", "HTTP 500", None, "HTTP 500", "HTTP 500"], False),  # a success resets the count
    (["HTTP 500", "HTTP 503", "HTTP 500"], False),  # not the same kind
    (["bad answer"] * 10, False),  # a weak model's answers are recorded state by state
], ids=["5xx", "connection", "reset-by-success", "mixed", "bad-answers-never"])
def test_circuit_breaker_counts_same_kind_runs(reasons, trips):
    b = CircuitBreaker(3)
    for r in reasons:
        b.record(_failure(r))
    assert b.open is trips


def test_breaker_stops_the_stream(teacher_server):
    teacher_server.healthy_for, teacher_server.broken_fault = 2, "500"  # the server breaks after two answers
    reqs = [LabelRequest(f"k{i}", CAPTION, "expert") for i in range(40)]
    t = teacher(teacher_server, concurrency=2, max_attempts=2, breaker=4)
    got = []

    async def consume():
        async for answers in t.stream(reqs):
            got.extend(answers)

    with pytest.raises(TeacherUnavailable, match=r"stopped after \d calls in a row failed with HTTP 500 \(first: "
                                                 r"failed after 2 attempt\(s\): HTTP 500: injected 500\); \d+ calls "
                                                 "were not sent.*--retry-failed"):
        asyncio.run(consume())
    # 4 in a row, plus the other worker's call in flight at the stop and one before a late success reset the count
    assert sum(a.ok for a in got) == 2 and 4 <= len(got) - 2 <= 4 + 2
    assert teacher_server.count() == 2 + 2 * (len(got) - 2)


def test_a_server_that_echoes_the_key_gets_it_redacted(server_as):
    srv = server_as("openai", api_key="sk-right", echo_key=True)
    t = teacher(srv, api_key="sk-test-SECRET-42")
    with pytest.raises(TeacherUnavailable) as info:
        preflight(t)
    assert "SECRET" not in str(info.value) and "[API key]" in str(info.value)
    [a] = t.answer([LabelRequest("k", CAPTION, "expert")])
    assert not a.ok and "SECRET" not in a.error + a.response + repr(a)
