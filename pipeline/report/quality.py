"""The teacher-quality curve: each guided method's env return against its teacher's measured agreement.

An experiment with an agreement sweep (pipeline/stages/experiment.py ``AGREEMENT``; the ``quality``
protocol) trains every guided method on the teacher (A = 1) and on noisy copies of it (A < 1). Per
method and teacher: the mean env return over training seeds with its 95% t interval, the normalised
score, and the teacher itself via each seed's labels on the same test episodes. The x axis is the
*measured* agreement the run row records (``teacher_quality``; the declared A where none is recorded);
a placed teacher (an LLM's committed labels) is a vertical mark at its measured agreement.
"""

from __future__ import annotations

import math

from labels.teachers import degraded
from pipeline import methods as registry
from pipeline.report import stats
from pipeline.report.collect import band_half_width, pending_text
from pipeline.report.tables import p_text
from pipeline.stages.evaluate import RULES_VIA_LABELS, TEACHER_PREFIX, normalised_score
from pipeline.stages.experiment import AGREEMENT, swept_teacher, swept_value


def swept(data: dict) -> bool:
    """Whether the experiment has an agreement sweep (its run row declares one, or a cell is one's point)."""
    run = data.get("run") or {}
    return AGREEMENT in (run.get("sweeps") or {}) or any(c["setting"] == AGREEMENT for c in data["cells"])


def teachers(data: dict) -> list[dict]:
    """The curve's teachers, best first: name, declared and measured agreement (None where the run recorded none:
    a sweep outside a protocol), keys measured on, placed or not. Empty without an agreement sweep."""
    if not swept(data):
        return []
    run = data.get("run") or {}
    teacher = run.get("teacher", "rules")
    recorded = run.get("teacher_quality") or {}
    values = sorted({1.0, *(run.get("sweeps") or {}).get(AGREEMENT, [])}, reverse=True)
    out = []
    for a in values:
        name = teacher if a == 1.0 else swept_teacher(teacher, a)
        q = recorded.get(name) or {}
        out.append({"teacher": name, "declared": a, "measured": q.get("measured", 1.0 if a == 1.0 else None),
                    "keys": q.get("keys"), "placed": False})
    for name, q in recorded.items():
        if q.get("placed"):
            out.append({"teacher": name, "declared": None, "measured": q["measured"], "keys": q["keys"], "placed": True})
    return out


def points(data: dict) -> dict[str, list[dict]]:
    """method -> one point per trained teacher (best first): agreement, seeds, mean, 95% half-width, norm, SR."""
    by_teacher = {t["declared"]: t for t in teachers(data) if not t["placed"]}
    out: dict[str, list[dict]] = {}
    cells = [c for c in data["cells"] if c["setting"] in (None, AGREEMENT) and c["config"]["training"].get("teacher")]
    for method in sorted({c["method"] for c in cells}, key=registry.rank):
        rows = []
        for a, t in by_teacher.items():
            mine = [c for c in cells if c["method"] == method and swept_value(AGREEMENT, c["config"]["training"]) == a]
            if not mine:
                continue
            returns = [c["env_return"] for c in mine]
            mean = sum(returns) / len(returns)
            rows.append({"teacher": t["teacher"], "declared": a, "measured": t["measured"],
                         "x": a if t["measured"] is None else t["measured"], "seeds": len(mine), "returns": returns,
                         "env_return": mean, "half_width": band_half_width(returns),
                         "norm": normalised_score(mean, *data["anchors"]),
                         "sr": sum(c["sr"] for c in mine) / len(mine)})
        if rows:
            out[method] = rows
    return out


def teacher_rows(data: dict) -> dict[str, dict]:
    """Teacher name -> its reference row via each seed's own labels (the rules: ``RULES_VIA_LABELS``)."""
    by_policy = {r["policy"]: r for r in data["references"]}
    out = {}
    for t in teachers(data):
        policy = RULES_VIA_LABELS if t["declared"] == 1.0 else TEACHER_PREFIX + t["teacher"]
        if policy in by_policy:
            out[t["teacher"]] = by_policy[policy]
    return out


def baseline_scores(data: dict) -> list[float]:
    """The baseline's per-seed env returns (its default cells)."""
    return [c["env_return"] for c in data["cells"]
            if c["method"] == registry.model_name(registry.BASELINE, registry.DEFAULT_ALGO) and c["setting"] is None]


def baseline_return(data: dict) -> tuple[float, float] | None:
    """The baseline's mean env return over seeds and its 95% half-width."""
    scores = baseline_scores(data)
    return (sum(scores) / len(scores), band_half_width(scores)) if scores else None


def verdicts(data: dict) -> dict[tuple[str, float], stats.Comparison]:
    """(method, declared agreement) -> Welch against the baseline's seeds, Holm-corrected across every point of the
    curve (the protocol's test, over the curve's whole family)."""
    base = baseline_scores(data)
    pairs = {(m, r["declared"]): (r["returns"], base) for m, rows in points(data).items() for r in rows
             if r["seeds"] >= 2}  # one seed has no spread to test
    if len(base) < 2 or not pairs:
        return {}
    keys = list(pairs)
    ps = [stats.welch_p(*pairs[k]) for k in keys]
    adjusted = stats.holm(ps)
    return {k: stats.Comparison(k[0], "baseline", sum(pairs[k][0]) / len(pairs[k][0]) - sum(base) / len(base), p, q,
                                len(keys)) for k, p, q in zip(keys, ps, adjusted)}


def _run_of(rows: list[dict], judged: dict[float, stats.Comparison], verdict: str, downward: bool) -> float | None:
    """The last agreement of the unbroken run of ``verdict`` points, walking down from the highest agreement
    (``downward``) or up from the lowest; None where the first point already has another verdict."""
    last = None
    for r in sorted(rows, key=lambda r: -r["x"] if downward else r["x"]):
        c = judged.get(r["declared"])
        if c is None or c.verdict != verdict:
            break
        last = r["x"]
    return last


def helps_down_to(rows: list[dict], judged: dict[float, stats.Comparison]) -> float | None:
    """The lowest agreement down to which the method is better than the baseline (Holm-corrected) at every
    agreement from the teacher's own down; None where it is not better even with the teacher itself."""
    return _run_of(rows, judged, stats.BETTER, downward=True)


def worse_up_to(rows: list[dict], judged: dict[float, stats.Comparison]) -> float | None:
    """The highest agreement up to which the method is worse than the baseline (Holm-corrected) at every agreement
    from the lowest up; None where it is not worse even at the lowest."""
    return _run_of(rows, judged, stats.WORSE, downward=False)


def pending(data: dict) -> str | None:
    """Why the curve has no answer yet: the protocol's seeds are not all done, or a point has fewer than 2 seeds."""
    waiting = pending_text(data)
    if waiting:
        return waiting
    curve = points(data)
    few = min((r["seeds"] for rows in curve.values() for r in rows), default=0)
    return None if few >= 2 and len(baseline_scores(data)) >= 2 else f"pending (a point has {few} seed{'s' * (few != 1)})"


def findings(data: dict) -> dict:
    """One finished curve's verdicts per method: the agreement it helps down to and is worse up to (None: at
    none), its point at the curve's lowest agreement every method has, and the Holm family's size."""
    curve = points(data)
    judged = verdicts(data)
    per_method = {m: {a: c for (mm, a), c in judged.items() if mm == m} for m in curve}
    low = min(set.intersection(*({r["declared"] for r in rows} for rows in curve.values())))
    return {"family": len(judged),
            "helped": {m: helps_down_to(rows, per_method[m]) for m, rows in curve.items()},
            "worse": {m: worse_up_to(rows, per_method[m]) for m, rows in curve.items()},
            "at_low": {m: next(r for r in rows if r["declared"] == low) for m, rows in curve.items()},
            "placed": [t for t in teachers(data) if t["placed"]]}


def _verdict_clauses(helped: dict, worse: dict, placed: list[tuple[dict, list[str]]], correction: str) -> str:
    """"Better ... down to ...; worse ... up to ...; <placed teacher>'s labels lie in that range for ...": ``helped``
    and ``worse`` by method label; ``placed``: each placed teacher with the labels of the methods on its curve."""
    if any(v is not None for v in helped.values()):
        first = (f"Better than the baseline ({correction}) at every agreement from the teacher's own down to: "
                 + "; ".join(f"{m} down to agreement {v:.2f}" for m, v in helped.items() if v is not None))
        none = [m for m, v in helped.items() if v is None]
        first += f" ({', '.join(none)}: not even with the teacher itself)" if none else ""
    else:
        first = f"No method is better than the baseline ({correction}), not even with the teacher itself"
    if any(v is not None for v in worse.values()):
        first += "; worse than the baseline at every agreement up to: " + "; ".join(
            f"{m} {v:.2f}" for m, v in worse.items() if v is not None)
        spared = [m for m, v in worse.items() if v is None]
        first += f" ({', '.join(spared)}: worse at none)" if spared else ""
        for t, on_its_curve in placed:
            hurt = [m for m in on_its_curve if worse[m] is not None and t["measured"] <= worse[m]]
            if hurt:
                first += f"; {t['teacher']}'s labels (measured agreement {t['measured']:.2f}) lie in that range for {', '.join(hurt)}"
    return first


def _point_text(r: dict) -> str:
    return f"{r['env_return']:.2f} ± {r['half_width']:.2f}, SR {r['sr']:.0f}%"


def _agreement_text(r: dict) -> str:
    return f"{r['x']:.2f}" + ("" if r["measured"] is not None else " declared")


def answer(data: dict) -> str | None:
    """The curve's answer in one sentence, from the numbers; None without an agreement sweep."""
    if not points(data):
        return None
    if pending(data):
        return f"The teacher-quality curve is {pending(data)}: no answer before every declared seed is in."
    f = findings(data)
    first = _verdict_clauses(f["helped"], f["worse"], [(t, list(f["worse"])) for t in f["placed"]],
                             f"Welch, Holm-corrected across the curve's {f['family']} points")
    at_low = f["at_low"]
    top = max(at_low, key=lambda m: at_low[m]["env_return"])
    r = at_low[top]
    return (f"{first}; at the lowest agreement every method has ({_agreement_text(r)}) {top} has the highest mean "
            f"({_point_text(r)}).")


def combined_answer(datas: list[dict]) -> str | None:
    """One answer over several declared curves (a protocol each, so each its own baseline seeds and Holm family,
    as declared): the verdicts of every method, and every method's mean at its curve's lowest agreement, best
    first, which says who tolerates a bad teacher best. A placed teacher is read against its own curve's methods
    only; a method on several curves is named with its curve's; a curve still pending is named and left out."""
    curves = [d for d in datas if points(d)]
    if len(curves) <= 1:
        return answer(curves[0]) if curves else None
    waiting = [f"`{d['experiment']}` is {pending(d)}" for d in curves if pending(d)]
    found = {d["experiment"]: findings(d) for d in curves if not pending(d)}
    if not found:
        return f"The teacher-quality curves are not finished: {'; '.join(waiting)}; no answer before every declared seed is in."
    on_curves = [m for f in found.values() for m in f["helped"]]

    def label(e: str, m: str) -> str:
        return f"{m} (`{e}`)" if on_curves.count(m) > 1 else m

    helped = {label(e, m): v for e, f in found.items() for m, v in f["helped"].items()}
    worse = {label(e, m): v for e, f in found.items() for m, v in f["worse"].items()}
    placed = [(t, [label(e, m) for m in f["worse"]]) for e, f in found.items() for t in f["placed"]]
    held = "; ".join(f"`{e}`: {', '.join(f['helped'])} over {f['family']} points" for e, f in found.items())
    first = _verdict_clauses(helped, worse, placed,
                             f"Welch against each curve's own baseline, Holm-corrected within each curve: {held}")
    at_low = sorted(((label(e, m), r) for e, f in found.items() for m, r in f["at_low"].items()),
                    key=lambda mr: -mr[1]["env_return"])
    lows = "; ".join(f"{m} {_point_text(r)} (agreement {_agreement_text(r)})" for m, r in at_low)
    later = f" Not in this answer yet: {'; '.join(waiting)}." if waiting else ""
    return f"{first}. At each curve's lowest agreement, best first: {lows}.{later}"


def lines(data: dict, figures: dict[str, str]) -> list[str]:
    """The report's section: the answer, the figure, one row per method and teacher, the teachers' rows."""
    curve = points(data)
    if not curve:
        return []
    base = baseline_return(data)
    waiting = pending(data)
    judged = {} if waiting else verdicts(data)  # no verdict read before every seed is in
    protocol = (data.get("run") or {}).get("protocol")
    out = ["## How good must the teacher be?", "", answer(data) or "", ""]
    if "quality" in figures:
        out += [f"![env return against teacher agreement]({figures['quality']})", ""]
    out += ["Agreement: the share of the training seeds' own states where the teacher's action is the teacher's "
            f"own ({(data.get('run') or {}).get('teacher', 'rules')}), measured (declared in brackets; a dash where "
            "the run measured none). "
            + ("Each training seed trains on a noisy teacher of its own draw (hash seed = the training seed), so "
               "the band over training seeds covers the teacher's draw too. "
               if (data.get("run") or {}).get("teacher_draws") == degraded.PER_SEED else
               "Each noisy teacher is one draw (the hash seed 0), shared by every training seed: the band is over "
               "training seeds, each with its own rollout and labels, not over draws of the teacher. ")
            + "Return: mean over training seeds ± the 95% t half-width, on "
            + ("the protocol's held-out test episodes" if protocol else "the experiment's evaluation episodes")
            + ". Verdict: Welch against the baseline's seeds, Holm-corrected across the curve's points."
            + (f" Baseline PPO: {base[0]:.2f} ± {base[1]:.2f}." if base else ""), "",
            "| method | teacher | agreement | seeds | env return | norm | SR % | vs baseline (Holm-adjusted p) |",
            "|---|---|---|---|---|---|---|---|"]
    for method, rows in curve.items():
        for r in rows:
            norm = "—" if r["norm"] is None else f"{r['norm']:.2f}"
            measured = "—" if r["measured"] is None else f"{r['measured']:.2f}"
            c = judged.get((method, r["declared"]))
            verdict = waiting or ("—" if c is None else f"{c.verdict} ({p_text(c.adjusted_p)})")
            spread = "" if math.isnan(r["half_width"]) else f" ± {r['half_width']:.2f}"
            out.append(f"| {method} | {r['teacher']} | {measured} ({r['declared']:g}) | {r['seeds']} | "
                       f"{r['env_return']:.2f}{spread} | {norm} | {r['sr']:.1f} | {verdict} |")
    out += ["", "| teacher | agreement | keys measured | via each seed's labels: env return | SR % |", "|---|---|---|---|---|"]
    via = teacher_rows(data)
    for t in teachers(data):
        r = via.get(t["teacher"])
        drove = f"{r['env_return']:.2f} | {r['sr']:.1f}" if r else ("not trained on (placed by its agreement only) | —"
                                                                    if t["placed"] else "— | —")
        measured = "—" if t["measured"] is None else f"{t['measured']:.2f}"
        out.append(f"| {t['teacher']} | {measured} | {t['keys'] or '—'} | {drove} |")
    return out + [""]


def figure(plt, data: dict):
    """Env return against measured agreement: a line and 95% band per method, the teacher via its labels dashed,
    the baseline and always-SLOWER as horizontal lines, placed teachers as vertical marks."""
    curve = points(data)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (method, rows) in enumerate(curve.items()):
        rows = sorted(rows, key=lambda r: r["x"])
        x = [r["x"] for r in rows]
        y = [r["env_return"] for r in rows]
        hw = [0.0 if math.isnan(r["half_width"]) else r["half_width"] for r in rows]
        ax.plot(x, y, marker="o", color=colors[i % len(colors)], label=f"{method} ({min(r['seeds'] for r in rows)}+ seeds)")
        ax.fill_between(x, [a - b for a, b in zip(y, hw)], [a + b for a, b in zip(y, hw)],
                        color=colors[i % len(colors)], alpha=0.15)
    via = teacher_rows(data)
    ts = sorted((t for t in teachers(data) if t["teacher"] in via and t["measured"] is not None),
                key=lambda t: t["measured"])
    if ts:
        ax.plot([t["measured"] for t in ts], [via[t["teacher"]]["env_return"] for t in ts], "k--", marker="x",
                label="the teacher via each seed's labels")
    base = baseline_return(data)
    if base:
        ax.axhline(base[0], color="grey", lw=1.5, label=f"baseline PPO {base[0]:.2f}")
    floor = data["anchors"][0]
    if floor is not None:
        ax.axhline(floor, color="grey", ls=":", label=f"always SLOWER {floor:.2f}")
    for t in teachers(data):
        if t["placed"]:
            ax.axvline(t["measured"], color="tab:red", ls="-.", lw=1)
            ax.annotate(f"{t['teacher']}\n(agreement {t['measured']:.2f}, {t['keys']} keys)", (t["measured"], 0.02),
                        xycoords=("data", "axes fraction"), fontsize=8, color="tab:red", rotation=90,
                        ha="right", va="bottom")
    ax.set_xlabel("teacher's agreement with the teacher it is a noisy copy of (measured; declared where unmeasured)")
    ax.set_ylabel("env return")
    ax.set_xlim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("How good must the teacher be? Mean and 95% band over training seeds")
    return fig
