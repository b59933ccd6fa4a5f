"""The report's corrected verdicts (Welch + Holm), list-valued reference rows, curve bands and the protocol line.

Fast: hand-made data in the shapes ``collect`` returns, and one small store; no training."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats as scipy_stats

from pipeline.records import Store
from pipeline.report import markdown, stats, tables
from pipeline.report.collect import aggregate_references, band_half_width, derive, mean_curves, reference_rows
from pipeline.report.summary import compact_headline, headline

BASE = [20.0, 21.0, 22.0, 21.5]
SEEDS = {"baseline": BASE, "il": [25.0, 25.5, 26.0, 25.2], "rs": [21.5, 23.0, 22.5, 23.6],
         "bc": [20.5, 21.0, 22.5, 21.0]}
"""il: better whatever the correction; rs: better at raw p 0.048, not after Holm across three; bc: no difference."""


def test_holm_adjusts_known_p_values_by_hand():
    # sorted 0.01, 0.03, 0.04: times 3, 2, 1 -> 0.03, 0.06, 0.04, made non-decreasing -> 0.03, 0.06, 0.06
    assert stats.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    # capped at 1, and in the order given
    assert stats.holm([0.5, 0.2, 0.001, 0.9]) == pytest.approx([1.0, 0.6, 0.004, 1.0])
    assert stats.holm([0.02]) == [0.02] and stats.holm([]) == []


def test_welch_is_scipys_unequal_variance_test_and_not_students():
    x, y = [1.0, 2.0, 3.0], [2.0, 6.0, 9.0, 13.0]
    p = stats.welch_p(x, y)
    assert p == pytest.approx(scipy_stats.ttest_ind(x, y, equal_var=False).pvalue, rel=1e-12)
    # by hand: Welch's t and the Welch-Satterthwaite degrees of freedom
    vx, vy = np.var(x, ddof=1) / 3, np.var(y, ddof=1) / 4
    t = (np.mean(x) - np.mean(y)) / math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx ** 2 / 2 + vy ** 2 / 3)
    assert p == pytest.approx(2 * scipy_stats.t.sf(abs(t), df), rel=1e-9)
    assert p != pytest.approx(scipy_stats.ttest_ind(x, y).pvalue, rel=1e-3)  # Student's pools the variances
    # one reference value: the one-sample test; constant samples: p 0 when the means differ, 1 when not
    assert stats.welch_p(x, 0.5) == pytest.approx(scipy_stats.ttest_1samp(x, 0.5).pvalue)
    assert stats.welch_p([2.0] * 3, [1.0] * 3) == 0.0 and stats.welch_p([1.0] * 3, [1.0] * 3) == 1.0


def test_a_family_of_three_corrects_each_verdict():
    family = stats.holm_comparisons({m: ("baseline", SEEDS[m], BASE) for m in ("il", "rs", "bc")})
    raw = {m: scipy_stats.ttest_ind(SEEDS[m], BASE, equal_var=False).pvalue for m in family}
    assert {m: c.p for m, c in family.items()} == pytest.approx(raw)
    assert [family[m].adjusted_p for m in ("il", "rs", "bc")] == pytest.approx(stats.holm([raw["il"], raw["rs"], raw["bc"]]))
    assert family["il"].difference == pytest.approx(np.mean(SEEDS["il"]) - np.mean(BASE)) and family["il"].family == 3
    assert (family["il"].verdict, family["rs"].verdict, family["bc"].verdict) == (
        "better", "no difference at the corrected level", "no difference at the corrected level")
    assert family["rs"].uncorrected == "better" and family["rs"].lost and not family["bc"].lost
    # one seed cannot be tested: left out of the family
    assert set(stats.holm_comparisons({"il": ("baseline", [1.0], BASE), "rs": ("baseline", SEEDS["rs"], BASE)})) == {"rs"}


def test_the_best_method_against_the_teacher_is_corrected_across_every_candidate():
    """Picking the best mean and then testing it alone would inflate the error rate: the family is every method."""
    teacher = [26.0, 27.0, 26.5]
    c = stats.best_against(SEEDS, "teacher:rules@labels", teacher)
    assert (c.method, c.reference, c.family) == ("il", "teacher:rules@labels", len(SEEDS))
    raw = {m: scipy_stats.ttest_ind(v, teacher, equal_var=False).pvalue for m, v in SEEDS.items()}
    assert c.p == pytest.approx(raw["il"])
    assert c.adjusted_p == pytest.approx(stats.holm(list(raw.values()))[list(raw).index("il")])
    assert c.difference == pytest.approx(np.mean(SEEDS["il"]) - 26.5) and c.verdict == "worse"
    one = stats.best_against({"il": SEEDS["il"]}, "teacher:rules", 26.0)
    assert one.p == pytest.approx(scipy_stats.ttest_1samp(SEEDS["il"], 26.0).pvalue) and one.family == 1


def _run(run_id: str, policy: str, ret: float, miss: float | None = None, sr: float = 100.0) -> dict:
    row = {"run_id": run_id, "policy": policy, "episodes": 4, "ss_min": 10, "ss_mean": 30.0, "sr": sr,
           "mean_speed": 20.0, "env_return": ret, "distance": 500.0,
           **{c: 10 for c in ("n_lane_left", "n_idle", "n_lane_right", "n_faster", "n_slower")}}
    return row if miss is None else row | {"miss_share": miss}


def test_a_list_valued_reference_is_the_mean_over_its_seeds_runs():
    refs = {"teacher:rules": "r0", "teacher:rules@labels": ["l0", "l1", "l2"], "ref:always-slower": "s0"}
    rows = [_run("r0", "teacher:rules", 28.0), _run("s0", "ref:always-slower", 15.0),
            _run("l0", "teacher:rules@labels", 24.0, 0.02, sr=100.0), _run("l1", "teacher:rules@labels", 26.0, 0.04, sr=50.0),
            _run("l2", "teacher:rules@labels", 25.0, None, sr=75.0)]
    out = {r["policy"]: r for r in aggregate_references(refs, rows)}
    assert [r["policy"] for r in aggregate_references(refs, rows)] == ["teacher:rules", "teacher:rules@labels",
                                                                       "ref:always-slower"]
    labels = out["teacher:rules@labels"]
    assert labels["env_return"] == pytest.approx(25.0) and labels["sr"] == pytest.approx(75.0)
    assert labels["runs"] == 3 and labels["seed_returns"] == [24.0, 26.0, 25.0] and labels["episodes"] == 12
    assert labels["miss_share"] == pytest.approx(0.03)  # the mean of the runs that counted one
    assert out["teacher:rules"]["runs"] == 1 and out["teacher:rules"]["miss_share"] is None
    name = tables.reference_name(labels)
    assert name == "*rules teacher via its labels* (over 3 seeds' labels; miss share 3.0%)"
    assert tables.reference_name(out["ref:always-slower"]) == "*reference: always SLOWER*"
    assert tables.reference_name({"policy": "ref:planner"}).endswith("* (the ceiling)")
    # a reference whose runs are missing from the store gives no row
    assert aggregate_references({"ref:planner": ["x0", "x1"]}, rows) == []


def test_reference_rows_read_a_store_with_one_run_per_seed(tmp_path):
    path = tmp_path / "labels.duckdb"

    def episode(run_id, policy, i, ret, misses):
        return {"run_id": run_id, "policy": policy, "episode": i, "seed": 50_000 + i, "survival_steps": 40,
                "crashed": False, "mean_speed": 20.0, "total_reward": ret, "env_id": "highway-fast-v0",
                "max_steps": 40, "distance": 500.0, "label_misses": misses}

    with Store(path) as store:
        store.add_evaluations([episode(f"l{s}", "teacher:rules@labels", i, 20.0 + s + i, 2 * s) for s in range(3)
                               for i in range(2)] + [episode("r0", "teacher:rules", i, 30.0, None) for i in range(2)])
    with Store(path, read_only=True) as store:
        rows = {r["policy"]: r for r in reference_rows(store, {"teacher:rules": "r0",
                                                                "teacher:rules@labels": ["l0", "l1", "l2"]})}
    labels = rows["teacher:rules@labels"]
    assert labels["seed_returns"] == pytest.approx([20.5, 21.5, 22.5]) and labels["env_return"] == pytest.approx(21.5)
    assert labels["runs"] == 3 and len(labels["action_mix"]) == 5
    assert labels["miss_share"] == pytest.approx(np.mean([0 / 40, 2 / 40, 4 / 40]))
    assert rows["teacher:rules"]["miss_share"] is None and rows["teacher:rules"]["env_return"] == 30.0


def test_the_band_is_the_t_interval_over_three_seeds():
    curves = [{"method": "il", "seed": s, "timesteps": t, "sr": 50.0, "ss_mean": 20.0, "mean_speed": 22.0,
               "mean_return": r, "episodes": 2}
              for s, pts in enumerate(([1.0, 10.0], [2.0, 10.0], [3.0, 10.0])) for t, r in zip((0, 100), pts)]
    c = mean_curves(curves)["il"]
    assert c["mean_return"] == pytest.approx([2.0, 10.0]) and c["seeds"] == 3
    # sample std 1 over 3 seeds: t(0.975, 2) * 1 / sqrt(3), t(0.975, 2) = 4.302652729911275
    assert c["mean_return_band"] == pytest.approx([4.302652729911275 / math.sqrt(3), 0.0])
    assert c["sr_band"] == [0.0, 0.0]
    assert math.isnan(band_half_width([5.0]))


def test_the_curve_figures_draw_the_band(tmp_path):
    from pipeline.report.figures import write_figures

    curves = [{"method": m, "seed": s, "timesteps": t, "sr": 50.0 + s, "ss_mean": 20.0, "mean_speed": 22.0,
               "mean_return": r + s, "episodes": 2} for m in ("baseline", "il") for s in range(3)
              for t, r in zip((0, 100, 200), (1.0, 5.0, 9.0))]
    data = _data(derived=False) | {"curves": curves, "mean_curves": mean_curves(curves), "references": []}
    data["methods"] = [m for m in data["methods"] if m["method"] in ("il", "baseline")]
    data["cells"] = [c for c in data["cells"] if c["method"] in ("il", "baseline")]
    figures = write_figures(data, tmp_path)
    assert {"curves_return", "curves", "curves_speed", "curves_ss"} <= set(figures)
    assert (tmp_path / figures["curves_return"]).read_bytes()[:4] == b"\x89PNG"


def _method(method: str, scores: list[float]) -> dict:
    row = {"method": method, "env_id": "highway-fast-v0", "timesteps": 100, "teacher": "rules", "seeds": len(scores),
           "episodes": 4, "env_return": float(np.mean(scores)), "sr": 90.0, "mean_speed": 22.0, "distance": 600.0,
           "ss_min": 3.0, "ss_mean": 20.0, "action_mix": [0.2] * 5}
    return row | {k + "_std": 1.0 for k in ("env_return", "sr", "mean_speed", "distance", "ss_min", "ss_mean")}


def _reference(policy: str, ret: float, **extra) -> dict:
    return {"policy": policy, "env_return": ret, "sr": 100.0, "mean_speed": 20.0, "distance": 500.0, "ss_min": 30,
            "ss_mean": 30.0, "action_mix": [0.0, 0.0, 0.0, 0.0, 1.0]} | extra


def _data(protocol: dict | None = None, derived: bool = True) -> dict:
    """Report data of four methods and three reference rows; ``derived``: with its statistics computed once
    (the bootstrap takes seconds), as ``collect`` returns it."""
    methods = sorted((_method(m, v) for m, v in SEEDS.items()), key=lambda m: -m["env_return"])
    cells = [{"cell": f"{m}-s{i}", "method": m, "seed": i, "setting": None, "env_return": r, "sr": 90.0,
              "mean_speed": 22.0, "ss_min": 3, "ss_mean": 20.0, "action_mix": [0.2] * 5, "episodes": 4,
              "config": {"training": {}}} for m, v in SEEDS.items() for i, r in enumerate(v)]
    run = {"eval_seeds": "test", **({"protocol": protocol} if protocol else {})}
    data = {"experiment": "transfer", "methods": methods, "cells": cells, "run": run, "llm": [], "pipeline": [],
            "curves": [], "mean_curves": {}, "sweeps": {}, "teacher_calls": [], "retrain_calls": 0,
            "references": [_reference("teacher:rules", 28.0),
                           _reference("teacher:rules@labels", 26.5, runs=3, seed_returns=[26.0, 27.0, 26.5],
                                      miss_share=0.032),
                           _reference("ref:always-slower", 15.0)]}
    return derive(data) if derived else data


def test_the_headline_uses_the_corrected_verdicts_and_the_table_lists_them():
    data = _data()
    text = "\n".join(headline(data))
    rows = {line.split(" | ")[0]: line for line in headline(data) if line.startswith("| ")}
    assert "| **better (survives Holm)** on env return (Welch p <0.001, Holm-adjusted 0.002;" in rows["| PPO + imitation (il)"]
    assert ("no difference at the corrected level on env return (Welch p 0.048, Holm-adjusted 0.096;"
            in rows["| PPO + reward shaping (rs)"]) and "better before the correction" in rows["| PPO + reward shaping (rs)"]
    assert "after Holm's correction across 3 comparisons (family-wise α 0.05), with SR at least the baseline's: il." in text
    # the normalised score's 1 is the rules teacher via its labels, and the row says over how many seeds' labels
    assert "1 = the rules teacher via its labels, on the same seeds" in text
    row = rows["| *rules teacher via its labels* (over 3 seeds' labels; miss share 3.2%)"]
    assert row.endswith("| — | 26.50 | | 1.00 | 100.0 | 20.00 | 500 | 30 | 30.00 | 0 / 0 / 0 / 0 / 100 | | |")
    lines = tables.verdict_lines(data)
    assert lines[0] == "## Verdicts, Holm-corrected across 3 comparisons"
    il_p = scipy_stats.ttest_ind(SEEDS["il"], BASE, equal_var=False).pvalue
    assert f"| il | baseline | +4.30 | <0.001 | {3 * il_p:.3f} | better |" in lines
    rs = f"{np.mean(SEEDS['rs']) - np.mean(BASE):+.2f}"
    assert f"| rs | baseline | {rs} | 0.048 | 0.096 | no difference at the corrected level |" in lines
    assert "Uncorrected verdicts that do not survive the correction: rs (better at p 0.048, adjusted 0.096)." in lines
    teacher = next(line for line in lines if line.startswith("The best method against the teacher"))
    assert "PPO + imitation (il) against *rules teacher via its labels* (over 3 seeds' labels; miss share 3.2%)" in teacher
    assert teacher.endswith(": worse.") or teacher.endswith(": no difference at the corrected level.")
    compact = compact_headline(data)
    assert any(line.startswith("| PPO + imitation (il) |") and line.endswith("| **better (survives Holm)** |")
               for line in compact)
    assert "Holm-corrected across 3 comparisons" in compact[-3] and "1 = the rules teacher via its labels" in compact[-3]
    # a student above its teacher only beyond its 95% interval over seeds: il's low end 24.72 is below both rows
    low = np.mean(SEEDS["il"]) - band_half_width(SEEDS["il"])
    assert compact[-1] == (f"Not above the teacher: PPO + imitation (il) from the cache scores 25.43 (its 95% interval over 4 "
                           f"seeds from {low:.2f}); not beyond it above the rules teacher via its labels (26.50; miss share "
                           f"3.2%) and the rules teacher on every state (28.00). Against the rules teacher via its labels, "
                           f"Holm-adjusted p {tables.p_text(data['teacher_comparison'].adjusted_p)}: "
                           f"{data['teacher_comparison'].verdict}.")
    # without a via-labels row the comparison is against the rules on every state, named once
    alone = _data(derived=False)
    alone["references"] = [r for r in alone["references"] if r["policy"] != "teacher:rules@labels"]
    text = compact_headline(derive(alone))[-1]
    assert text.count("the rules teacher on every state") == 2 and "via its labels" not in text
    data["references"][1]["env_return"] = 24.0
    data["teacher_comparison"] = replace(data["teacher_comparison"], adjusted_p=0.01)
    above = compact_headline(data)[-1]
    assert above.startswith("**Above the teacher**: PPO + imitation (il)") and \
        "above the rules teacher via its labels (24.00; miss share 3.2%) beyond that interval; not beyond it above " \
        "the rules teacher on every state (28.00)" in above


def test_one_comparison_keeps_the_interval_verdict_and_the_rules_anchor_note():
    data = _data(derived=False)
    data["methods"] = [m for m in data["methods"] if m["method"] in ("il", "baseline")]
    data["cells"] = [c for c in data["cells"] if c["method"] in ("il", "baseline")]
    data["references"] = [r for r in data["references"] if r["policy"] != "teacher:rules@labels"]
    rows = {line.split(" | ")[0]: line for line in headline(data) if line.startswith("| ")}
    assert "| **better** on env return (IQM difference 4.10 [" in rows["| PPO + imitation (il)"]
    assert "1 = the rules teacher on every state, on the same seeds" in "\n".join(headline(data))
    assert tables.verdict_lines(data)[0] == "## Verdicts, Holm-corrected across 1 comparison"


def test_the_protocol_is_named_in_the_report_and_the_readme_section(tmp_path):
    protocol = {"name": "transfer", "file": "protocols/transfer.toml", "sha256": "ab" * 32}
    data = _data(protocol)
    report = {"data": data, "figures": {"sr_speed": "sr_vs_speed.png"}, "commands": ["llmppo experiment --protocol x"],
              "path": tmp_path / "reports" / "report.md"}
    expected = ("Protocol `transfer`: `protocols/transfer.toml` (sha256 `abababababab`), declared before the run; every "
                "row below is evaluated on the held-out test episodes (seeds 50000+i, labels/vocab.py `TEST`")
    md = markdown.render(data, report["figures"], None)
    assert md.splitlines()[2].startswith(expected)
    for full in (None, "docs/results.md"):
        section = markdown.readme_section([report], "llmppo report --readme README.md", tmp_path, full_results=full)
        assert expected in section
    assert "\n### Verdicts, Holm-corrected across 3 comparisons" in markdown.readme_section(
        [report], "llmppo report --readme docs/results.md", tmp_path)
    plain = report | {"data": data | {"run": {"eval_seeds": "test"}}}
    assert "Protocol" not in markdown.readme_section([plain], "x", tmp_path, full_results="d.md")


def test_a_second_protocol_is_one_line_on_every_attempt_in_the_readme_and_a_table_in_full(tmp_path):
    protocol = {"name": "transfer", "file": "protocols/transfer.toml", "sha256": "ab" * 32}
    first, second = _data(protocol), _data(protocol | {"name": "long"})
    second = second | {"experiment": "long", "run": second["run"] | {"timesteps": 200000}}
    reports = [{"data": d, "figures": {"sr_speed": "sr_vs_speed.png"}, "commands": [],
                "path": tmp_path / "reports" / name / "report.md"} for d, name in ((first, ""), (second, "long"))]
    compact = markdown.readme_section(reports, "x", tmp_path, full_results="docs/results.md")
    assert "### Experiment `transfer`" in compact and "### Experiment `long`" not in compact
    assert ("**Above the teacher, every attempt:** 0 of 6 finished attempts are above the teacher via labels beyond "
            "their interval, 0 of them also above the rules teacher on every state" in compact and "(docs/results.md#above-the-teacher-every-attempt)" in compact)
    full = markdown.readme_section(reports, "x", tmp_path)
    assert "### Experiment `long`" in full and "\n### Above the teacher: every attempt\n" in full
    assert "| `long` | PPO + imitation (il) | 200k steps | 4 |" in full
    # an experiment that is no attempt keeps its compact section
    plain = reports[1] | {"data": second | {"run": {"eval_seeds": "test"}}}
    assert "### Experiment `long`" in markdown.readme_section([reports[0], plain], "x", tmp_path, full_results="d.md")
