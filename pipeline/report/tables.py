"""The report's Markdown tables below the headline, one function per section, and the cell formats they share."""

from __future__ import annotations

import math

from labels.vocab import ACTION_NAMES, CURVE, PAPER_ENV
from pipeline import methods as registry
from pipeline.report import stats
from pipeline.report.collect import (
    ABLATION,
    backbone_systems,
    derive,
    pending_text,
    plain_of,
    sample_efficiency,
    teacher_cost,
    trains_on_rounds,
)
from pipeline.stages.evaluate import PAPER_TABLE1, TEACHER_PREFIX, policy_label
from pipeline.stages.experiment import is_dagger_series

SHORT_ACTIONS = [a.replace("LANE_", "") for a in ACTION_NAMES]
CEILING = "ref:planner"
"""The reference row that is the ceiling (the 4-step look-ahead planner), when the experiment evaluated it."""


def plus_minus(mean: float | None, std: float | None, digits: int = 1) -> str:
    """``mean ± std``; the mean alone without a std, a dash without a mean."""
    if mean is None:
        return "—"
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def mix_text(r: dict) -> str:
    """A row's action mix in percent, in the order of SHORT_ACTIONS."""
    return " / ".join("—" if math.isnan(x) else f"{100 * x:.0f}" for x in r["action_mix"])


def num_text(x, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def p_text(p: float) -> str:
    """A p-value: three decimals, ``<0.001`` below."""
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def reference_name(r: dict) -> str:
    """A reference row's name: its label, and for a row over several runs (one per training seed's labels) how
    many, and its miss share where its evaluations counted one (``miss_share``)."""
    notes = ["the ceiling"] if r["policy"] == CEILING else []
    runs = r.get("runs") or 1
    if runs > 1:
        notes.append(f"over {runs} seeds' labels" if r["policy"].startswith(TEACHER_PREFIX) else f"over {runs} runs")
    if r.get("miss_share") is not None:
        notes.append(f"miss share {100 * r['miss_share']:.1f}%")
    return f"*{policy_label(r['policy'])}*" + (f" ({'; '.join(notes)})" if notes else "")


def verdict_lines(data: dict) -> list[str]:
    """The Holm-corrected verdicts (pipeline/report/stats.py): each method against its backbone's baseline, which
    uncorrected verdicts do not survive, and the best method against the teacher."""
    data = derive(data)
    holm, lines = data.get("holm") or {}, []
    if holm and pending_text(data):
        return [f"## Verdicts, Holm-corrected: {pending_text(data)}", ""]
    if holm:
        n = len(holm)
        lines += [f"## Verdicts, Holm-corrected across {n} comparison{'s' if n != 1 else ''}", "",
                  "Each method against its backbone's baseline on per-seed mean env return: Welch's t-test, then "
                  f"Holm's step-down correction across the family (family-wise α {stats.ALPHA}).", "",
                  "| method | against | difference of means | p | Holm-adjusted p | verdict |", "|---|---|---|---|---|---|"]
        order = [m["method"] for m in data["methods"] if m["method"] in holm]
        for method in order:
            c = holm[method]
            lines.append(f"| {method} | {c.reference} | {c.difference:+.2f} | "
                         f"{p_text(c.p)} | {p_text(c.adjusted_p)} | {c.verdict} |")
        lost = [f"{m} ({holm[m].uncorrected} at p {p_text(holm[m].p)}, adjusted {p_text(holm[m].adjusted_p)})"
                for m in order if holm[m].lost]
        lost += [f"{m} ({j.verdict} by its IQM interval alone)" for m in order
                 if holm[m].verdict == stats.NO_DIFFERENCE and not holm[m].lost
                 and (j := (data.get("judgements") or {}).get(m)) is not None and j.verdict != "not distinguishable"]
        any_uncorrected = any(c.uncorrected != "no difference" for c in holm.values())
        lines += ["", ("Uncorrected verdicts that do not survive the correction: " + ", ".join(lost) + "." if lost else
                       "Every uncorrected verdict survives the correction." if any_uncorrected else
                       "No comparison is better or worse even before the correction.")]
    teacher = data.get("teacher_comparison")
    if teacher is not None:
        ref = next((r for r in data["references"] if r["policy"] == teacher.reference), {"policy": teacher.reference})
        lines += ["", f"The best method against the teacher (Holm across every guided method against it, {teacher.family} comparisons): {registry.display(teacher.method)} "
                  f"against {reference_name(ref)}" + (" (its one value: a one-sample t-test)"
                                                       if len(ref.get("seed_returns") or [0]) < 2 else "")
                  + f": difference {teacher.difference:+.2f}, p {p_text(teacher.p)}, Holm-adjusted "
                  f"{p_text(teacher.adjusted_p)}: {teacher.verdict}."]
    return lines + [""] if lines else []


def prll_against_ellm(cost: list[dict]) -> list[str]:
    """PRLL's claim against ELLM, measured: how many fewer calls its labels took, per backbone."""
    calls = {r["method"]: r["calls"] for r in cost}
    lines = []
    for algo in registry.ALGOS:
        ellm, prll = calls.get(registry.model_name("ellm", algo)), calls.get(registry.model_name("prll", algo))
        if ellm and prll:
            lines.append(f"PRLL asks {ellm / prll:.1f}x fewer calls than ELLM on {registry.ALGOS[algo].display} "
                         f"({prll} against {ellm}).")
    return ["", *lines] if lines else []


def table1_lines(data: dict) -> list[str]:
    """Table 1: the paper's columns for every method and reference, beside the paper's rows."""
    lines: list[str] = []
    lines += [
        "## Table 1: the paper's columns beside the paper",
        "",
        "| method | env | budget (steps) | teacher | seeds | SS_min | SS_mean | SR % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in sorted(data["methods"], key=lambda m: registry.rank(m["method"])):
        lines.append(
            f"| {registry.display(m['method'])} | {m['env_id']} | {m['timesteps']} | {m['teacher'] or 'none'} | "
            f"{m['seeds']} | {plus_minus(m['ss_min'], m['ss_min_std'])} | {plus_minus(m['ss_mean'], m['ss_mean_std'], 2)} | "
            f"{plus_minus(m['sr'], m['sr_std'])} |")
    for r in data["references"]:
        lines.append(f"| {reference_name(r)} | {data['methods'][0]['env_id']} | — | — | — | {r['ss_min']} | "
                     f"{r['ss_mean']:.2f} | {r['sr']:.1f} |")
    names = {"baseline": "paper: PPO baseline", "rs": "paper: reward shaping", "il": "paper: imitation"}
    for method, (sr, ss_mean, ss_min) in PAPER_TABLE1.items():
        lines.append(f"| {names[method]} | {PAPER_ENV} | paper's | paper's LLM | 1 | {ss_min} | {ss_mean:.2f} | {sr:.0f} |")
    lines.append("")
    return lines


def curve_lines(figures: dict[str, str]) -> list[str]:
    """The learning-curve figures."""
    lines: list[str] = []
    if "curves_return" in figures:
        lines += ["## Learning curves", "",
                  f"Greedy episodes on the curve seeds ({CURVE.base}+i, apart from the rollout's and the "
                  "evaluation's) during training; a point at step t is the policy trained on t steps. The line is the "
                  "mean over training seeds, the dark band its 95% t interval over seeds, the light one their "
                  "range.", ""]
        lines += [f"![learning curves, {role}]({figures[role]})" + "\n"
                  for role in ("curves_return", "curves", "curves_speed", "curves_ss") if role in figures]
    return lines


def efficiency_lines(data: dict) -> list[str]:
    """Steps until a method's mean curve reaches its baseline's final return."""
    lines: list[str] = []
    reach = sample_efficiency(data["mean_curves"])
    if reach:
        lines += ["## Sample efficiency", "",
                  "Environment steps until a method's mean learning curve reaches the final mean env return of "
                  "its backbone's baseline:", "",
                  "| method | baseline | its final return | steps to reach it |", "|---|---|---|---|"]
        for method in sorted(reach, key=registry.rank):
            target, steps = reach[method]
            lines.append(f"| {method} | {plain_of(method)} | {target:.2f} | "
                         f"{steps if steps is not None else 'not reached'} |")
        lines.append("")
    return lines


def sweep_lines(data: dict, figures: dict[str, str]) -> list[str]:
    """Every swept setting's points."""
    lines: list[str] = []
    sweeps = data["sweeps"]
    if sweeps:
        lines += ["## Sweeps", "", f"![sweeps]({figures['sweeps']})", "",
                  "| setting | method | value | env return | SR % | speed m/s | distance m | seeds |",
                  "|---|---|---|---|---|---|---|---|"]
        for setting, by_method in sweeps.items():
            for method, pts in by_method.items():
                for p in pts:
                    lines.append(f"| {setting} | {method} | {p['value']:g} | {plus_minus(p['env_return'], p['env_return_std'], 2)}"
                                 f" | {plus_minus(p['sr'], p['sr_std'])} | {plus_minus(p['mean_speed'], p['mean_speed_std'])}"
                                 f" | {plus_minus(p['distance'], p['distance_std'], 0)} | {p['seeds']} |")
        lines.append("")
    return lines


def ablation_lines(data: dict, figures: dict[str, str]) -> list[str]:
    """PRLL's ablation rows."""
    lines: list[str] = []
    if "ablation" in figures:
        by_method = {m["method"]: m for m in data["methods"]}
        lines += ["## PRLL ablation", "", f"![PRLL ablation]({figures['ablation']})", "",
                  "| variant | env return | SR % | speed m/s |", "|---|---|---|---|"]
        for method, label in ABLATION:
            if method in by_method:
                m = by_method[method]
                lines.append(f"| {label} | {plus_minus(m['env_return'], m['env_return_std'], 2)} | {plus_minus(m['sr'], m['sr_std'])}"
                             f" | {plus_minus(m['mean_speed'], m['mean_speed_std'], 2)} |")
        lines.append("")
    return lines


def systems_lines(data: dict) -> list[str]:
    """PRLL against ELLM and the plain algorithm per backbone."""
    lines: list[str] = []
    systems = backbone_systems(data)
    if systems:
        lines += ["## PRLL's systems per backbone", "",
                  "PRLL against ELLM and the plain algorithm on each backbone (PRLL's own comparison), mean ± std "
                  "over training seeds; all read the same labels. SAC drives with ContinuousAction, its actions "
                  "read as meta-actions through the action captioner (labels/caption/action.py).", "",
                  "| backbone | system | env return | SR % | speed m/s | seeds | env return vs plain |",
                  "|---|---|---|---|---|---|---|"]
        for r in systems:
            m, v = r["row"], r["vs_plain"]
            gap = "—" if v is None else (f"{v['gap']:+.2f}" + ("" if v["beyond"] is None else
                                         (" (beyond the spread)" if v["beyond"] else " (within the spread)")))
            lines.append(f"| {registry.ALGOS[r['algo']].display} | {r['system']} | "
                         f"{plus_minus(m['env_return'], m['env_return_std'], 2)} | {plus_minus(m['sr'], m['sr_std'])} | "
                         f"{plus_minus(m['mean_speed'], m['mean_speed_std'], 2)} | {m['seeds']} | {gap} |")
        lines.append("")
    return lines


def cost_lines(data: dict) -> list[str]:
    """The teacher calls behind each method's labels."""
    lines: list[str] = []
    lines += ["## Teacher cost", "",
              "Calls made once, at labelling, for the tasks each method reads; retraining looks labels up "
              f"(teacher calls recorded by retrain and experiment runs: {data['retrain_calls']}). The rules "
              "teacher is not an LLM and reports no tokens; an http teacher's come from its server.", "",
              "| method | label tasks | teacher calls | ok | tokens |", "|---|---|---|---|---|"]
    cost = teacher_cost(data)
    for r in cost:
        lines.append(f"| {r['method']} | {r['tasks']} | {r['calls']} | {r['ok']} | {r['tokens']} |")
    lines += prll_against_ellm(cost)
    return lines


def grid_lines(data: dict, run: dict) -> list[str]:
    """Every cell of the grid."""
    lines: list[str] = []
    lines += ["", "## Grid", "",
              f"{len(data['cells'])} cells; curve every {run.get('curve', {}).get('every', '?')} steps on "
              f"{run.get('curve', {}).get('episodes', '?')} episodes (seeds {CURVE.base}+i).", "",
              f"| cell | env return | SR % | speed | SS_min | SS_mean | action mix % ({' / '.join(SHORT_ACTIONS)}) | episodes |",
              "|---|---|---|---|---|---|---|---|"]
    for c in data["cells"]:
        lines.append(f"| {c['cell']} | {c['env_return']:.2f} | {c['sr']:.1f} | {c['mean_speed']:.2f} | {c['ss_min']} | "
                     f"{c['ss_mean']:.2f} | {mix_text(c)} | {c['episodes']} |")
    return lines


def rounds_table(rows: list[dict]) -> list[str]:
    """The ``rounds`` table as Markdown (also printed by benchmarks/coverage.py)."""
    out = ["| series | round | granularity | on miss | labelled keys | training hit rate % | nearest % | keys seen "
           "| rollout keys | new keys | teacher calls |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['series']} | {r['round']} | {r['granularity']} | {r['on_miss']} | {r['labelled_keys']} | "
                   f"{num_text(r['hit_rate'])} | {num_text(r['nearest_rate'])} | {r['train_keys_seen']} | {r['rollout_keys']} | "
                   f"{r['new_keys']} | {r['teacher_calls']} |")
    return out


def coverage_lines(data: dict) -> list[str]:
    """Label coverage: how much of each method's training found a label, and what the rounds added."""
    lines = ["", "## Label coverage", "",
             "Share of label lookups in training that found the state's own label (exact) or borrowed the nearest "
             "labelled state's (`--on-miss nearest`), over all training seeds. A miss adds no guidance term; the "
             "PRLL terms exist only at critical steps: their lookups outside the gate are neither hits nor misses and are "
             "left out of the hit rate; *outside the gate* is their share of all lookups, the steps where PRLL's terms "
             "cannot act. It reads *not recorded* for cells recorded before the store counted it (migration 9) whose "
             "model card is not in this home to fill it from (imported cells), or whose card predates the `gated` "
             "count (2026-12-15; those cards counted gated lookups as misses).", "",
             "| method | cells | exact hit rate % | nearest % | lookups | outside the gate % |",
             "|---|---|---|---|---|---|"]
    for r in data.get("coverage") or []:
        if not r["cells_counted"]:
            lines.append(f"| {r['method']} | {r['cells']} | not recorded (cells from an older version) | | | |")
            continue
        gated = (f"{num_text(r['gated_share'])} ({r['cells_gated_counted']} cells)" if r.get("cells_gated_counted")
                 else "not recorded")
        lines.append(f"| {r['method']} | {r['cells_counted']} | {num_text(r['hit_rate'])} | {num_text(r['nearest_rate'])} | "
                     f"{r['hits'] + r['nearest'] + r['misses']} | {gated} |")
    if data.get("rounds"):
        own = all(is_dagger_series(r["series"], data["experiment"]) for r in data["rounds"])
        lines += ["", ("Labelling rounds of this experiment's dagger cells" if own else
                       "Labelling rounds in this home (`llmppo rounds`)") + ": round r trains on the labels of rounds "
                  "0..r-1, then labels the new keys of its training and its rollout.", ""]
        lines += rounds_table(data["rounds"])
    elif not (data.get("run") or {}).get("protocol"):
        lines += ["", "No labelling rounds in this home (`llmppo rounds`, `make rounds`)."]
    elif trains_on_rounds(data["cells"], data.get("run")):
        lines += ["", "Its dagger cells' labelling rounds are not in this home: results files carry no rounds "
                  "(`llmppo experiment --protocol` makes them)."]
    else:
        lines += ["", "No labelling rounds: no cell of this protocol trains on rounds of its own."]
    return lines
