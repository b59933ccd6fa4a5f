"""The http teacher against a real server on 127.0.0.1 that answers with the rules teacher."""

import time

import pytest

from labels.captioner import parse_caption
from labels.rules import critic_scores, expert_action
from labels.http_teacher import HttpTeacher, HttpTeacherConfig, parse_retry_after
from labels.teacher import LabelRequest

CAPTION = ("You are in the middle lane of 3 lanes, driving at a fast speed. In your lane a car is dangerously "
           "close ahead. To your left the lane is free. To your right the lane is occupied.")
OTHER = ("You are in the leftmost lane of 3 lanes, driving at a slow speed. In your lane the road ahead is clear. "
         "To your left there is no lane. To your right the lane is free.")


def teacher(server, **kw):
    cfg = dict(base_url=server.base_url, model="test", concurrency=4, deadline_s=1.0, max_attempts=4,
               backoff_base_s=0.01, backoff_max_s=0.05)
    cfg.update(kw)
    return HttpTeacher(HttpTeacherConfig(**cfg))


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
