"""Above the teacher, across declared protocols: every guided method's return against the rules teacher via each
seed's labels on the same held-out test episodes, one row per (experiment, method), what worked and what did not.

A row is *above* when its mean minus its 95% t half-width over training seeds is above the teacher via labels
(the bar a student above its teacher must clear). The best row of each experiment also carries that experiment's Holm-corrected best-vs-teacher
test (pipeline/report/collect.py ``teacher_comparison``). Only default cells count (a sweep point is another
teacher, not an attempt), and only experiments run under a protocol (their episodes are the held-out test ones).
"""

from __future__ import annotations

from pipeline import methods as registry
from pipeline.report.collect import band_half_width, derive, pending_text, plain_of
from pipeline.report.tables import p_text
from pipeline.stages.evaluate import RULES_POLICY, norm_top

TIE = 1e-6
"""Returns closer than this are one driving (seed scores are rounded to 9 decimals, reference rows are not): a
student that copies its teacher on every state (dagger) ties with it, it is not above it."""


def beyond(low: float, reference: float | None) -> bool:
    """``low`` is above ``reference`` by more than rounding."""
    return reference is not None and low - reference > TIE


def settings_text(run: dict) -> str:
    """The budget and the declared settings of an experiment's run, in a few words."""
    words = [f"{run.get('timesteps', 0) // 1000}k steps"]
    words += [f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in sorted((run.get("settings") or {}).items())]
    return ", ".join(words)


def rows(datas: list[dict]) -> list[dict]:
    """One row per guided method of every protocol experiment with a teacher via labels, best first within one."""
    out = []
    for data in map(derive, datas):
        run = data.get("run") or {}
        refs = {r["policy"]: r for r in data["references"]}
        top = norm_top(data["references"])
        if not run.get("protocol") or top == RULES_POLICY or top not in refs:
            continue
        comparison = data.get("teacher_comparison")
        pending = pending_text(data)
        guided = {m: v for m, v in data["seed_scores"].items() if plain_of(m) not in (None, m) and len(v) >= 2}
        for method, scores in sorted(guided.items(), key=lambda kv: -sum(kv[1]) / len(kv[1])):
            mean, hw = sum(scores) / len(scores), band_half_width(scores)
            base = data["seed_scores"].get(plain_of(method))  # its own backbone's baseline
            best = comparison is not None and comparison.method == method
            out.append({"experiment": data["experiment"], "method": method, "setup": settings_text(run),
                        "seeds": len(scores), "mean": mean, "half_width": hw, "low": mean - hw,
                        "baseline": sum(base) / len(base) if base else None,
                        "via_labels": refs[top]["env_return"],
                        "every_state": refs[RULES_POLICY]["env_return"] if RULES_POLICY in refs else None,
                        "above": beyond(mean - hw, refs[top]["env_return"]),
                        "adjusted_p": comparison.adjusted_p if best else None,
                        "verdict": comparison.verdict if best else None, "pending": pending})
    return out


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.2f}"


def lines(datas: list[dict], heading: str = "##") -> list[str]:
    """The section: a table of every attempt and a sentence of what cleared the bar; none without two attempts."""
    found = rows(datas)
    if len(found) < 2:
        return []
    out = [f"{heading} Above the teacher: every attempt", "",
           "Each guided method of each declared protocol against the rules teacher via each seed's own labels on the "
           "same held-out test episodes. *Above* when the mean minus its 95% half-width over training seeds is above "
           "the teacher via labels; the Holm-adjusted p is each experiment's best-vs-teacher test (its best method "
           "only).", "",
           "| experiment | method | setup | seeds | env return (± 95%) | low end | baseline | teacher via labels "
           "| rules on every state | above? | Holm p vs teacher |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in found:
        above = "pending" if r["pending"] else ("**yes**" if r["above"] else "no")
        p = "" if r["adjusted_p"] is None else f"{p_text(r['adjusted_p'])} ({r['verdict']})"
        out.append(f"| `{r['experiment']}` | {registry.display(r['method'])} | {r['setup']} | {r['seeds']} | "
                   f"{r['mean']:.2f} ± {r['half_width']:.2f} | {r['low']:.2f} | {_num(r['baseline'])} | "
                   f"{r['via_labels']:.2f} | {_num(r['every_state'])} | {above} | {p} |")
    text = summary(found)
    return out + (["", text] if text else []) + [""]


def summary(found: list[dict]) -> str | None:
    """One sentence: how many finished attempts cleared the bar, and the one with the highest low end."""
    done = [r for r in found if not r["pending"]]
    if not done:
        return None
    above = [r for r in done if r["above"]]
    every = [r for r in above if beyond(r["low"], r["every_state"])]
    best = max(done, key=lambda r: r["low"])
    return (f"{len(above)} of {len(done)} finished attempts are above the teacher via labels beyond their "
            f"interval, {len(every)} of them also above the rules teacher on every state (which misses no state). "
            f"The highest low end: {registry.display(best['method'])} in `{best['experiment']}` "
            f"({best['setup']}), {best['mean']:.2f} ± {best['half_width']:.2f} against "
            f"{best['via_labels']:.2f} via labels"
            + (f" and {best['every_state']:.2f} on every state" if best["every_state"] is not None else "") + ".")
