"""The teacher-quality curve of the report (pipeline/report/quality.py), from hand-made data in ``collect``'s shapes."""

from __future__ import annotations

import pytest

from pipeline.report import quality
from pipeline.report.collect import band_half_width

BASE = [24.0, 24.1, 23.9, 24.05]
BC = {1.0: [25.0, 25.1, 24.9, 25.05], 0.6: [24.9, 25.0, 24.8, 24.95], 0.2: [21.0, 22.0, 21.5, 21.2]}
"""bc: better than the baseline after Holm at 1.0 and 0.6, worse at 0.2."""
IL = {1.0: [24.0, 26.0, 22.0, 24.5], 0.6: [24.1, 24.3, 23.9, 24.0], 0.2: [23.9, 24.2, 24.0, 24.1]}
"""il: never better; at 0.2 it has the highest mean."""


def _cell(method: str, seed: int, ret: float, agreement: float | None) -> dict:
    teacher = None if method == "baseline" else "rules" if agreement == 1.0 else f"noisy:rules@{agreement:.2f}"
    return {"cell": f"{method}-s{seed}", "method": method, "seed": seed, "env_return": ret, "sr": 90.0,
            "setting": "agreement" if agreement not in (None, 1.0) else None, "value": agreement,
            "config": {"training": {"teacher": teacher} if teacher else {}}}


def _data() -> dict:
    cells = [_cell("baseline", i, r, None) for i, r in enumerate(BASE)]
    cells += [_cell(m, i, r, a) for m, by in (("bc", BC), ("il", IL)) for a, rs in by.items() for i, r in enumerate(rs)]
    run = {"teacher": "rules", "sweeps": {"agreement": [0.6, 0.2]},
           "teacher_quality": {"rules": {"declared": 1.0, "measured": 1.0, "keys": 200},
                               "noisy:rules@0.60": {"declared": 0.6, "measured": 0.63, "keys": 200},
                               "noisy:rules@0.20": {"declared": 0.2, "measured": 0.19, "keys": 200},
                               "http:gemma-3-270m": {"declared": None, "measured": 0.25, "keys": 104, "placed": True}}}
    refs = [{"policy": "teacher:rules@labels", "env_return": 23.6, "sr": 91.0},
            {"policy": "teacher:noisy:rules@0.20", "env_return": 15.0, "sr": 30.0},
            {"policy": "ref:always-slower", "env_return": 20.6, "sr": 96.0}]
    return {"cells": cells, "run": run, "references": refs, "anchors": (20.6, 23.6)}


def test_points_are_per_method_and_teacher_at_the_measured_agreement():
    curve = quality.points(_data())
    bc = {r["teacher"]: r for r in curve["bc"]}
    assert [r["measured"] for r in curve["bc"]] == [1.0, 0.63, 0.19]
    assert bc["noisy:rules@0.20"]["env_return"] == pytest.approx(sum(BC[0.2]) / 4)
    assert bc["noisy:rules@0.20"]["half_width"] == pytest.approx(band_half_width(BC[0.2]))
    assert bc["rules"]["norm"] == pytest.approx((sum(BC[1.0]) / 4 - 20.6) / 3.0)
    placed = [t for t in quality.teachers(_data()) if t["placed"]]
    assert [(t["teacher"], t["measured"], t["keys"]) for t in placed] == [("http:gemma-3-270m", 0.25, 104)]


def test_the_answer_names_where_each_method_stops_helping():
    text = quality.answer(_data())
    assert text.startswith("Better than the baseline (Welch, Holm-corrected across the curve's 6 points) at every "
                           "agreement from the teacher's own down to: bc down to agreement 0.63 (il: not even with "
                           "the teacher itself)")
    assert "; worse than the baseline at every agreement up to: bc 0.19 (il: worse at none);" in text
    assert "gemma" not in text  # its measured 0.25 lies above where bc is worse
    assert "at the lowest agreement every method has (0.19) il has the highest mean (24.05" in text
    low = _data()
    low["run"]["teacher_quality"]["http:gemma-3-270m"]["measured"] = 0.1
    assert "http:gemma-3-270m's labels (measured agreement 0.10) lie in that range for bc;" in quality.answer(low)
    judged = quality.verdicts(_data())
    assert judged[("bc", 0.2)].verdict == "worse" and judged[("bc", 0.6)].verdict == "better"
    assert judged[("bc", 0.6)].family == 6


def test_no_answer_while_seeds_are_missing_or_without_a_sweep():
    data = _data()
    data["cells"] = [c for c in data["cells"] if c["seed"] == 0]
    assert quality.answer(data).startswith("The teacher-quality curve is pending (a point has 1 seed)")
    data = _data()
    data["run"]["protocol"] = {"name": "q", "seeds": [100, 101, 102, 103, 104]}
    data["methods"] = [{"seeds": 4}]
    assert "pending (4 of 5 declared seeds)" in quality.answer(data)
    plain = _data()
    plain["run"].pop("sweeps")
    plain["cells"] = [c for c in plain["cells"] if c["setting"] is None]
    assert quality.points(plain) == {} and quality.answer(plain) is None and quality.lines(plain, {}) == []


def test_the_section_lists_the_teachers_rows_and_the_placed_teacher():
    lines = quality.lines(_data(), {"quality": "quality.png"})
    assert "| bc | noisy:rules@0.60 | 0.63 (0.6) | 4 | 24.91 ± " in "\n".join(lines)
    assert "| rules | 1.00 | 200 | 23.60 | 91.0 |" in lines
    assert "| noisy:rules@0.20 | 0.19 | 200 | 15.00 | 30.0 |" in lines
    assert "| http:gemma-3-270m | 0.25 | 104 | not trained on (placed by its agreement only) | — |" in lines
    assert quality.lines({"cells": [_cell("baseline", 0, 20.0, None)], "run": {}, "references": [],
                          "anchors": (None, None)}, {}) == []


def test_a_pending_curve_shows_no_verdict_and_a_single_seed_point_is_not_tested():
    data = _data()
    data["cells"] = [c for c in data["cells"] if not (c["method"] == "bc" and c["value"] == 0.2 and c["seed"] > 0)]
    assert ("bc", 0.2) not in quality.verdicts(data) and ("bc", 0.6) in quality.verdicts(data)
    rows = [line for line in quality.lines(data, {}) if line.startswith("| bc | ")]
    assert rows and all(line.endswith("| pending (a point has 1 seed) |") for line in rows)


def _dagger_curve() -> dict:
    """A second declared curve, of one method and no placed teacher: dagger worse at 0.6 and 0.2, never better."""
    data = _data()
    dagger = {1.0: [24.1, 24.0, 23.9, 24.2], 0.6: [20.0, 20.5, 20.2, 20.1], 0.2: [14.0, 15.0, 14.5, 14.2]}
    data["cells"] = [c for c in data["cells"] if c["method"] == "baseline"]
    data["cells"] += [_cell("dagger", i, r, a) for a, rs in dagger.items() for i, r in enumerate(rs)]
    data["run"]["teacher_quality"].pop("http:gemma-3-270m")
    return data | {"experiment": "quality-dagger"}


def test_several_curves_give_one_answer_with_every_method_ranked_at_the_lowest_agreement():
    first, second = _data() | {"experiment": "quality"}, _dagger_curve()
    text = quality.combined_answer([first, second])
    assert text.startswith("Better than the baseline (Welch against each curve's own baseline, Holm-corrected within "
                           "each curve: `quality`: il, bc over 6 points; `quality-dagger`: dagger over 3 points) at "
                           "every agreement from the teacher's own down to: bc down to agreement 0.63 (il, dagger: not "
                           "even with the teacher itself); worse than the baseline at every agreement up to: bc 0.19; "
                           "dagger 0.63 (il: worse at none). At each curve's lowest agreement"), text
    assert "gemma" not in text  # placed on quality's curve only, where bc is worse below its 0.25 alone
    lows = text.split("At each curve's lowest agreement, best first: ")[1]
    assert lows.startswith("il 24.05 ± ") and lows.index("bc 21.43") < lows.index("dagger 14.43"), lows
    placed = _dagger_curve()
    placed["run"]["teacher_quality"]["http:gemma-3-270m"] = {"declared": None, "measured": 0.3, "keys": 90, "placed": True}
    assert text.replace("(il: worse at none)", "(il: worse at none); http:gemma-3-270m's labels (measured agreement "
                        "0.30) lie in that range for dagger") == quality.combined_answer([first, placed])
    assert "Not in this answer" not in text
    twice = quality.combined_answer([first, _data() | {"experiment": "quality-long"}])  # one method on two curves
    assert "bc (`quality`) down to agreement 0.63; bc (`quality-long`) down to agreement 0.63" in twice
    second["run"]["protocol"] = {"name": "quality-dagger", "seeds": [100, 101, 102, 103, 104]}
    second["methods"] = [{"seeds": 4}]
    text = quality.combined_answer([first, second])
    assert "dagger" not in text.split(" Not in this answer yet")[0]  # a pending curve gives no verdict
    assert text.endswith("Not in this answer yet: `quality-dagger` is pending (4 of 5 declared seeds).")
    assert quality.combined_answer([first]) == quality.answer(first)
    assert quality.combined_answer([]) is None


def test_the_compact_readme_has_one_teacher_quality_paragraph_for_every_curve(tmp_path):
    from pipeline.report import markdown
    from tests.pipeline.test_report_holm import _data as headline_data

    headline = headline_data()
    extra = {"methods": [], "iqms": {}}  # no attempt above the teacher: attempts.rows reads nothing of them
    datas = [headline, _data() | {"experiment": "quality"} | extra, _dagger_curve() | extra]
    reports = [{"data": d, "figures": {"sr_speed": "s.png"}, "commands": [],
                "path": tmp_path / "reports" / d["experiment"] / "report.md"} for d in datas]
    compact = markdown.readme_section(reports, "x", tmp_path, full_results="docs/results.md")
    assert compact.count("How good must the teacher be?") == 1
    assert "### How good must the teacher be? Experiments `quality` `quality-dagger`" in compact
    assert quality.combined_answer(datas[1:]) in compact
    assert "(reports/quality/report.md), [reports/quality-dagger/report.md]" in compact


def test_a_protocols_commands_name_only_the_labels_of_the_teachers_it_places(tmp_path):
    from datetime import datetime, timezone

    from pipeline.records import Store
    from pipeline.report.collect import placed_teachers
    from pipeline.report.commands import pipeline_commands

    now = datetime.now(timezone.utc)
    rollout = {"env_id": "highway-v0", "timesteps": 256, "episodes": 2, "seed": 0, "granularity": "coarse"}
    rules = {"teacher": "rules", "teacher_name": "rules", "tasks": ["expert"]}  # every label run records its name
    gemma = {"teacher": "http", "teacher_name": "http:gemma-3-270m", "http": {"model": "gemma-3-270m", "prompts": "base"},
             "for_methods": ["il"]}
    with Store(tmp_path / "labels.duckdb") as store:
        for i, (stage, config) in enumerate((("rollout", rollout), ("label", rules), ("label", gemma))):
            store.record_run(f"{stage}-{i}", stage, config, now, "ok")
        everything = pipeline_commands(store)
        placed = pipeline_commands(store, placed_teachers(_data()["run"]))
        none = pipeline_commands(store, placed_teachers({"protocol": {"name": "p"}}))
    assert len(everything) == 3 and everything[1] == "llmppo label --teacher rules --tasks expert"
    assert placed == ["llmppo label --teacher http --model gemma-3-270m --prompts base --for il"]
    assert none == []


def test_an_experiment_with_dagger_series_of_its_own_lists_only_their_rounds():
    from pipeline.report.collect import own_rounds
    from pipeline.report.tables import coverage_lines

    rounds = [{"series": s, "round": 0} for s in ("default", "quality-dagger-dagger-s100", "quality-dagger-s101",
                                                    "quality-dagger-s102-agreement0p2", "above-teacher-dagger-s100",
                                                    "quality-dagger-s1-dagger-s100")]
    dagger, il, protocol = [{"method": "dagger"}], [{"method": "il"}], {"protocol": {"name": "q"}}
    assert ([r["series"] for r in own_rounds(rounds, "quality", dagger, protocol)]
            == ["quality-dagger-s101", "quality-dagger-s102-agreement0p2"])
    assert [r["series"] for r in own_rounds(rounds, "quality-dagger", dagger, protocol)] == ["quality-dagger-dagger-s100"]
    assert own_rounds(rounds, "quality", il, protocol) == []  # series left by dagger cells it no longer has
    assert own_rounds(rounds, "quality", [], protocol | {"methods": ["baseline", "dagger"]})  # declared, not finished
    assert own_rounds(rounds, "main", il, {}) == rounds  # a grid without series: the home's `llmppo rounds`

    def text(cells, run):
        return " ".join(coverage_lines({"experiment": "quality", "cells": cells, "run": run, "rounds": [],
                                        "coverage": []}))

    assert "rounds are not in this home: results files carry no rounds" in text(dagger, protocol)  # a fresh clone
    assert "no cell of this protocol trains on rounds of its own" in text(il, protocol)
    assert "No labelling rounds in this home" in text(il, {})


def test_a_derived_teacher_placed_on_a_curve_keeps_its_label_command(tmp_path):
    from datetime import datetime, timezone

    from pipeline.records import Store
    from pipeline.report.commands import pipeline_commands

    shuffled = {"teacher": "shuffled", "teacher_name": "shuffled:rules", "source": "rules", "tasks": ["expert"]}
    with Store(tmp_path / "labels.duckdb") as store:
        store.record_run("label-0", "label", shuffled, datetime.now(timezone.utc), "ok")
        assert pipeline_commands(store, {"shuffled:rules"}) == ["llmppo label --teacher shuffled --from rules"]
        assert pipeline_commands(store, {"rules"}) == []
