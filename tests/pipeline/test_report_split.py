"""The README's results section: compact in a README.md, every command and the full headline in any other file."""

from __future__ import annotations

from pathlib import Path

from pipeline.report import markdown


def _method(method: str, ret: float, sr: float) -> dict:
    row = {"method": method, "env_id": "highway-fast-v0", "timesteps": 100, "teacher": "rules", "seeds": 3,
           "episodes": 4, "env_return": ret, "sr": sr, "mean_speed": 22.0, "distance": 600.0, "ss_min": 3.0,
           "ss_mean": 20.0, "action_mix": [0.2] * 5}
    return row | {k + "_std": 1.0 for k in ("env_return", "sr", "mean_speed", "distance", "ss_min", "ss_mean")}


def _reference(policy: str, ret: float) -> dict:
    return {"policy": policy, "env_return": ret, "sr": 100.0, "mean_speed": 20.0, "distance": 500.0, "ss_min": 30,
            "ss_mean": 30.0, "action_mix": [0.0, 0.0, 0.0, 0.0, 1.0]}


def _report(tmp_path: Path) -> dict:
    methods = [_method("il", 30.0, 90.0), _method("baseline", 20.0, 70.0)]
    cells = [{"method": m["method"], "seed": i, "setting": None, "env_return": m["env_return"] + d,
              "config": {"training": {}}} for m in methods for i, d in enumerate((-1.0, 0.0, 1.0))]
    data = {"experiment": "t", "methods": methods, "cells": cells, "run": None, "llm": [],
            "references": [_reference("teacher:rules", 25.0), _reference("ref:always-slower", 15.0)],
            "pipeline": ["llmppo rollout --env highway-fast-v0"]}
    return {"data": data, "figures": {"sr_speed": "sr_vs_speed.png", "iqm": "iqm_env_return.png"},
            "commands": ["llmppo experiment --name t"], "path": tmp_path / "reports" / "report.md"}


def test_the_compact_section_is_a_short_table_and_links_the_full_one(tmp_path):
    section = markdown.readme_section([_report(tmp_path)], "llmppo report --readme README.md", tmp_path,
                                      full_results="docs/results.md")
    lines = section.splitlines()
    assert lines[0] == markdown.README_BEGIN and lines[-1] == markdown.README_END and len(lines) <= 40
    assert "| method | seeds | env return | norm | SR % | vs its backbone's baseline |" in lines
    assert "| PPO + imitation (il) | 3 | 30.00 ± 1.00 | 1.50 | 90.0 ± 1.0 | **better** |" in lines
    assert "| PPO baseline | 3 | 20.00 ± 1.00 | 0.50 | 70.0 ± 1.0 |  |" in lines
    assert "| *reference: always SLOWER* | — | 15.00 | 0.00 | 100.0 | |" in lines
    assert "![SR against speed](reports/sr_vs_speed.png)" in lines and "iqm_env_return" not in section
    assert "[docs/results.md](docs/results.md)" in section
    assert "[reports/report.md](reports/report.md)" in section
    assert "llmppo rollout" not in section and "IQM [95% CI]" not in section


def test_the_full_section_keeps_the_commands_and_the_whole_headline(tmp_path):
    command = "llmppo report --readme docs/results.md"
    section = markdown.readme_section([_report(tmp_path)], command, tmp_path)
    assert "```\nllmppo rollout --env highway-fast-v0\nllmppo experiment --name t\n" + command + "\n```" in section
    assert "| method | seeds | env return | IQM [95% CI] | norm |" in section
    assert "![IQM env return with 95% intervals](reports/iqm_env_return.png)" in section
    assert "![SR against speed](reports/sr_vs_speed.png)" in section
    assert "](docs/results.md)" not in section
