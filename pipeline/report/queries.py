"""The SQL ``llmppo report`` runs, and prints at the end of the report so that ``llmppo sql`` gives the
same numbers: the one SQL surface of the report stage (the label store in labels/ knows none of it)."""

from __future__ import annotations

from labels.store.connection import _sql_str as _q
from pipeline.records import Stage, Store
from pipeline.records.results import PIPELINE_RUNS
from pipeline.records.schema import ACTION_COUNT_COLUMNS


def fetch_rows(store: Store, sql: str) -> list[dict]:
    """The rows of ``sql`` as dicts, by column name."""
    names, rows = store.query(sql)
    return [dict(zip(names, r)) for r in rows]


_EPISODE_METRICS = """count(*) AS episodes, min(e.survival_steps) AS ss_min, avg(e.survival_steps) AS ss_mean,
       100 * avg(CASE WHEN e.crashed THEN 0 ELSE 1 END) AS sr, avg(e.mean_speed) AS mean_speed,
       avg(e.total_reward) AS env_return, avg(e.distance) AS distance, """ + ", ".join(
    f"sum(e.{c}) AS {c}" for c in ACTION_COUNT_COLUMNS)


def cells_sql(experiment: str, has_env_steps: bool = True) -> str:
    """Per cell: the final evaluation's env return, SR%, speed, distance, SS_min, SS_mean, action counts,
    and the env steps it cost in total (NULL for cells recorded before migration 10)."""
    env_steps = "c.env_steps" if has_env_steps else "NULL::BIGINT AS env_steps"
    return f"""SELECT c.cell, c.method, c.seed, c.setting, c.value, c.env_id, c.timesteps, c.teacher, {env_steps},
       {_EPISODE_METRICS}
FROM experiment_cells c JOIN evaluations e ON e.run_id = c.eval_run_id AND e.policy = c.model
WHERE c.experiment = {_q(experiment)}
GROUP BY ALL ORDER BY c.method, c.setting NULLS FIRST, c.value, c.seed"""


def methods_sql(experiment: str, has_env_steps: bool = True) -> str:
    """Per method (default settings): mean and sample std over training seeds."""
    stats = ", ".join(f"avg({m}) AS {m}, stddev_samp({m}) AS {m}_std"
                      for m in ("env_return", "sr", "mean_speed", "distance", "ss_min", "ss_mean"))
    counts = ", ".join(f"sum({c}) AS {c}" for c in ACTION_COUNT_COLUMNS)
    return f"""WITH cell AS ({cells_sql(experiment, has_env_steps)})
SELECT method, any_value(env_id) AS env_id, any_value(timesteps) AS timesteps, any_value(teacher) AS teacher,
       avg(env_steps) AS env_steps,
       count(*) AS seeds, any_value(episodes) AS episodes, {stats}, {counts}
FROM cell WHERE setting IS NULL GROUP BY method"""


def reference_run_ids(references: dict[str, str | list[str]]) -> list[str]:
    """Every evaluation run id of an experiment's ``references`` (policy -> a run id, or a list of them: one
    per training seed, such as the rules teacher via each seed's own labels), in order, each once."""
    ids = [i for v in references.values() for i in ([v] if isinstance(v, str) else v)]
    return list(dict.fromkeys(ids))


def references_sql(run_ids: dict[str, str | list[str]]) -> str:
    """The teachers and reference drivers the experiment evaluated on the same seeds, per evaluation run: a
    reference with a list of run ids is the mean over its runs in the report (collect.py ``aggregate_references``)."""
    ids = ", ".join(_q(r) for r in reference_run_ids(run_ids)) or "NULL"
    return f"""SELECT e.run_id, e.policy, {_EPISODE_METRICS}
FROM evaluations e WHERE e.run_id IN ({ids}) GROUP BY ALL ORDER BY env_return DESC"""


EVALUATION_COLUMNS_SQL = ("SELECT column_name FROM information_schema.columns "
                          "WHERE table_schema = 'main' AND table_name = 'evaluations'")
"""The columns of ``evaluations`` in this store (a read-only open does not migrate an older one)."""


def curves_sql(experiment: str) -> str:
    return f"""SELECT c.method, c.seed, l.timesteps, l.sr, l.ss_mean, l.mean_speed, l.mean_return, l.episodes
FROM learning_curves l JOIN experiment_cells c USING (experiment, cell)
WHERE l.experiment = {_q(experiment)} AND c.setting IS NULL ORDER BY c.method, c.seed, l.timesteps"""


def coverage_sql(experiment: str, has_gated: bool = True) -> str:
    """Per guided method: label lookups in training over all seeds, exact hits and nearest hits apart.

    ``has_gated``: False for a store read (read-only, so not migrated) from before migration 9,
    whose cells have no ``label_gated``; its share then reads as not recorded.
    """
    gated = "label_gated" if has_gated else "NULL::BIGINT"
    return f"""SELECT method, count(*) AS cells, count(label_hits) AS cells_counted,
       sum(label_hits) AS hits, sum(label_nearest) AS nearest, sum(label_misses) AS misses,
       100.0 * sum(label_hits) / nullif(sum(label_hits + label_nearest + label_misses), 0) AS hit_rate,
       100.0 * sum(label_nearest) / nullif(sum(label_hits + label_nearest + label_misses), 0) AS nearest_rate,
       count({gated}) AS cells_gated_counted, sum({gated}) AS gated,
       100.0 * sum({gated}) / nullif(sum(label_hits + label_nearest + label_misses + {gated}), 0) AS gated_share
FROM experiment_cells WHERE experiment = {_q(experiment)} AND teacher IS NOT NULL AND setting IS NULL
GROUP BY method ORDER BY method"""


ROUNDS_SQL = """SELECT series, round, policy, granularity, on_miss, labelled_keys,
       100.0 * train_hits / nullif(train_hits + train_nearest + train_misses, 0) AS hit_rate,
       100.0 * train_nearest / nullif(train_hits + train_nearest + train_misses, 0) AS nearest_rate,
       train_keys_seen, rollout_keys, new_keys, teacher_calls
FROM rounds ORDER BY series, round"""
"""Labelling rounds (``llmppo rounds``): the hit rate of each round's training, its new keys and teacher calls."""

TEACHER_SQL = """SELECT teacher, task, count(*) AS calls, count(*) FILTER (WHERE status = 'ok') AS ok,
       coalesce(sum(prompt_tokens), 0) AS prompt_tokens, coalesce(sum(completion_tokens), 0) AS completion_tokens
FROM teacher_calls GROUP BY ALL ORDER BY teacher, task"""
TEACHER_STATES_SQL = """SELECT c.teacher, c.task, s.caption, s.features::VARCHAR AS features, count(*) AS calls, count(*) FILTER (WHERE c.status = 'ok') AS ok,
       coalesce(sum(c.prompt_tokens), 0) AS prompt_tokens, coalesce(sum(c.completion_tokens), 0) AS completion_tokens
FROM teacher_calls c JOIN states s USING (state_key)
WHERE c.task = 'suggest' OR c.task LIKE 'prefer:%' GROUP BY ALL ORDER BY ALL"""
"""PRLL's tasks per state caption: the report counts a gated method's calls inside its gate only."""
RETRAIN_CALLS_SQL = f"SELECT coalesce(sum(teacher_calls), 0) FROM runs WHERE stage IN ('{Stage.RETRAIN}', '{Stage.EXPERIMENT}')"


def experiment_run_sql(experiment: str) -> str:
    """The config of an experiment's latest run (its command line, its reference run ids)."""
    return (f"SELECT config FROM runs WHERE stage = '{Stage.EXPERIMENT}' AND config->>'name' = {_q(experiment)} "
            "ORDER BY finished_at DESC LIMIT 1")


def experiment_runs_sql(experiment: str) -> str:
    """The configs of every run of an experiment, oldest first (a grid built up over several commands)."""
    return (f"SELECT config FROM runs WHERE stage = '{Stage.EXPERIMENT}' AND config->>'name' = {_q(experiment)} "
            "ORDER BY finished_at")


PIPELINE_RUNS_SQL = f"SELECT stage, config FROM runs WHERE {PIPELINE_RUNS} ORDER BY started_at"
"""The rollout and label runs behind the store's trajectories and labels (``PIPELINE_RUNS``: which runs a results
file carries), oldest first: the report names their commands."""


_SLOTS = {
    "lane": r"regexp_extract(s.caption, 'You are in the (.*?) of [0-9]+ lanes', 1)",
    "speed": r"regexp_extract(s.caption, 'driving at an? ([a-z]+) speed', 1)",
    "changing lanes": r"CASE WHEN s.caption LIKE '%speed, changing lanes.%' THEN 'yes' ELSE 'no' END",
    "ahead": r"regexp_extract(s.caption, 'In your lane ([^.]*)\.', 1)",
    "left": r"regexp_extract(s.caption, 'To your left ([^.]*)\.', 1)",
    "right": r"regexp_extract(s.caption, 'To your right ([^.]*)\.', 1)",
}
"""The caption's slots, read off the caption in the captioner's own words (coarse granularity)."""


def teacher_agreement_sql(teacher: str, prompt_version: str, reference: str, reference_version: str) -> str:
    """Per caption slot and value: states both teachers labelled, and how often their expert actions agree."""
    parts = " UNION ALL ".join(f"SELECT {_q(name)} AS slot, {expr} AS value, a.action AS action, b.action AS ref "
                               f"FROM pair a JOIN states s USING (state_key) JOIN ref b USING (state_key)"
                               for name, expr in {"all states": "'all'", **_SLOTS}.items())
    return f"""WITH pair AS (SELECT state_key, action FROM expert_actions
              WHERE teacher = {_q(teacher)} AND prompt_version = {_q(prompt_version)}),
ref AS (SELECT state_key, action FROM expert_actions
        WHERE teacher = {_q(reference)} AND prompt_version = {_q(reference_version)})
SELECT slot, value, count(*) AS states, 100 * avg(CASE WHEN action = ref THEN 1 ELSE 0 END) AS agreement,
       mode(action) AS usual_action, mode(ref) AS usual_reference_action
FROM ({parts}) GROUP BY slot, value ORDER BY slot <> 'all states', slot, states DESC, value"""


def teacher_throughput_sql(teacher: str) -> str:
    """Per prompt version and task: calls, how many failed and why, tokens, and the rates at the server's latency.

    The rates divide by the summed latency of the calls that have one (a batch import has none):
    the labelling time of one request at a time, as the llama.cpp recipe runs it (retries' backoff
    included)."""
    timed = "FILTER (WHERE latency_ms > 0)"
    seconds = f"(nullif(sum(latency_ms) {timed}, 0) / 1000)"
    return f"""SELECT prompt_version, split_part(task, ':', 1) AS task, count(*) AS calls,
       count(*) FILTER (WHERE status = 'ok') AS ok,
       string_agg(DISTINCT reason, ', ') FILTER (WHERE status = 'failed') AS failed_because,
       coalesce(sum(prompt_tokens), 0) AS prompt_tokens, coalesce(sum(completion_tokens), 0) AS completion_tokens,
       median(latency_ms) {timed} AS median_ms, count(*) {timed} / {seconds} AS calls_per_s,
       coalesce(sum(completion_tokens) {timed}, 0) / {seconds} AS completion_tokens_per_s,
       (coalesce(sum(prompt_tokens) {timed}, 0) + coalesce(sum(completion_tokens) {timed}, 0)) / {seconds} AS tokens_per_s
FROM teacher_calls WHERE teacher = {_q(teacher)} GROUP BY ALL ORDER BY prompt_version, task"""
