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

from pipeline import methods as registry
from pipeline.report.collect import band_half_width
from pipeline.stages.evaluate import RULES_VIA_LABELS, TEACHER_PREFIX, normalised_score
from pipeline.stages.experiment import AGREEMENT, swept_teacher, swept_value


def teachers(data: dict) -> list[dict]:
    """The curve's teachers, best first: name, declared and measured agreement, keys measured on, placed or not."""
    run = data.get("run") or {}
    teacher = run.get("teacher", "rules")
    recorded = run.get("teacher_quality") or {}
    values = sorted({1.0, *(run.get("sweeps") or {}).get(AGREEMENT, [])}, reverse=True)
    out = []
    for a in values:
        name = teacher if a == 1.0 else swept_teacher(teacher, a)
        q = recorded.get(name) or {}
        out.append({"teacher": name, "declared": a, "measured": q.get("measured", a), "keys": q.get("keys"),
                    "placed": False})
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
            rows.append({"teacher": t["teacher"], "declared": a, "measured": t["measured"], "seeds": len(mine),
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


def baseline_return(data: dict) -> tuple[float, float] | None:
    """The baseline's mean env return over seeds and its 95% half-width."""
    scores = [c["env_return"] for c in data["cells"] if c["method"] == registry.model_name("baseline", registry.DEFAULT_ALGO)
              and c["setting"] is None]
    return (sum(scores) / len(scores), band_half_width(scores)) if scores else None


def helps_from(rows: list[dict], baseline: float) -> float | None:
    """The lowest measured agreement from which down to none the method's interval lies above the baseline's mean
    at every agreement at or above it (a method that helps only at scattered points has no threshold)."""
    lowest = None
    for r in sorted(rows, key=lambda r: -r["measured"]):
        if math.isnan(r["half_width"]) or r["env_return"] - r["half_width"] <= baseline:
            break
        lowest = r["measured"]
    return lowest


def answer(data: dict) -> str | None:
    """The curve's answer in one sentence, from the numbers (None without an agreement sweep)."""
    curve, base = points(data), baseline_return(data)
    if not curve or base is None:
        return None
    low = min(min(r["measured"] for r in rows) for rows in curve.values())
    helped = {m: helps_from(rows, base[0]) for m, rows in curve.items()}
    at_low = {m: next(r for r in rows if r["measured"] == min(x["measured"] for x in rows)) for m, rows in curve.items()}
    tolerant = max(at_low, key=lambda m: at_low[m]["env_return"])
    seeds = min(r["seeds"] for rows in curve.values() for r in rows)
    if any(v is not None for v in helped.values()):
        needs = "; ".join(f"{m} from agreement {v:.2f}" for m, v in helped.items() if v is not None)
        first = f"A method's 95% interval over seeds lies above the baseline's mean ({base[0]:.2f}) at every agreement down to: {needs}"
        none = [m for m, v in helped.items() if v is None]
        first += f" ({', '.join(none)}: at none)" if none else ""
    else:
        first = (f"No method's 95% interval over {seeds} seeds lies above the baseline's mean ({base[0]:.2f}) even with the "
                 "rules teacher itself")
    r = at_low[tolerant]
    return (f"{first}; at the lowest agreement ({low:.2f}) {tolerant} holds up best "
            f"({r['env_return']:.2f} ± {r['half_width']:.2f}, SR {r['sr']:.0f}%).")


def lines(data: dict, figures: dict[str, str]) -> list[str]:
    """The report's section: the answer, the figure, one row per method and teacher, the teachers' rows."""
    curve = points(data)
    if not curve:
        return []
    base = baseline_return(data)
    out = ["## How good must the teacher be?", "", answer(data) or "", ""]
    if "quality" in figures:
        out += [f"![env return against teacher agreement]({figures['quality']})", ""]
    out += ["Agreement: the share of the seeds' own states where the teacher's action is the rules teacher's "
            "(measured; declared in brackets). Return: mean over training seeds ± the 95% t half-width, on the "
            "protocol's test episodes." + (f" Baseline PPO: {base[0]:.2f} ± {base[1]:.2f}." if base else ""), "",
            "| method | teacher | agreement | seeds | env return | norm | SR % |", "|---|---|---|---|---|---|---|"]
    for method, rows in curve.items():
        for r in rows:
            norm = "—" if r["norm"] is None else f"{r['norm']:.2f}"
            out.append(f"| {method} | {r['teacher']} | {r['measured']:.2f} ({r['declared']:g}) | {r['seeds']} | "
                       f"{r['env_return']:.2f} ± {r['half_width']:.2f} | {norm} | {r['sr']:.1f} |")
    out += ["", "| teacher | agreement | keys measured | via each seed's labels: env return | SR % |", "|---|---|---|---|---|"]
    via = teacher_rows(data)
    for t in teachers(data):
        r = via.get(t["teacher"])
        drove = f"{r['env_return']:.2f} | {r['sr']:.1f}" if r else ("not trained on (placed by its agreement only) | —"
                                                                    if t["placed"] else "— | —")
        out.append(f"| {t['teacher']} | {t['measured']:.2f} | {t['keys'] or '—'} | {drove} |")
    return out + [""]


def figure(plt, data: dict):
    """Env return against measured agreement: a line and 95% band per method, the teacher via its labels dashed,
    the baseline and always-SLOWER as horizontal lines, placed teachers as vertical marks."""
    curve = points(data)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (method, rows) in enumerate(curve.items()):
        rows = sorted(rows, key=lambda r: r["measured"])
        x = [r["measured"] for r in rows]
        y = [r["env_return"] for r in rows]
        hw = [0.0 if math.isnan(r["half_width"]) else r["half_width"] for r in rows]
        ax.plot(x, y, marker="o", color=colors[i % len(colors)], label=f"{method} ({rows[0]['seeds']} seeds)")
        ax.fill_between(x, [a - b for a, b in zip(y, hw)], [a + b for a, b in zip(y, hw)],
                        color=colors[i % len(colors)], alpha=0.15)
    via = teacher_rows(data)
    ts = sorted((t for t in teachers(data) if t["teacher"] in via), key=lambda t: t["measured"])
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
    ax.set_xlabel("teacher's measured agreement with the rules teacher")
    ax.set_ylabel("env return (test episodes)")
    ax.set_xlim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("How good must the teacher be? Mean and 95% band over training seeds")
    return fig
