"""The report's data: every number it shows, read from the store (``collect``), and what follows from them
(``derive`` and the comparisons below): no Markdown, no figures."""

from __future__ import annotations

import json
import math
from collections import Counter

from scipy.stats import t as t_dist

from labels.caption.scene import SceneFeatures, coarse_slots
from labels.teachers.gates import DEFAULT_GATE, passes
from pipeline import protocols
from pipeline import methods as registry
from pipeline.infra.common import Artifacts, BadInput
from pipeline.records import Store
from pipeline.records.schema import ACTION_COUNT_COLUMNS
from pipeline.report import queries, stats
from pipeline.report.commands import pipeline_commands
from pipeline.report.llm import collect_llm
from pipeline.stages.evaluate import anchors, norm_top
from pipeline.stages.experiment import is_dagger_series, swept_value
from trainer.envs.factory import POLICY_FREQUENCY

ABLATION = [("prll", "PRLL (PR + RS)"), ("prll-rs", "without PR (prll-rs)"), ("prll-pr", "without RS (prll-pr)"),
            ("baseline", "neither (baseline)")]
"""PRLL's ablation: method and its label, in row order."""
BACKBONE_SYSTEMS = (("baseline", "plain"), ("ellm", "ELLM"), ("prll-pr", "PRLL regulariser"),
                    ("prll-rs", "PRLL preference reward"), ("prll", "PRLL"))
"""PRLL's comparison (PRLL vs ELLM vs the plain algorithm), in row order per backbone."""
CURVE_METRICS = ("mean_return", "sr", "ss_mean", "mean_speed")
CURVE_BAND = 0.95
"""The learning curves' band: a t interval of this level over training seeds at each curve point."""
SWEEP_METRICS = ("env_return", "sr", "mean_speed", "distance")


def _with_mix(row: dict) -> dict:
    """Replace the per-action counts by ``action_mix``, each action's share of the steps."""
    counts = [row.pop(c) for c in ACTION_COUNT_COLUMNS]
    total = sum(c or 0 for c in counts)
    row["action_mix"] = [(c or 0) / total if total else float("nan") for c in counts]
    return row


def collect(store: Store, experiment: str) -> dict:
    """Every number the report shows, read from the store."""
    rows = queries.fetch_rows
    has_env_steps = store.schema_version() >= 10  # read-only opens do not migrate
    cells = [_with_mix(c) for c in rows(store, queries.cells_sql(experiment, has_env_steps))]
    if not cells:
        raise BadInput(f"experiment {experiment!r} has no finished cells in the store; run `llmppo experiment` first")
    recorded = store.experiment_cells(experiment)
    for c in cells:
        c["config"] = recorded[c["cell"]]["config"]
    by_method = {r["method"]: _with_mix(r) for r in rows(store, queries.methods_sql(experiment, has_env_steps))}
    run = _experiment_run(store, experiment)
    references = reference_rows(store, (run or {}).get("references") or {})
    curves = rows(store, queries.curves_sql(experiment))
    teacher_calls = rows(store, queries.TEACHER_SQL)
    return derive({
        "llm": collect_llm(store, cells),
        "experiment": experiment,
        "cells": cells,
        "methods": sorted(by_method.values(), key=lambda m: -m["env_return"]),
        "references": references,
        "curves": curves,
        "mean_curves": mean_curves(curves),
        "sweeps": sweep_points(cells),
        "teacher_calls": teacher_calls,
        "prll_task_calls": rows(store, queries.TEACHER_STATES_SQL),
        "label_gates": {t: store.label_gate(t) for t in {r["teacher"] for r in teacher_calls}},
        # read-only opens do not migrate: an older store has no coverage columns yet,
        # one from before migration 9 no gated count
        "coverage": (rows(store, queries.coverage_sql(experiment, has_gated=store.schema_version() >= 9))
                     if store.schema_version() >= 8 else []),
        "rounds": own_rounds(rows(store, queries.ROUNDS_SQL), experiment, cells, run)
                  if store.schema_version() >= 7 else [],
        "retrain_calls": store.query(queries.RETRAIN_CALLS_SQL)[1][0][0],
        "run": run,
        "runs": [json.loads(r[0]) for r in store.query(queries.experiment_runs_sql(experiment))[1]],
        "pipeline": pipeline_commands(store, placed_teachers(run) if (run or {}).get("protocol") else None),
    })


def trains_on_rounds(cells: list[dict], run: dict | None) -> bool:
    """Whether a cell of the experiment, finished or declared (its run row's methods), trains on rounds of its own."""
    names = {c["method"] for c in cells} | set((run or {}).get("methods") or [])
    return any(registry.method_of(n).rounds for n in names if registry.split_name(n))


def own_rounds(rounds: list[dict], experiment: str, cells: list[dict], run: dict | None) -> list[dict]:
    """The labelling rounds of the experiment's own dagger series (pipeline/stages/experiment.py names them
    ``dagger_series``) while it has cells that train on rounds. Without any, a grid's report shows every round
    of the home (``llmppo rounds``, whose labels its cells may read); a protocol's none (it labels its own data)."""
    own = [r for r in rounds if is_dagger_series(r["series"], experiment)] if trains_on_rounds(cells, run) else []
    return own if own or (run or {}).get("protocol") else rounds


def placed_teachers(run: dict | None) -> set[str]:
    """The teachers an experiment's run placed on its teacher-quality curve by their labels alone."""
    return {t for t, q in ((run or {}).get("teacher_quality") or {}).items() if q.get("placed")}


def derive(data: dict) -> dict:
    """Add the statistics over training seeds (pipeline/report/stats.py) and the normalisation anchors to
    ``collect``'s data, once: each method's seed scores, IQM intervals, and judgement against its baseline."""
    if "iqms" in data:
        return data
    scores = seed_scores(data["cells"])
    names = [m["method"] for m in data["methods"]]
    return data | {"seed_scores": scores,
                   "judgements": judgements(scores, names),
                   "holm": holm_verdicts(scores, names),
                   "teacher_comparison": teacher_comparison(scores, data["references"]),
                   "iqms": {m: stats.iqm(v) for m, v in scores.items() if len(v) >= 2},
                   "anchors": normalisation_anchors(data["references"]),
                   "norm_top": norm_top(data["references"])}


def collect_for(home: str, experiment: str) -> dict:
    """``collect`` on a home's store, opened read-only."""
    with Store(Artifacts(home).store, read_only=True) as store:
        return collect(store, experiment)


def _experiment_run(store: Store, experiment: str) -> dict | None:
    """The config of the experiment's latest run (what the report's command line shows)."""
    _, rows = store.query(queries.experiment_run_sql(experiment))
    return json.loads(rows[0][0]) if rows else None


def reference_rows(store: Store, references: dict[str, str | list[str]]) -> list[dict]:
    """The experiment's reference rows (``aggregate_references`` of its runs), each with its miss share where
    the store's evaluation summaries carry one (``Store.evaluation_summary``'s ``miss_share``)."""
    per_run = queries.fetch_rows(store, queries.references_sql(references))
    columns = {r[0] for r in store.query(queries.EVALUATION_COLUMNS_SQL)[1]}
    if per_run and "label_misses" in columns:  # a store from before the column has no miss shares
        for run_id in {r["run_id"] for r in per_run}:
            shares = {s["policy"]: s.get("miss_share") for s in store.evaluation_summary([run_id])}
            for r in per_run:
                if r["run_id"] == run_id:
                    r["miss_share"] = shares.get(r["policy"])
    return [_with_mix(r) for r in aggregate_references(references, per_run)]


def aggregate_references(references: dict[str, str | list[str]], per_run: list[dict]) -> list[dict]:
    """Reference rows from ``references_sql``'s rows (one per evaluation run and policy), best first.

    A reference with one run id gives its run's rows as they are. One with a list of run ids (one per
    training seed, e.g. ``teacher:rules@labels`` on each seed's own labels) gives one row under its own
    name: the mean over its runs of each metric (SS_min their minimum, the episodes and action counts their
    sums), ``runs`` (how many), ``seed_returns`` (each run's env return, in the list's order) and the mean
    ``miss_share`` of the runs that have one (None where none has). Every row has ``runs`` and ``seed_returns``."""
    by_run: dict[str, list[dict]] = {}
    for r in per_run:
        by_run.setdefault(r["run_id"], []).append(r)
    out, seen = [], set()
    for policy, ids in references.items():
        if isinstance(ids, str):
            if ids not in seen:
                out += [_one_run(r) for r in by_run.get(ids, [])]
                seen.add(ids)
            continue
        runs = []
        for run_id in ids:
            rows = by_run.get(run_id, [])
            runs += [r for r in rows if r["policy"] == policy][:1]
        if runs:
            out.append(_mean_of_runs(policy, runs))
    return sorted(out, key=lambda r: -r["env_return"])


_MEAN_FIELDS = ("env_return", "sr", "mean_speed", "distance", "ss_mean")


def _one_run(r: dict) -> dict:
    row = {k: v for k, v in r.items() if k != "run_id"}
    return row | {"runs": 1, "seed_returns": [r["env_return"]], "miss_share": r.get("miss_share")}


def _mean_of_runs(policy: str, runs: list[dict]) -> dict:
    shares = [r["miss_share"] for r in runs if r.get("miss_share") is not None]
    return ({"policy": policy, "episodes": sum(r["episodes"] for r in runs), "ss_min": min(r["ss_min"] for r in runs)}
            | {k: _mean([r[k] for r in runs]) for k in _MEAN_FIELDS}
            | {c: sum(r[c] or 0 for r in runs) if any(r[c] is not None for r in runs) else None
               for c in ACTION_COUNT_COLUMNS}
            | {"runs": len(runs), "seed_returns": [r["env_return"] for r in runs],
               "miss_share": _mean(shares) if shares else None})


def mean_curves(curves: list[dict]) -> dict[str, dict]:
    """Per method: timesteps and, per curve metric, the mean / min / max over seeds and ``<metric>_band``, the
    half-width of the mean's 95% t interval over seeds (``CURVE_BAND``; NaN at a point with one seed)."""
    by: dict[str, dict[int, dict[int, dict]]] = {}
    for r in curves:
        by.setdefault(r["method"], {}).setdefault(r["timesteps"], {})[r["seed"]] = r
    out = {}
    for method, points in by.items():
        seeds = set.intersection(*(set(p) for p in points.values()))
        steps = sorted(t for t, p in points.items() if seeds <= set(p))
        out[method] = {"timesteps": steps, "seeds": len(seeds)}
        for metric in CURVE_METRICS:
            vals = [[points[t][s][metric] for s in sorted(seeds)] for t in steps]
            if any(v is None for vs in vals for v in vs):  # curves stored before the metric existed
                continue
            out[method][metric] = [sum(v) / len(v) for v in vals]
            out[method][metric + "_lo"] = [min(v) for v in vals]
            out[method][metric + "_hi"] = [max(v) for v in vals]
            out[method][metric + "_band"] = [band_half_width(v) for v in vals]
    return out


def band_half_width(values: list[float], level: float = CURVE_BAND) -> float:
    """Half-width of the ``level`` t interval of the mean of ``values`` (one per seed): t * s / sqrt(n)."""
    n = len(values)
    if n < 2:
        return float("nan")
    return float(t_dist.ppf(0.5 + level / 2, n - 1)) * _std(values) / math.sqrt(n)


def plain_of(method: str) -> str | None:
    """The plain algorithm a method is judged against: the baseline of its own backbone.

    A PRLL-on-DQN row compares with plain DQN, not with PPO: the question is what the guidance
    adds to the algorithm it rides on. None for a name the registry does not make (say, a
    method of an imported file that this version does not know): such a row is not judged.
    """
    parts = registry.split_name(method)
    return registry.model_name("baseline", parts[1]) if parts else None


def sample_efficiency(curves: dict[str, dict], metric: str = "mean_return") -> dict[str, tuple[float, int | None]]:
    """Per method with a plain curve: (its plain algorithm's final mean, env steps its mean curve needs to reach it)."""
    reach = {}
    for method, c in curves.items():
        base = curves.get(plain_of(method))
        if base is None or not base.get(metric) or metric not in c:
            continue
        target = base[metric][-1]
        reach[method] = (target, next((t for t, v in zip(c["timesteps"], c[metric]) if v >= target), None))
    return reach


def sweep_points(cells: list[dict]) -> dict[str, dict[str, list[dict]]]:
    """setting -> method -> [{value, seeds, and mean and std of env_return, sr, mean_speed, distance}], default cells
    included: a setting that buys return by braking shows it in speed and distance beside the return."""
    out: dict[str, dict[str, list]] = {}
    for setting in sorted({c["setting"] for c in cells if c["setting"]}):
        for method in sorted({c["method"] for c in cells if c["setting"] == setting}, key=registry.rank):
            by_value: dict[float, list[dict]] = {}
            for c in cells:
                if c["method"] != method or c["setting"] not in (None, setting):
                    continue
                training = c["config"]["training"]
                value = c["value"] if c["setting"] == setting else swept_value(setting, training)
                by_value.setdefault(float(value), []).append(c)
            out.setdefault(setting, {})[method] = [
                {"value": v, "seeds": len(cs), **{k: _mean([c[k] for c in cs]) for k in SWEEP_METRICS},
                 **{f"{k}_std": _std([c[k] for c in cs]) for k in SWEEP_METRICS}}
                for v, cs in sorted(by_value.items())
            ]
    return out


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def _std(xs: list[float]) -> float | None:
    if len(xs) < 2:
        return None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def teacher_cost(data: dict) -> list[dict]:
    """Labelling calls and tokens behind each method (the tasks it reads), and 0 at retraining.

    A task the method reads only inside PRLL's gate counts the calls at states inside that gate (the
    states it can use); a task read at every state counts every call, so PRLL and ELLM differ where
    ``llmppo label --for ellm,prll`` asked ELLM's suggestions outside the gate."""
    teacher = next((m["teacher"] for m in data["methods"] if m["teacher"]), None)
    gate = (data.get("label_gates") or {}).get(teacher) or DEFAULT_GATE
    inside = [r for r in data.get("prll_task_calls", []) if r["teacher"] == teacher and r["features"]
              and passes(gate, coarse_slots(SceneFeatures.from_dict(json.loads(r["features"]))))]
    out = []
    for m in sorted(data["methods"], key=lambda m: registry.rank(m["method"])):
        needs = registry.method_of(m["method"]).label_needs
        rows = []
        for task, gated in needs.items():
            source = inside if gated else data["teacher_calls"]
            rows += [r for r in source if r["teacher"] == teacher and r["task"].split(":")[0] == task]
        if {"expert", "critic"} & set(needs):  # a joint call answers both
            rows += [r for r in data["teacher_calls"] if r["teacher"] == teacher and r["task"] == "joint"]
        out.append({"method": m["method"],
                    "tasks": ", ".join(f"{t} ({gate})" if g else t for t, g in needs.items()) or "none",
                    "calls": sum(r["calls"] for r in rows), "ok": sum(r["ok"] for r in rows),
                    "tokens": sum(r["prompt_tokens"] + r["completion_tokens"] for r in rows)})
    return out


def backbone_systems(data: dict) -> list[dict]:
    """Per backbone with a plain row: each of PRLL's systems, with its gap to the plain algorithm.

    Empty unless the grid ran ELLM or a backbone other than PPO (the table would only repeat
    the ablation otherwise).
    """
    by = {}
    for m in data["methods"]:
        parts = registry.split_name(m["method"])
        if parts:
            by[parts] = m
    if not any(a != registry.DEFAULT_ALGO or method == "ellm" for method, a in by):
        return []
    rows = []
    for algo in registry.ALGOS:
        plain = by.get(("baseline", algo))
        if plain is None:
            continue
        for method, label in BACKBONE_SYSTEMS:
            m = by.get((method, algo))
            if m is not None:
                rows.append({"algo": algo, "system": label, "row": m, "vs_plain": None if m is plain else compare(m, plain, "env_return")})
    return rows


def compare(m: dict, base: dict, metric: str) -> dict:
    """A method against the baseline on one metric: the gap and whether it exceeds the spread.

    *Beyond spread* when the gap of the means exceeds the sum of the two sample standard
    deviations over training seeds: deliberately strict, so a "yes" survives another seed.
    """
    gap = m[metric] - base[metric]
    if m["seeds"] < 2 or base["seeds"] < 2:
        return {"gap": gap, "beyond": None}
    spread = (m[metric + "_std"] or 0) + (base[metric + "_std"] or 0)
    return {"gap": gap, "spread": spread, "beyond": abs(gap) > spread}


def seed_scores(cells: list[dict]) -> dict[str, list[float]]:
    """Method -> the env return of each default cell (one per training seed), in seed order.

    Rounded to 9 decimals: DuckDB's parallel ``avg`` may differ in the last bits between two reads, and
    a tie between two seeds (the same driving) must stay a tie for the bootstrap to repeat."""
    out: dict[str, list[tuple[int, float]]] = {}
    for c in cells:
        if c["setting"] is None:
            out.setdefault(c["method"], []).append((c["seed"], round(c["env_return"], 9)))
    return {m: [r for _, r in sorted(v)] for m, v in out.items()}


def judgements(scores: dict[str, list[float]], names: list[str]) -> dict[str, stats.Judgement | None]:
    """Each method against its backbone's baseline (pipeline/report/stats.py); None where there is no baseline."""
    out = {}
    for method in names:
        base = plain_of(method)
        if base is not None and base != method and base in scores:
            out[method] = stats.judge(scores[method], scores[base])
    return out


def holm_verdicts(scores: dict[str, list[float]], names: list[str]) -> dict[str, stats.Comparison]:
    """Each method against its backbone's baseline, one family (pipeline/report/stats.py
    ``holm_comparisons``): Welch's p on per-seed mean env return, Holm-corrected across every comparison."""
    pairs = {}
    for method in names:
        base = plain_of(method)
        if base is not None and base != method and method in scores and base in scores and len(scores[base]) >= 2:
            pairs[method] = (base, scores[method], scores[base])
    return stats.holm_comparisons(pairs)


def teacher_comparison(scores: dict[str, list[float]], references: list[dict]) -> stats.Comparison | None:
    """The second family: the method with the highest mean env return against the normaliser's top anchor (the
    rules teacher via its labels where evaluated, else on every state), its per-seed returns when it has a
    run per seed, its one value otherwise; None without that reference."""
    top = norm_top(references)
    row = next((r for r in references if r["policy"] == top), None)
    if row is None:
        return None
    values = row.get("seed_returns") or [row["env_return"]]
    guided = {m: v for m, v in scores.items() if plain_of(m) not in (None, m)}  # the baselines are not candidates
    return stats.best_against(guided, top, values if len(values) > 1 else values[0])


def normalisation_anchors(references: list[dict]) -> tuple[float | None, float | None]:
    """always-SLOWER's and the top anchor's env return on the experiment's seeds (None if not evaluated): the
    rules teacher via its labels where evaluated, else the rules teacher on every state (``norm_top``)."""
    return anchors([{"policy": r["policy"], "mean_return": r["env_return"]} for r in references])


def baselines(data: dict) -> dict[str, dict | None]:
    """Method -> the row of its backbone's baseline (None where the grid has none)."""
    by_name = {m["method"]: m for m in data["methods"]}
    return {m["method"]: by_name.get(plain_of(m["method"])) for m in data["methods"]}


def guidance_settings(cells: list[dict]) -> dict[str, str]:
    """Guided method -> its weights as its default cells trained with (``beta_final 0``).

    A grid built over several commands can hold cells trained under different defaults;
    a weight whose cells disagree lists each value with its count of cells, so a mixed
    row cannot pass for a uniform one."""
    out = {}
    for method in sorted({c["method"] for c in cells if c["setting"] is None}, key=registry.rank):
        parts = registry.split_name(method)
        names = registry.METHODS[parts[0]].settings if parts else []
        mine = [c["config"]["training"] for c in cells if c["method"] == method and c["setting"] is None]
        texts = []
        for name in names:
            counts = Counter(f"{v:g}" if isinstance(v := training.get(name), (int, float)) else str(v)
                             for training in mine)
            texts.append(f"{name} " + (next(iter(counts)) if len(counts) == 1 else
                                       " / ".join(f"{v} ({n} cell{'s' if n > 1 else ''})" for v, n in counts.items())))
        if texts:
            out[method] = ", ".join(texts)
    return out


def road_progress(m: dict) -> float | None:
    """Distance travelled along the road / what the mean speed covers in the time survived (about 1 driving on).

    Discrete meta-actions keep the car on its lane; with ContinuousAction a policy can turn round
    or circle and still collect env return (highway-env pays survival and lane, and speed only
    along the heading): this ratio is what catches it.
    """
    covered = abs(m["mean_speed"]) * m["ss_mean"] / POLICY_FREQUENCY  # reversing gives a negative ratio
    return m["distance"] / covered if covered > 0 else None


def declared_seeds(protocol: dict) -> list[int] | None:
    """The training seeds a protocol declares: its run row's, else its file's when the file has the recorded digest."""
    if protocol.get("seeds"):
        return list(protocol["seeds"])
    try:
        p = protocols.load(protocol.get("file", ""))
    except BadInput:
        return None
    return list(p.seeds) if p.digest() == protocol.get("sha256") else None


def protocol_progress(data: dict) -> tuple[int, int] | None:
    """(training seeds with every method finished, seeds the protocol declares); None without a protocol."""
    protocol = (data.get("run") or {}).get("protocol")
    declared = declared_seeds(protocol) if protocol else None
    if not declared:
        return None
    return min((m["seeds"] for m in data.get("methods") or []), default=0), len(declared)


def pending_text(data: dict) -> str | None:
    """A protocol whose declared seeds are not all finished gets no verdict yet (reading verdicts as seeds
    arrive is optional stopping); None when the verdicts stand."""
    progress = protocol_progress(data)
    return f"pending ({progress[0]} of {progress[1]} declared seeds)" if progress and progress[0] < progress[1] else None
