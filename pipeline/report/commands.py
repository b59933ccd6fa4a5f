"""The command lines behind a report's numbers, from the configs its runs recorded in ``runs``."""

from __future__ import annotations

import json

from labels.teachers.prompts import DEFAULT_PROMPT_SET
from labels.vocab import DEFAULT_POLICY_OBS, PPO, UNRECORDED_POLICY_OBS
from pipeline import cards, defaults
from pipeline import methods as registry
from pipeline.records import Stage, Store
from pipeline.report.queries import PIPELINE_RUNS_SQL


def experiment_commands(runs: list[dict]) -> list[str]:
    """One command line per run that added something: a run whose methods and seeds a later run
    with otherwise equal settings covers is left out (re-running a grid repeats no cell)."""
    def settings(r):
        return {k: v for k, v in r.items() if k not in ("methods", "seeds", "references", "jobs", "backend",
                                                         "cells", "ran")}

    kept = [r for i, r in enumerate(runs)
            if not any(settings(later) == settings(r) and set(r["methods"]) <= set(later["methods"])
                       and set(r["seeds"]) <= set(later["seeds"]) for later in runs[i + 1:])]
    return list(dict.fromkeys(filter(None, map(experiment_command, kept))))


def pipeline_commands(store: Store, teachers: set[str] | None = None) -> list[str]:
    """The rollout and label commands behind the store's trajectories and labels (from ``runs``); with
    ``teachers``, only the label commands of those teachers (a declared protocol rolls out and labels its
    seeds itself: what it needs from outside is the labels of the teachers it places on its curve)."""
    commands: list[str] = []
    _, rows = store.query(PIPELINE_RUNS_SQL)
    for stage, config in rows:
        c = json.loads(config)
        if teachers is not None and (stage == Stage.ROLLOUT or label_teacher(c) not in teachers):
            continue
        cmd = _rollout_command(c) if stage == Stage.ROLLOUT else _label_command(c)
        if cmd is not None and cmd not in commands:
            commands.append(cmd)
    return commands


def _rollout_command(c: dict) -> str | None:
    """None for a protocol seed's own rollout: ``llmppo experiment --protocol`` makes it."""
    if c.get("data_seed") is not None:
        return None
    seen = c.get("policy_obs", UNRECORDED_POLICY_OBS)
    return (f"llmppo rollout --env {c['env_id']} --timesteps {c['timesteps']} --episodes {c['episodes']} "
            f"--seed {c['seed']} --granularity {c['granularity']}"
            + (f" --policy-obs {seen}" if seen != DEFAULT_POLICY_OBS else "")
            + n_envs_option(cards.recorded(c, "n_envs"), [PPO]))  # the rollout's baseline is PPO


def label_teacher(c: dict) -> str:
    """The teacher name a label run stored its labels under, as every label, shuffle and degrade run records it."""
    return c.get("teacher_name", "")


def _label_command(c: dict) -> str | None:
    """None for a run that stored no labels of its own (a dry run, a batch export)."""
    if c.get("dry_run") or c.get("export_batch"):
        return None
    if c.get("command"):  # a run that records its own command line (a degraded teacher)
        return c["command"]
    asked = f"--for {','.join(c['for_methods'])}" if c.get("for_methods") else f"--tasks {','.join(c['tasks'])}"
    http = c.get("http") or {}
    server = (f" --model {http['model']} --prompts {http.get('prompts', DEFAULT_PROMPT_SET)}"
              if c["teacher"] == "http" else "")
    return (f"llmppo label --teacher shuffled --from {c['source']}" if c.get("source")
            else f"llmppo label --teacher {c['teacher']}{server} {asked}")


def n_envs_option(used: int | dict[str, int], algos: list[str]) -> str:
    """``--n-envs N`` where a run's trainings (on backbones ``algos``; ``used``: one number, or one per
    backbone) did not train on their backbones' defaults of today; a run whose backbones trained on
    different numbers that are not today's defaults cannot be one option, and says so instead."""
    by_algo = used if isinstance(used, dict) else {a: used for a in algos}
    if all(defaults.N_ENVS[a] == n for a, n in by_algo.items()):
        return ""
    if len(set(by_algo.values())) == 1:
        return f" --n-envs {next(iter(by_algo.values()))}"
    return " (n_envs per backbone: " + ", ".join(f"{a} {n}" for a, n in by_algo.items()) + ")"


def experiment_command(run: dict | None) -> str | None:
    """The ``llmppo experiment`` command line of one recorded run (None for no run)."""
    if not run:
        return None
    if run.get("protocol"):  # a declared protocol: its file is the whole grid
        return f"llmppo experiment --protocol {run['protocol']['file']}"
    sweeps = " ".join(f"--sweep {k}={','.join(f'{v:g}' for v in vs)}" for k, vs in run.get("sweeps", {}).items())
    seeds = f" --eval-seeds {run['eval_seeds']}" if run.get("eval_seeds", "evaluation") != "evaluation" else ""
    algos = f" --algos {','.join(run['algos'])}" if run.get("algos") else ""
    seen = run.get("policy_obs", UNRECORDED_POLICY_OBS)
    algos += f" --policy-obs {seen}" if seen != DEFAULT_POLICY_OBS else ""
    algos += f" --teacher {run['teacher']}" if run.get("teacher", "rules") != "rules" else ""
    algos += n_envs_option(cards.recorded(run, "n_envs"), run.get("algos") or [registry.DEFAULT_ALGO])
    return (f"llmppo experiment --name {run['name']} --methods {','.join(run['methods'])}{algos}{seeds} "
            f"--seeds {','.join(map(str, run['seeds']))} --env {run['env_id']} --timesteps {run['timesteps']} "
            f"--eval-episodes {run['eval_episodes']} --curve-every {run['curve']['every']} "
            f"--curve-episodes {run['curve']['episodes']} {sweeps}".rstrip())
