"""The headline: does the guidance make a better driver? Methods ranked by env return, each judged against its
backbone's baseline; in full for report.md and docs/results.md, compact for the README."""

from __future__ import annotations

from labels.vocab import ENVPOOL_SIM, EVAL_RANGES, TEST
from pipeline import methods as registry
from pipeline.report import stats
from pipeline.report.collect import baselines, compare, derive, guidance_settings, pending_text, protocol_progress, road_progress
from pipeline.report.tables import SHORT_ACTIONS, mix_text, p_text, plus_minus, reference_name
from pipeline.stages.evaluate import NORM_TOP_NOTES, normalised_score, policy_label

HEADLINE = "## Does the guidance make a better driver?"
_INTRO = (
    "Ranked by **env return** (highway-env's own reward: speed, right lane, no crash; no guidance term), "
    "mean ± sample std over training seeds, its IQM with a 95% stratified bootstrap interval (rliable), "
    "the normalised score (0 = always SLOWER, 1 = {top}, on the same seeds), "
    "with SR, speed and distance beside it. *Env steps*: what a row cost in total, its training plus, for a "
    "row trained from labels, the rollout steps behind them and the baseline that rolled them out. Reference "
    "drivers ran on the same seeds; always SLOWER is the yardstick the paper's SR alone cannot see.")
_JUDGED_BY = (
    "A method is **better** (or **worse**) than its baseline only when the 95% interval of the IQM difference over "
    "training seeds excludes 0, *a near call* when that interval ends within "
    f"{stats.NEAR_CALL} of 0 (about what the bootstrap alone moves it); P(improvement) is the probability "
    "that a seed of the method beats a seed of the baseline. "
    "SR *beyond the spread*: the gap of the means exceeds the sum of the two standard deviations.")
_JUDGED_BY_HOLM = (
    "A method is **better (survives Holm)** (or **worse**) than its backbone's baseline only when Welch's t-test "
    "on the per-seed mean env returns, Holm-corrected across the {n} comparisons (family-wise α {alpha}), gives "
    "an adjusted p of at most {alpha}; else *no difference at the corrected level*. The IQM difference and "
    "P(improvement) (the probability that a seed of the method beats a seed of the baseline) beside it are "
    "uncorrected. SR *beyond the spread*: the gap of the means exceeds the sum of the two standard deviations.")


def norm_top_text(data: dict) -> str:
    """What the normalised score's 1 is: the top anchor it used (pipeline/stages/evaluate.py ``norm_top``)."""
    return NORM_TOP_NOTES.get(data.get("norm_top"), "the rules teacher")


def corrected(data: dict) -> bool:
    """Whether the verdicts are Holm's: at least two methods compared with a baseline."""
    return len(data.get("holm") or {}) >= 2


def protocol_lines(data: dict) -> list[str]:
    """The declared protocol the experiment ran, and where it was evaluated; nothing without one."""
    run = data.get("run") or {}
    protocol = run.get("protocol")
    if not protocol:
        return []
    name = protocol.get("name") or data.get("experiment")
    file = protocol.get("file") or f"protocols/{name}.toml"
    digest = f" (sha256 `{protocol['sha256'][:12]}`)" if protocol.get("sha256") else ""
    seeds = EVAL_RANGES.get(run.get("eval_seeds", "evaluation"))
    if seeds is not None and seeds.name == TEST.name:
        where = (f"the held-out test episodes (seeds {TEST.base}+i, labels/vocab.py `TEST`, which only declared "
                 "protocols evaluate on)")
    elif seeds is not None:
        where = f"the {seeds.name} episodes (seeds {seeds.base}+i)"
    else:
        where = f"the {run.get('eval_seeds')} episodes"
    lines = [f"Protocol `{name}`: `{file}`{digest}, declared before the run; every row below is evaluated on {where}."]
    if pending_text(data):
        done, declared = protocol_progress(data)
        lines.append(f"**Partial: {done} of the {declared} declared training seeds have every method finished**; the "
                     "verdicts are pending until all have, and `llmppo experiment --protocol` adds the rest.")
    return lines + [""]


def headline(data: dict) -> list[str]:
    """The table users come for: methods ranked by env return, SR beside it, references below."""
    data = derive(data)
    base_of = baselines(data)
    lines = [HEADLINE, "", _INTRO.format(top=norm_top_text(data)), "",
             f"| method | seeds | env return | IQM [95% CI] | norm | SR % | speed m/s | distance m | SS_min | SS_mean | "
             f"action mix % ({' / '.join(SHORT_ACTIONS)}) | env steps | vs its backbone's baseline |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [_method_row(m, base_of[m["method"]], data) for m in data["methods"]]
    lines += [_reference_row(r, data) for r in data["references"]]
    judged_by = (_JUDGED_BY_HOLM.format(n=len(data["holm"]), alpha=stats.ALPHA) if corrected(data) else _JUDGED_BY)
    lines += ["", f"{setup_text(data)} {judged_by}", ""]
    lines += _judged_lines(data, base_of)
    lines += _yardstick_lines(data)
    lines.append("")
    return lines


def _method_row(m: dict, base: dict | None, data: dict) -> str:
    comparison = data["holm"].get(m["method"]) if corrected(data) else None
    vs = (verdict(m, base, data["judgements"].get(m["method"]), comparison)
          if base is not None and m is not base else "")
    vs = pending_text(data) if vs and pending_text(data) else vs
    iqm = data["iqms"][m["method"]].text() if m["method"] in data["iqms"] else "—"
    steps = "—" if m.get("env_steps") is None else f"{m['env_steps']:,.0f}"
    return (f"| {registry.display(m['method'])} | {m['seeds']} | {plus_minus(m['env_return'], m['env_return_std'], 2)} | "
            f"{iqm} | {norm_text(m['env_return'], data)} | "
            f"{plus_minus(m['sr'], m['sr_std'])} | {plus_minus(m['mean_speed'], m['mean_speed_std'], 2)} | "
            f"{plus_minus(m['distance'], m['distance_std'], 0)} | {plus_minus(m['ss_min'], m['ss_min_std'])} | "
            f"{plus_minus(m['ss_mean'], m['ss_mean_std'], 2)} | {mix_text(m)} | {steps} | {vs} |")


def _reference_row(r: dict, data: dict) -> str:
    return (f"| {reference_name(r)} | — | {r['env_return']:.2f} | | {norm_text(r['env_return'], data)} | "
            f"{r['sr']:.1f} | {r['mean_speed']:.2f} | "
            f"{r['distance']:.0f} | {r['ss_min']} | {r['ss_mean']:.2f} | {mix_text(r)} | | |")


def setup_text(data: dict) -> str:
    """What every row ran on: the env, the budget, the evaluation episodes and their seeds, the teacher."""
    any_m = data["methods"][0]
    seeds = EVAL_RANGES[(data["run"] or {}).get("eval_seeds", "evaluation")]
    return (f"{any_m['env_id']}, budget {any_m['timesteps']} env steps per training, {trained_on(data)}, "
            f"{any_m['episodes']} {seeds.name} episodes per policy (seeds {seeds.base}+i, greedy actions, on the exact "
            f"core), teacher `{next((m['teacher'] for m in data['methods'] if m['teacher']), 'none')}`.")


def trained_on(data: dict) -> str:
    """The simulator the cells trained on: the exact core unless the run names a training-only one (EnvPool)."""
    sim = (data["run"] or {}).get("sim")
    if not sim:
        return "trained on the exact core"
    return f"trained on {'EnvPool (a training-only port of highway-env)' if sim == ENVPOOL_SIM else sim}"


def _judged_lines(data: dict, base_of: dict[str, dict | None]) -> list[str]:
    """Which methods beat their backbone's baseline, and which have no baseline to be judged against."""
    if pending_text(data):
        return [f"**Verdicts {pending_text(data)}**: the protocol declares its seeds, and its verdicts are read once "
                "all of them have every method."]
    lines = []
    judged = [(m, base_of[m["method"]]) for m in data["methods"]
              if base_of[m["method"]] is not None and m is not base_of[m["method"]]]
    unjudged = [m["method"] for m in data["methods"] if base_of[m["method"]] is None]
    if judged and corrected(data):
        better = [m["method"] for m, base in judged if (c := data["holm"].get(m["method"])) is not None
                  and c.verdict == stats.BETTER and m["sr"] >= base["sr"]]
        family = f"Holm's correction across {len(data['holm'])} comparisons (family-wise α {stats.ALPHA})"
        if better:
            lines.append(f"Methods better than their backbone's baseline on env return after {family}, with SR at "
                         f"least the baseline's: {', '.join(better)}.")
        else:
            lines.append(f"**No method beats its backbone's baseline on env return after {family} with SR at least "
                         "the baseline's.** The action mix and the curves below show what each method learnt instead.")
    elif judged:
        better = [m for m, base in judged
                  if (j := data["judgements"].get(m["method"])) is not None and j.verdict == "better"
                  and m["sr"] >= base["sr"]]
        if better:
            named = [m["method"] + (" (a near call)" if data["judgements"][m["method"]].near_call else "") for m in better]
            lines.append("Methods whose 95% interval of the IQM difference to their backbone's baseline excludes 0 "
                         f"on the better side, with SR at least the baseline's: {', '.join(named)}.")
        else:
            lines.append("**No method beats its backbone's baseline on env return with the 95% interval of the IQM "
                         "difference above 0 and SR at least the baseline's.** The action mix and the curves below "
                         "show what each method learnt instead.")
    if unjudged:
        lines.append(f"Not judged (no baseline of their backbone in this grid): {', '.join(unjudged)}.")
    return lines


def _yardstick_lines(data: dict) -> list[str]:
    """The methods above always SLOWER, those not driving down the road, and the guidance settings."""
    lines = []
    slower = next((r for r in data["references"] if r["policy"] == "ref:always-slower"), None)
    if slower is not None:
        above = [m["method"] for m in data["methods"] if m["env_return"] > slower["env_return"]]
        lines.append(f"Env return above always SLOWER ({slower['env_return']:.2f}): "
                     f"{', '.join(above) if above else 'none'}.")
    astray = [(m, progress) for m in data["methods"] if (progress := road_progress(m)) is not None and progress < 0.5]
    if astray:
        lines.append("**Not driving down the road** (distance travelled under half of what the mean speed covers "
                     "in the time survived: the car turned round or circles, which env return, counting speed "
                     "along the car's heading, does not see): " + ", ".join(
                         f"{m['method']} ({100 * p:.0f}%: {m['distance']:.0f} m at {m['mean_speed']:.1f} m/s)"
                         for m, p in astray) + ".")
    settings = guidance_settings(data["cells"])
    if settings:
        lines.append("Guidance settings, as the cells' configs record them: "
                     + "; ".join(f"{method}: {text}" for method, text in settings.items()) + ".")
    return lines


def compact_headline(data: dict) -> list[str]:
    """The README's headline: method, seeds, env return, norm, SR and the verdict in a word; references below."""
    data = derive(data)
    base_of = baselines(data)
    lines = ["| method | seeds | env return | norm | SR % | vs its backbone's baseline |", "|---|---|---|---|---|---|"]
    for m in data["methods"]:
        lines.append(f"| {registry.display(m['method'])} | {m['seeds']} | "
                     f"{plus_minus(m['env_return'], m['env_return_std'], 2)} | {norm_text(m['env_return'], data)} | "
                     f"{plus_minus(m['sr'], m['sr_std'])} | {short_verdict(m, base_of[m['method']], data)} |")
    lines += [f"| {reference_name(r)} | — | {r['env_return']:.2f} | {norm_text(r['env_return'], data)} | "
              f"{r['sr']:.1f} | |" for r in data["references"]]
    judged = (f"**Better** or **worse** only where Welch's t-test on per-seed env returns against the backbone's "
              f"baseline, Holm-corrected across {len(data['holm'])} comparisons, gives an adjusted p of at most "
              f"{stats.ALPHA}." if corrected(data) else
              "**Better** or **worse** only where the 95% interval of the IQM difference to the backbone's baseline "
              "over training seeds excludes 0.")
    above = above_teacher_text(data)
    return lines + ["", f"{setup_text(data)} Env return: highway-env's own reward, mean ± std over training seeds; "
                    f"*norm*: 0 = always SLOWER, 1 = {norm_top_text(data)}. {judged}", *(["", above] if above else [])]


def above_teacher_text(data: dict) -> str | None:
    """Whether a student from the cache drives better than its teacher: the best method's mean minus its 95%
    half-width over training seeds against the teacher rows (via its labels; on every state), with the Holm
    verdict of the best-vs-teacher comparison. None without that comparison."""
    from pipeline.report.collect import band_half_width
    from pipeline.stages.evaluate import RULES_POLICY

    data = derive(data)
    c = data.get("teacher_comparison")
    scores = (data.get("seed_scores") or {}).get(c.method) if c else None
    if not scores or len(scores) < 2 or pending_text(data):
        return None
    mean, hw = sum(scores) / len(scores), band_half_width(scores)
    refs = {r["policy"]: r for r in data["references"]}
    via = refs[c.reference]
    every = refs.get(RULES_POLICY)
    def named(r: dict) -> str:
        miss = f"; miss share {100 * r['miss_share']:.1f}%" if r.get("miss_share") is not None else ""
        return f"the {policy_label(r['policy'])} ({r['env_return']:.2f}{miss})"

    rows = [via] + ([every] if every is not None and every["policy"] != via["policy"] else [])
    above, below = [named(r) for r in rows if mean - hw > r["env_return"]], [named(r) for r in rows if mean - hw <= r["env_return"]]
    word = "**Above the teacher**" if mean - hw > via["env_return"] else "Not above the teacher"
    return (f"{word}: {registry.display(c.method)} from the cache scores {mean:.2f} (its 95% interval over {len(scores)} "
            f"seeds from {mean - hw:.2f})" + (f", above {' and '.join(above)} beyond that interval" if above else "")
            + (f"; not beyond it above {' and '.join(below)}" if below else "")
            + f". Against the {policy_label(c.reference)}, Holm-adjusted p {p_text(c.adjusted_p)}: {c.verdict}.")


def short_verdict(m: dict, base: dict | None, data: dict) -> str:
    """``verdict`` in a few words: blank for a baseline itself, *not judged* without one."""
    if base is None:
        return "not judged"
    if m is base:
        return ""
    if pending_text(data):
        return pending_text(data)
    judgement = data["judgements"].get(m["method"])
    if judgement is None:
        return "fewer than two seeds"
    if corrected(data) and m["method"] in data["holm"]:
        return holm_word(data["holm"][m["method"]])
    return _verdict_word(judgement) + (", a near call" if judgement.near_call else "")


def norm_text(value: float | None, data: dict) -> str:
    score = None if value is None else normalised_score(value, *data["anchors"])
    return "—" if score is None else f"{score:.2f}"


def _verdict_word(judgement: stats.Judgement) -> str:
    word = judgement.verdict
    return f"**{word}**" if word != "not distinguishable" else word


def holm_word(comparison: stats.Comparison) -> str:
    """A corrected verdict in the headline's words."""
    if comparison.verdict == stats.NO_DIFFERENCE:
        return stats.NO_DIFFERENCE
    return f"**{comparison.verdict} (survives Holm)**"


def verdict(m: dict, base: dict, judgement: stats.Judgement | None = None,
            comparison: stats.Comparison | None = None) -> str:
    """In plain words: does this method make a better driver than the baseline?

    With ``comparison`` (a family of at least two): the Holm-corrected verdict of Welch's test, the IQM
    difference and P(improvement) beside it. Without: better or worse only when the 95% interval of the IQM
    difference over training seeds excludes 0 (rliable, pipeline/report/stats.py). SR beside it against the
    spread of the two standard deviations.
    """
    sr = compare(m, base, "sr")
    if judgement is None:
        return "fewer than two seeds: cannot tell"
    d, p = judgement.difference, judgement.improvement
    if comparison is not None:
        head = (f"{holm_word(comparison)} on env return (Welch p {p_text(comparison.p)}, Holm-adjusted "
                f"{p_text(comparison.adjusted_p)}; IQM difference {d.text()}, P(improvement) {p.text()})")
        if comparison.lost:
            head += f", {comparison.uncorrected} before the correction"
    else:
        head = f"{_verdict_word(judgement)} on env return (IQM difference {d.text()}, P(improvement) {p.text()})"
    if comparison is None and judgement.near_call:
        head += f", a near call (the interval ends within {stats.NEAR_CALL} of 0)"
    if sr["beyond"]:
        tail = f"SR {'higher' if sr['gap'] > 0 else 'lower'} beyond the spread ({sr['gap']:+.1f} points)"
    else:
        tail = f"SR within the spread ({sr['gap']:+.1f} points)"
    return f"{head}; {tail}"
