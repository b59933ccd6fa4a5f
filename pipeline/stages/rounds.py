"""Labelling rounds (DAgger-style): label the states the *learner* visits, not only the baseline's.

The label cache helps only where it has labels, and a retrained policy drives into states
the baseline never saw. Round 0 is what ``llmppo rollout`` and ``llmppo label`` made.
Round r = 1, 2, ... then

1. retrains the method on the labels of rounds 0..r-1 only (``RetrainConfig.only_keys``),
   recording the hit rate its training saw: what this round's labels are measured by;
2. writes the states that training found no label for (the learner's own states, first
   occurrence per key) as a trajectory run of single steps;
3. rolls the retrained policy out for ``episodes`` episodes on seeds of its own
   (``labels.vocab.round_first_episode``: episodes r * 1000 + i of the rollout range);
4. labels only the keys no earlier round labelled (the label stage asks nothing twice),
   and records the round in the ``rounds`` table.

Resumable and idempotent: a recorded round with the same config is skipped, so re-running
costs no teacher call and no training; a killed round resumes (the model is reused when it
is up to date, parts already written are kept, labelled keys are not asked again). Round
r's training never sees labels of round r or later, so a resumed round trains exactly as
an uninterrupted one.

Under ``--sim envpool`` each round trains on EnvPool and rolls out on the exact core
(pipeline/stages/rollout.py ``roll_out_part``), so its trajectory rows are the exact core's.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace

import pyarrow.parquet as pq

from labels.store.connection import part_name
from labels.table import MISS_POLICIES
from labels.vocab import DEFAULT_GRANULARITY, ROUND_EPISODES, UNRECORDED_POLICY_OBS, round_first_episode
from pipeline import defaults, methods
from pipeline.infra.common import Artifacts, BadInput, check_env_and_sim, check_positive, config_hash
from pipeline.records import Store
from labels.teachers import degraded
from pipeline.stages import degrade
from pipeline.stages.label import LabelConfig
from pipeline.stages.label import run as label_run
from pipeline.stages.retrain import RetrainConfig, load_labels, train
from pipeline.stages.rollout import RolloutConfig, roll_out_policy, write_states
from trainer.algos.registry import load_model
from trainer.envs.factory import (
    DEFAULT_ENV,
    DEFAULT_POLICY_OBS,
    DEFAULT_SIM,
    EPISODE_STEPS,
    policy_obs_identity,
    sim_identity,
)


class RoundIncomplete(RuntimeError):
    """A round could not label every new key (teacher calls failed): nothing is recorded, exit 1."""


@dataclass
class RoundsConfig:
    """Settings of the labelling rounds."""

    home: str = defaults.HOME
    rounds: int = defaults.ROUNDS
    """Rounds after round 0 (the rollout stage's states)."""
    method: str = "il"
    """The method retrained (and rolled out) each round; its label tasks are the ones asked."""
    env_id: str = DEFAULT_ENV
    timesteps: int = defaults.TIMESTEPS
    seed: int = 0
    max_steps: int = EPISODE_STEPS
    episodes: int = defaults.ROLLOUT_EPISODES
    """Episodes of the retrained policy rolled out per round."""
    teacher: str = "rules"
    """The embedded rules teacher, http:<model> (the server at ``base_url``, key from LLMPPO_API_KEY), or a
    teacher of declared quality made from one of them (``noisy:rules@0.80``): each round asks its source for
    the new keys, then derives it again (pipeline/stages/degrade.py)."""
    base_url: str | None = None
    """The http teacher's server (default: labels.teachers.http's)."""
    granularity: str = DEFAULT_GRANULARITY
    on_miss: str = MISS_POLICIES[0]
    """The retrainings' miss policy (RetrainConfig.on_miss)."""
    training_misses: bool = True
    """Also label the states each round's training found no label for (not only its rollout's)."""
    name: str | None = None
    """Series name (the ``rounds.series`` column); default ``<method>-<granularity>-s<seed>``
    (``<method>-<algo>-<granularity>-s<seed>`` off PPO)."""
    sim: str = DEFAULT_SIM
    """What the rounds train on: fast, stock, or envpool (part of the identity); every rollout runs on the exact
    core (``exact_sim``)."""
    policy_obs: str = DEFAULT_POLICY_OBS
    """What the learner sees (RetrainConfig.policy_obs); part of the identity when not kinematics."""
    algo: str = methods.DEFAULT_ALGO
    """The backbone retrained and rolled out (ppo, dqn, sac): a SAC learner visits other states than
    PPO's, so its labels come from its own rounds (results/coverage_sac.json)."""
    data_seed: int | None = None
    """A protocol's training seed with data of its own: every round rolls out on ``data_range(data_seed)``."""
    base_run: str | None = None
    """Round 0: exactly this trajectory run (a protocol seed's own rollout, complete); None: every run the
    rollout stage wrote, a protocol seed's own rollouts excepted."""

    @property
    def asked(self) -> str:
        """The teacher a round asks: ``teacher``, or a derived teacher's source."""
        parsed = degraded.parse_name(self.teacher)
        return parsed[1] if parsed else self.teacher

    @property
    def series(self) -> str:
        seen = "" if self.policy_obs == UNRECORDED_POLICY_OBS else f"-{self.policy_obs}"  # the names series had before
        return self.name or f"{methods.model_name(self.method, self.algo)}-{self.granularity}{seen}-s{self.seed}"

    def validate(self) -> None:
        spec = methods.get(self.method)
        if not spec.uses_labels:
            raise BadInput(f"method {self.method!r} uses no labels; rounds need a guided method "
                           f"({', '.join(m for m in methods.METHODS if methods.METHODS[m].uses_labels)})")
        for n in ("rounds", "timesteps", "episodes"):
            check_positive(n, getattr(self, n))
        spec.check_algo(self.algo)  # before the action type is looked up
        check_env_and_sim(self.env_id, self.sim, trains=methods.ALGOS[self.algo].actions, max_steps=self.max_steps)
        if self.episodes > ROUND_EPISODES:
            raise BadInput(f"episodes must be at most {ROUND_EPISODES} per round (each round has its own seeds)")
        try:
            round_first_episode(self.rounds)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        if not asked_teacher(self.asked):
            raise BadInput(f"unknown teacher {self.teacher!r}; use rules, http:<model>, or a derived teacher of one "
                           "of them (noisy:rules@0.80, biased:rules:SLOWER@0.50)")
        if not self.series.replace("-", "").replace("_", "").isalnum():
            raise BadInput(f"bad series name {self.series!r}: use letters, digits, - and _")
        self.retrain_config(1, frozenset()).validate()

    def identity(self) -> dict:
        """What makes a recorded round reusable: not where it is stored, nor an exact simulator (fast and stock
        train the same weights); EnvPool is part of it (``sim_identity``)."""
        out = {k: getattr(self, k) for k in ("method", "env_id", "timesteps", "seed", "max_steps",
                                              "episodes", "teacher", "granularity", "on_miss", "training_misses")}
        out = out | methods.algo_identity(self.algo) | policy_obs_identity(self.policy_obs, self.granularity)
        out = out | {k: getattr(self, k) for k in ("data_seed", "base_run") if getattr(self, k) is not None}
        return out | sim_identity(self.sim)

    def retrain_config(self, round_no: int, keys: frozenset[str], data_runs: frozenset[str] | None = None) -> RetrainConfig:
        """Round ``round_no``'s training: on the labels of ``keys`` (and, for bc, the steps of ``data_runs``:
        DAgger's aggregate of the rollout's and the earlier rounds' states)."""
        return RetrainConfig(data_runs=data_runs, home=self.home, method=self.method, env_id=self.env_id, timesteps=self.timesteps,
                             seed=self.seed, max_steps=self.max_steps, teacher=self.teacher,
                             granularity=self.granularity, sim=self.sim, on_miss=self.on_miss, algo=self.algo,
                             name=f"rounds/{self.series}/r{round_no}", only_keys=keys, policy_obs=self.policy_obs)


def asked_teacher(name: str) -> bool:
    """Whether rounds can ask ``name`` for new keys: the rules or an http teacher."""
    return name == "rules" or (name.startswith("http:") and len(name) > 5)


def trajectory_runs(art: Artifacts) -> list[dict]:
    """Every trajectory run: its metadata (``policy``, ``round``, ``series`` where rounds wrote it) and keys."""
    out = []
    for run_id, parts in art.trajectory_runs():
        schema = pq.read_schema(parts[0])
        meta = {k.decode(): json.loads(v) for k, v in (schema.metadata or {}).items() if k != b"ARROW:schema"}
        keys = set()
        for p in parts:
            keys.update(pq.read_table(p, columns=["state_key"]).column("state_key").to_pylist())
        out.append({"run_id": run_id, "meta": meta, "keys": keys})
    return out


def is_round_zero(run: dict, base_run: str | None = None) -> bool:
    """Whether a trajectory run is round 0: ``base_run`` itself where given, else any run the rollout stage
    wrote that is no labelling round's and no protocol seed's own (those belong to their protocol's cells)."""
    if base_run is not None:
        return run["run_id"] == base_run
    return "round" not in run["meta"] and "data_seed" not in run["meta"]


def runs_before(runs: list[dict], series: str, round_no: int, config_id: str | None = None,
                base_run: str | None = None) -> list[dict]:
    """Round 0 (``is_round_zero``) and this series' rounds before ``round_no`` that ran with this config
    (``config_id``; a series re-run with other settings ignores its old runs)."""
    return [r for r in runs if is_round_zero(r, base_run) or (
        r["meta"].get("series") == series and r["meta"]["round"] < round_no
        and (config_id is None or r["meta"].get("config_id") == config_id))]


def keys_before(runs: list[dict], series: str, round_no: int, config_id: str | None = None) -> set[str]:
    """The keys of ``runs_before``: what a round's training may have labels for."""
    return set().union(*(r["keys"] for r in runs_before(runs, series, round_no, config_id)))


def new_key_calls(art: Artifacts, teacher: str, tasks: list[str], keys: set[str]) -> int:
    """Teacher calls stored for these keys and tasks (prefer calls are ``prefer:<preference>``): what the
    round's new keys cost, whichever run asked them (a resumed round counts its earlier attempt too)."""
    if not keys:
        return 0
    with Store(art.store, read_only=True) as store:
        return store.con.execute(
            "SELECT count(*) FROM teacher_calls WHERE teacher = ? AND list_contains(?, state_key) "
            "AND list_contains(?, split_part(task, ':', 1))", [teacher, sorted(keys), list(tasks)]).fetchone()[0]


def _label(cfg: RoundsConfig, log) -> dict:
    """Ask the teacher (a derived teacher's source) for the keys no round has labels of; derive a derived one again."""
    rc = cfg.retrain_config(1, frozenset())
    asked = cfg.asked
    lc = LabelConfig(home=cfg.home, teacher="http" if asked.startswith("http:") else asked,
                     for_methods=[rc.method], preferences=[rc.preference])  # ELLM's suggestions everywhere
    with Store(Artifacts(cfg.home).store, read_only=True) as store:
        kept = store.label_settings(asked)  # the gate, k and preferences of the labels this round extends
    if kept:
        lc.gate, lc.k = kept.get("gate", lc.gate), kept.get("k", lc.k)
        lc.preferences = list(dict.fromkeys([*kept.get("preferences", []), rc.preference]))
    if asked.startswith("http:"):
        lc.http = replace(lc.http, model=asked.removeprefix("http:"), **({"base_url": cfg.base_url} if cfg.base_url else {}))
    summary = label_run(lc, log=log)
    if summary.get("complete") is False:
        raise RoundIncomplete("rounds: some labels are missing (teacher calls failed); fix the teacher and run "
                              "`llmppo rounds` again: the round resumes where it stopped")
    if asked != cfg.teacher:
        degrade.derive_named(cfg.home, cfg.teacher, log=log)
    return summary


def config_id_of(cfg: RoundsConfig) -> str:
    """The id a series' runs carry for this config (a series re-run with other settings ignores its old runs)."""
    return config_hash(cfg.identity())


def run_round(cfg: RoundsConfig, round_no: int, log=print) -> dict:
    """One round: retrain on earlier rounds' labels, write its misses, roll out, label the new keys."""

    art = Artifacts(cfg.home)
    runs = trajectory_runs(art)
    config_id = config_id_of(cfg)
    before = runs_before(runs, cfg.series, round_no, config_id, cfg.base_run)
    allowed = set().union(*(r["keys"] for r in before))
    rc = cfg.retrain_config(round_no, frozenset(allowed), frozenset(r["run_id"] for r in before))
    labels = load_labels(rc, art)
    misses_run = "rounds-" + config_hash({"series": cfg.series, "round": round_no, "config": cfg.identity(),
                                          "kind": "training-misses"})
    misses_part = art.run_dir(misses_run) / part_name(0)
    extra = {"round": round_no, "series": cfg.series, "config_id": config_id}
    rollout_cfg = RolloutConfig(home=cfg.home, env_id=cfg.env_id, timesteps=cfg.timesteps, episodes=cfg.episodes,
                                seed=cfg.seed, max_steps=cfg.max_steps, granularity=cfg.granularity, sim=cfg.sim,
                                policy_obs=cfg.policy_obs, data_seed=cfg.data_seed)
    # the misses are the training's by-product: when a killed round left the model but not them, train again
    force = cfg.training_misses and not misses_part.exists()
    result = train(replace(rc, force=force), log=log, labels=labels)
    card = result["card"]
    if cfg.training_misses and not misses_part.exists():
        write_states(result["missed_states"], misses_run, rollout_cfg, art,
                     {"policy": rc.model_name, "kind": "training-misses", **extra})
    model = load_model(cfg.algo, str(art.model(rc.model_name)))
    rollout = roll_out_policy(model, card["weights_sha256"], rc.model_name, rollout_cfg, art,
                              first_episode=round_first_episode(round_no), extra={"kind": "rollout", **extra},
                              log=log)
    _label(cfg, log)
    runs = trajectory_runs(art)
    rollout_keys = next(r["keys"] for r in runs if r["run_id"] == rollout["run_id"])
    round_keys = set(rollout_keys)
    if cfg.training_misses:
        round_keys |= next(r["keys"] for r in runs if r["run_id"] == misses_run)
    g = card["guidance"]
    return {
        "series": cfg.series, "round": round_no, "policy": rc.model_name, "method": cfg.method,
        "granularity": cfg.granularity, "on_miss": cfg.on_miss, "config": cfg.identity(),
        "labelled_keys": max(card["labels_loaded"].values()),
        "train_hits": sum(g["hits"].values()), "train_nearest": sum((g.get("nearest") or {}).values()),
        "train_misses": sum(g["misses"].values()), "train_keys_seen": g.get("distinct_keys_seen") or 0,
        "rollout_run_id": rollout["run_id"], "rollout_keys": len(rollout_keys),
        "new_keys": len(round_keys - allowed),
        "teacher_calls": new_key_calls(art, cfg.asked, list(rc.label_tasks), round_keys - allowed),
    }


def hit_rate(row: dict) -> float:
    """Exact hits per lookup in the round's training (nearest hits are not hits)."""
    lookups = row["train_hits"] + row["train_nearest"] + row["train_misses"]
    return row["train_hits"] / lookups if lookups else float("nan")


def describe(row: dict) -> str:
    near = f", {100 * row['train_nearest'] / max(row['train_hits'] + row['train_nearest'] + row['train_misses'], 1):.1f}% nearest" if row["train_nearest"] else ""
    lookups = row["train_hits"] + row["train_nearest"] + row["train_misses"]
    seen = (f"hit rate {100 * hit_rate(row):.1f}%{near} over {row['train_keys_seen']} keys seen" if lookups
            else "cloned, no env step")  # bc: no lookups in training
    return (f"round {row['round']}: trained {row['policy']} on {row['labelled_keys']} labelled keys, {seen}; its rollout had "
            f"{row['rollout_keys']} keys; {row['new_keys']} new keys, {row['teacher_calls']} teacher calls")


def run(cfg: RoundsConfig, log=print) -> list[dict]:
    """Every round not yet recorded with this config, in order; returns all rounds' rows."""
    cfg.validate()
    art = Artifacts(cfg.home)
    if not art.store.exists():
        raise BadInput(f"no label store at {art.store}; run `llmppo rollout` and `llmppo label` first")
    if cfg.asked != cfg.teacher:  # round 1 trains on the derived teacher's labels of round 0's keys
        degrade.derive_named(cfg.home, cfg.teacher, log=log)
    with Store(art.store, read_only=True) as store:  # read-only does not migrate: a store older than
        recorded = store.rounds(cfg.series) if store.schema_version() >= 7 else {}  # rounds has none yet
    rows = []
    started = time.time()
    for r in range(1, cfg.rounds + 1):
        row = recorded.get(r)
        if row and row["config"] == cfg.identity():
            log(f"rounds {cfg.series}: round {r} is recorded; skipped")
        else:
            log(f"rounds {cfg.series}: round {r} of {cfg.rounds}")
            row = run_round(cfg, r, log)
            with Store(art.store) as store:
                store.record_round(row)
        rows.append(row)
        log(f"rounds {cfg.series}: {describe(row)}")
    log(f"rounds {cfg.series}: {cfg.rounds} rounds in {time.time() - started:.0f} s; "
        f"`llmppo sql \"SELECT * FROM rounds\"` shows them")
    return rows
