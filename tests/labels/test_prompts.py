"""Prompt sets: chat stays as it was, base prompts for a small base model, few-shot examples that are the rules'."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from labels.caption.scene import ACTION_NAMES, parse_caption
from labels.store import LabelStore
from labels.teachers import prompts, rules

TASKS = ("expert", "critic", "suggest", "prefer")


def test_chat_prompts_keep_their_versions_and_every_set_has_its_own():
    assert [prompts.prompt_version(t) for t in TASKS] == ["expert-1", "critic-1", "suggest-1-k3", "prefer-1"]
    versions = {s: [prompts.prompt_version(t, 3, s) for t in TASKS] for s in prompts.PROMPT_SETS}
    flat = [v for vs in versions.values() for v in vs]
    assert len(flat) == len(set(flat)) == 4 * len(prompts.PROMPT_SETS)
    assert all("rules" in v for v in versions["base-fewshot-rules"])  # partly the rules: the name says so
    assert not any("rules" in v for s in ("chat", "base") for v in versions[s])
    with pytest.raises(ValueError, match="unknown prompt set 'tiny'"):
        prompts.prompt_version("expert", 3, "tiny")


def test_fewshot_examples_are_captions_the_rules_answer_with_every_action():
    acts = [rules.expert_action(parse_caption(c)) for c in prompts.FEWSHOT_CAPTIONS]
    assert sorted(acts) == list(range(len(ACTION_NAMES)))
    caption = prompts.FEWSHOT_CAPTIONS[0]
    for task in TASKS:
        pref = "cautious-1" if task == "prefer" else None
        [msg] = prompts.messages(task, caption, 3, pref, "base-fewshot-rules")
        assert msg["role"] == "user"  # a base model gets one turn, no system role
        question = msg["content"].splitlines()[-1]  # the one asked, unanswered
        answered = [line[len(question):].strip() for line in msg["content"].splitlines() if line.startswith(question)]
        assert len(answered) == 6 and answered[-1] == ""  # five examples answered, then the scene asked
        for example, answer in zip(prompts.FEWSHOT_CAPTIONS, answered):
            assert prompts.parse_answer(task, answer) == prompts.parse_answer(
                task, json.dumps(prompts.rules_answer(task, example, 3, pref)))
            assert json.loads(answer) == prompts.rules_answer(task, example, 3, pref)
        [zero] = prompts.messages(task, caption, 3, pref, "base")
        assert zero["content"].count(prompts.CAPTION_PREFIX) == 1 and zero["content"].endswith(":")


def test_label_with_base_prompts_stores_them_under_their_versions(labelled_copy, teacher_server):
    from labels.teachers.http import HttpTeacherConfig
    from pipeline.stages.label import LabelConfig, run

    http = HttpTeacherConfig(base_url=teacher_server.base_url, model="test", concurrency=4, prompts="base-fewshot-rules")
    summary = run(LabelConfig(home=str(labelled_copy), teacher="http", tasks=["expert"], http=http), log=lambda _: None)
    with LabelStore(Path(labelled_copy) / "labels.duckdb", read_only=True) as s:
        rows = s.query("select e.state_key, e.action, e.prompt_version, c.prompt from expert_actions e "
                       "join teacher_calls c on c.state_key = e.state_key and c.teacher = e.teacher "
                       "and c.prompt_version = e.prompt_version where e.teacher = 'http:test'")[1]
        rules_labels = dict(s.query("select state_key, action from expert_actions where teacher = 'rules'")[1])
    assert summary["calls"] == len(rows) == len(rules_labels)
    assert {r[2] for r in rows} == {"expert-base-fewshot-rules-1"}
    assert all(r[3].count(prompts.CAPTION_PREFIX) == 6 for r in rows)  # the examples are in the stored prompt
    assert {k: a for k, a, *_ in rows} == rules_labels  # the test server answers as the rules do


def test_base_sets_keep_a_small_model_inside_the_schema():
    """Revision 2 of the base critic: the grammar allows only the score steps, so a score of 2 cannot be written."""
    assert prompts.prompt_version("critic", 3, "base") == "critic-base-2"
    assert prompts.prompt_version("expert", 3, "base") == "expert-base-1"
    fmt = prompts.response_format("critic", 3, "json_object", "base")["schema"]["properties"]["scores"]
    assert all(p == {"enum": list(prompts.SCORE_STEPS)} for p in fmt["properties"].values())
    chat = prompts.response_format("critic", 3, "json_object")["schema"]["properties"]["scores"]["properties"]["IDLE"]
    assert chat == {"type": "number", "minimum": -1, "maximum": 1}  # the chat set's schema is as it was
    every_step = json.dumps({"scores": dict(zip(ACTION_NAMES, prompts.SCORE_STEPS))})
    assert prompts.parse_answer("critic", every_step) == {"critic": [float(x) for x in prompts.SCORE_STEPS]}
    items = prompts.answer_schema("suggest", 3, "base")["properties"]["suggestions"]["items"]
    assert items["maxLength"] == prompts.SHORT_SUGGESTION < 300


def test_a_raw_newline_inside_a_suggestion_is_an_answer_not_a_failure():
    """llama-cpp-python's grammar lets control characters into strings: 50 of 50 Gemma suggest calls had one."""
    text = '{"suggestions": ["slow\ndown", "keep  right", "brake"]}'
    assert prompts.parse_answer("suggest", text) == {"suggest": ["slow down", "keep right", "brake"]}
    with pytest.raises(prompts.ParseError, match="not a JSON object"):
        prompts.parse_answer("suggest", '{"suggestions": ["slow down", "keep right", "brake"]')
