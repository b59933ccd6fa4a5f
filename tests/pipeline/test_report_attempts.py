"""Above the teacher across protocols (pipeline/report/attempts.py), from hand-made data in ``collect``'s shapes."""

from __future__ import annotations

import pytest

from pipeline.report import attempts
from pipeline.report.collect import band_half_width

SEEDS = [100, 101, 102, 103, 104]


def _data(name: str, scores: dict[str, list[float]], via: float, every: float = 24.67, settings: dict | None = None,
          protocol: bool = True, finished: int = 5) -> dict:
    cells = [{"cell": f"{m}-s{s}", "method": m, "seed": s, "env_return": r, "setting": None, "value": None,
              "config": {}} for m, rs in scores.items() for s, r in zip(SEEDS, rs)]
    run = {"timesteps": 200000, **({"settings": settings} if settings else {}),
           **({"protocol": {"name": name, "seeds": SEEDS}} if protocol else {})}
    refs = [{"policy": "teacher:rules@labels", "env_return": via, "seed_returns": [via] * 5},
            {"policy": "teacher:rules", "env_return": every}, {"policy": "ref:always-slower", "env_return": 20.9}]
    methods = [{"method": m, "seeds": finished if m != "baseline" else 5, "env_return": sum(v) / len(v)}
               for m, v in scores.items()]
    return {"experiment": name, "cells": cells, "methods": methods, "references": refs, "run": run}


LONG = _data("long", {"baseline": [24.0, 24.2, 23.8, 24.1, 23.9], "bc+ppo": [25.0, 25.1, 24.9, 25.2, 24.8],
                      "il": [23.0, 25.0, 22.0, 24.0, 26.0]}, via=23.6, settings={"kick_final": 0.0})
ATTN = _data("attn", {"baseline": [22.0, 22.5, 21.0, 23.0, 22.2], "bc+ppo": [23.7, 23.5, 23.9, 23.6, 23.8]}, via=23.7,
             settings={"extractor": "attention"})


def test_each_guided_method_is_a_row_above_only_beyond_its_interval():
    found = attempts.rows([LONG, ATTN])
    assert [(r["experiment"], r["method"]) for r in found] == [("long", "bc+ppo"), ("long", "il"), ("attn", "bc+ppo")]
    bc = found[0]
    assert bc["mean"] == pytest.approx(25.0)
    assert bc["half_width"] == pytest.approx(band_half_width([25.0, 25.1, 24.9, 25.2, 24.8]))
    assert bc["above"] and bc["adjusted_p"] is not None and bc["setup"] == "200k steps, kick_final 0"
    assert not found[1]["above"] and found[1]["adjusted_p"] is None  # il's mean 24.0 is above 23.6, its low end is not
    assert not found[2]["above"] and found[2]["setup"] == "200k steps, extractor attention"  # 23.70 is not above 23.7


def test_the_section_says_how_many_cleared_the_bar_and_which_reached_highest():
    text = "\n".join(attempts.lines([LONG, ATTN], heading="###"))
    assert text.startswith("### Above the teacher: every attempt")
    assert "| `long` | kickstarted PPO (bc+ppo) | 200k steps, kick_final 0 | 5 | 25.00 ± " in text
    assert ("1 of 3 finished attempts are above the teacher via labels beyond their interval, 1 of them also above "
            "the rules teacher on every state") in text
    assert "The highest low end: kickstarted PPO (bc+ppo) in `long` (200k steps, kick_final 0)" in text


def test_unfinished_and_unprotocolled_experiments():
    pending = _data("half", {"baseline": [24.0, 24.2, 23.8, 24.1, 23.9], "bc+ppo": [25.0, 25.1, 24.9]}, via=23.6,
                    finished=3)
    assert [r["pending"] for r in attempts.rows([pending])] == ["pending (3 of 5 declared seeds)"]
    assert "| pending |" in "\n".join(attempts.lines([pending, LONG]))
    free = _data("free", {"baseline": [24.0] * 5, "bc": [25.0, 25.1, 24.9, 25.0, 25.0]}, via=23.6, protocol=False)
    assert attempts.rows([free]) == []  # not on held-out test episodes: no attempt
    assert attempts.lines([free, ATTN]) == []  # one attempt is no comparison of attempts


def test_a_student_that_copies_its_teacher_ties_with_it():
    """dagger drives as the rules on every state: its rounded seed scores differ from the row in the 10th decimal."""
    every = 24.674974119814543
    copy = _data("copy", {"baseline": [24.0, 24.2, 23.8, 24.1, 23.9], "dagger": [round(every, 9)] * 5}, via=23.6,
                 every=every)
    (row,) = attempts.rows([copy])
    assert row["above"] and "0 of them also above the rules teacher on every state" in attempts.summary([row])
