"""The queries ``llmppo report`` runs, and prints at the end of the report so that
``llmppo sql`` gives the same numbers: the one SQL surface of the report stage."""

from __future__ import annotations

from labels.store.connection import _sql_str as _q
from labels.store.schema import ACTION_COUNT_COLUMNS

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


def references_sql(run_ids: dict[str, str]) -> str:
    """The teachers and reference drivers the experiment evaluated on the same seeds."""
    ids = ", ".join(_q(r) for r in run_ids.values()) or "NULL"
    return f"""SELECT e.policy, {_EPISODE_METRICS}
FROM evaluations e WHERE e.run_id IN ({ids}) GROUP BY ALL ORDER BY env_return DESC"""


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
TEACHER_STATES_SQL = """SELECT c.teacher, c.task, s.caption, count(*) AS calls, count(*) FILTER (WHERE c.status = 'ok') AS ok,
       coalesce(sum(c.prompt_tokens), 0) AS prompt_tokens, coalesce(sum(c.completion_tokens), 0) AS completion_tokens
FROM teacher_calls c JOIN states s USING (state_key)
WHERE c.task = 'suggest' OR c.task LIKE 'prefer:%' GROUP BY ALL ORDER BY ALL"""
"""PRLL's tasks per state caption: the report counts a gated method's calls inside its gate only."""
RETRAIN_CALLS_SQL = "SELECT coalesce(sum(teacher_calls), 0) FROM runs WHERE stage IN ('retrain', 'experiment')"


def experiment_run_sql(experiment: str) -> str:
    """The config of an experiment's latest run (its command line, its reference run ids)."""
    return (f"SELECT config FROM runs WHERE stage = 'experiment' AND config->>'name' = {_q(experiment)} "
            "ORDER BY finished_at DESC LIMIT 1")


def experiment_runs_sql(experiment: str) -> str:
    """The configs of every run of an experiment, oldest first (a grid built up over several commands)."""
    return (f"SELECT config FROM runs WHERE stage = 'experiment' AND config->>'name' = {_q(experiment)} "
            "ORDER BY finished_at")


PIPELINE_RUNS_SQL = ("SELECT stage, config FROM runs WHERE stage IN ('rollout', 'label') AND status = 'ok' "
                     "ORDER BY started_at")
