"""Stage 4, evaluate: every policy on the same fixed seeds, with what a braking policy cannot game.

Policies: the PPO models under ``models/`` (baseline, il, rs, ...), the rules teacher on every
state (``teacher:rules``), each stored teacher followed through its labels (``teacher:rules@labels``,
``teacher:http:...``) and the reference drivers (``ref:always-slower``, ``ref:always-idle``,
``ref:random``; ``ref:planner``, the look-ahead ceiling, on request only). The references run every
time: on highway-v0 always-SLOWER scores SR 100% and SS_mean 30, so the paper's columns
alone would rank a brake pedal first. Every row also shows the env's own return (the
objective highway-env defines: speed, right lane, no crash), mean speed, distance and the
action mix; tables rank by env return.

Each (policy, identity, protocol) gets a run id; its episodes are stored in
``evaluations`` and never recomputed, so re-running only prints the table.
"""

from __future__ import annotations

import json
import tempfile
import time
from contextlib import closing
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from labels.caption.scene import Captioner, CaptionerConfig
from labels.store import StoreError, labels_digest
from labels.teachers.rules import RULES_VERSION
from labels.vocab import ACTION_NAMES, DEFAULT_GRANULARITY, EVAL_RANGES, PAPER_ENV, PROTOCOL_ONLY_RANGES, TEST
from pipeline import defaults, methods
from pipeline.infra import backends
from pipeline.infra.common import (
    Artifacts,
    BadInput,
    check_env_and_sim,
    check_positive,
    check_protocol,
    config_hash,
    model_identity,
)
from pipeline.records import Store
from pipeline.records.schema import ACTION_COUNT_COLUMNS
from trainer.algos.registry import load_model
from trainer.envs.factory import (
    DEFAULT_ENV,
    DEFAULT_SIM,
    EPISODE_STEPS,
    lanes_count,
    make_env,
    policy_captioner,
    policy_obs_of,
)
from trainer.eval.metrics import batch_size, run_episodes
from trainer.eval.planner import PLANNER_IDENTITY, LookAheadPlanner
from trainer.eval.policies import REFERENCE_POLICIES, LabelPolicy, RulesPolicy

TEACHER_PREFIX = "teacher:"
REFERENCE_PREFIX = "ref:"
RULES_TEACHER = "rules"
RULES_POLICY = TEACHER_PREFIX + RULES_TEACHER
"""The rules teacher on every state (``RulesPolicy``): it never misses."""
RULES_VIA_LABELS = RULES_POLICY + "@labels"
"""The rules teacher via its stored expert labels (``LabelPolicy``, IDLE on a miss): what a learner
that copies its labels could reach. Evaluated by default only where the store has rules expert labels."""
REFERENCES = [REFERENCE_PREFIX + name for name in REFERENCE_POLICIES]
"""The reference drivers every evaluate and experiment runs."""
PLANNER_POLICY = REFERENCE_PREFIX + "planner"
"""The 4-step look-ahead planner (trainer/eval/planner.py): a ceiling, minutes per 50 episodes."""
ON_REQUEST_REFERENCES = [PLANNER_POLICY]
"""References evaluated only when named (``llmppo evaluate --policy ref:planner``), never by default."""
PAPER_TABLE1 = {  # LLM-PPO Driver, Table 1 (highway-v0): SR %, SS_mean, SS_min
    "baseline": (70.0, 25.16, 2),
    "rs": (76.0, 27.22, 6),
    "il": (82.0, 27.85, 8),
}
REFERENCE_LABELS = {
    "ref:always-slower": "reference: always SLOWER",
    "ref:always-idle": "reference: always IDLE",
    "ref:random": "reference: uniform random",
    PLANNER_POLICY: "reference: 4-step look-ahead planner",
    RULES_POLICY: "rules teacher on every state",
    RULES_VIA_LABELS: "rules teacher via its labels",
}


def policy_label(policy: str) -> str:
    """A policy's row name in tables and figures."""
    if policy in REFERENCE_LABELS:
        return REFERENCE_LABELS[policy]
    if policy.startswith(TEACHER_PREFIX):
        return f"teacher {policy[len(TEACHER_PREFIX):]} via its labels"
    return methods.display(policy)


def is_reference(policy: str) -> bool:
    """References and teachers: the rows a trained policy is read against."""
    return policy.startswith((REFERENCE_PREFIX, TEACHER_PREFIX))


@dataclass
class EvaluateConfig:
    """Settings of the evaluate stage."""

    home: str = defaults.HOME
    env_id: str = DEFAULT_ENV
    episodes: int = defaults.EVAL_EPISODES
    """Evaluation episodes per policy, on the evaluation seeds 10000 + i (labels/vocab.py), the same for all."""
    max_steps: int = EPISODE_STEPS
    policies: list[str] = field(default_factory=list)
    """Policies: model names under models/, teacher:<name>, ref:<name>; default: every model, teacher and reference."""
    granularity: str = DEFAULT_GRANULARITY
    """Captioner granularity the teacher policies read."""
    sim: str = DEFAULT_SIM
    """Simulator: fast (exact fast core, the default) or stock (highway-env's own code); never a training-only
    one (envpool): evaluation always runs on the exact core, whatever a model was trained on.
    Both give the same trajectories, so the choice is not part of any run's identity."""
    references: bool = True
    """Evaluate the reference drivers and teachers too (the experiment stage turns this off per cell)."""
    seed_range: str = "evaluation"
    """evaluation (seeds 10000+i: the numbers to report), validation (30000+i: where settings are chosen)
    or test (50000+i: held out for a declared protocol's evaluations; refused without ``protocol``)."""
    protocol: str | None = None
    """The declared protocol this evaluation belongs to (its name), if any: only then may it use the test
    range. Not part of a run id: the seeds are, so a reference row on the test seeds serves every protocol."""

    @property
    def seeds(self):
        return EVAL_RANGES[self.seed_range]

    def validate(self) -> None:
        check_env_and_sim(self.env_id, self.sim)
        check_positive("episodes", self.episodes)
        check_protocol(self.max_steps, granularity=self.granularity)
        if self.seed_range not in EVAL_RANGES:
            raise BadInput(f"unknown seed range {self.seed_range!r}; use {' or '.join(EVAL_RANGES)}")
        if self.seed_range in PROTOCOL_ONLY_RANGES and not self.protocol:
            raise BadInput(f"the {self.seed_range} seeds {TEST.base}+i are held out for declared protocols; use "
                           "validation or evaluation, or `llmppo experiment --protocol FILE`")
        if self.episodes > self.seeds.size:
            raise BadInput(f"episodes must be at most {self.seeds.size} (the {self.seed_range} seed range)")

    @property
    def captioner(self) -> Captioner:
        return Captioner(CaptionerConfig(lanes_count(self.env_id), self.granularity))


def _expert_teachers(cfg: EvaluateConfig, art: Artifacts) -> list[str]:
    """Teachers with expert labels under this env's captioner (none without a readable store)."""
    if not art.store.exists():
        return []
    try:
        with Store(art.store, read_only=True) as store:
            return store.expert_teachers(cfg.captioner.version)
    except StoreError:
        return []


def store_teachers(cfg: EvaluateConfig, art: Artifacts) -> list[str]:
    """Teachers with expert labels under this env's captioner, besides the rules (always there)."""
    return [TEACHER_PREFIX + t for t in _expert_teachers(cfg, art) if t != RULES_TEACHER]


def teacher_policies(cfg: EvaluateConfig, art: Artifacts) -> list[str]:
    """The teachers evaluated by default: the rules on every state, the rules via their labels where the store
    has rules expert labels under this env's captioner, and every other stored teacher via its labels."""
    found = _expert_teachers(cfg, art)
    return ([RULES_POLICY] + ([RULES_VIA_LABELS] if RULES_TEACHER in found else [])
            + [TEACHER_PREFIX + t for t in found if t != RULES_TEACHER])


def discover_policies(cfg: EvaluateConfig, art: Artifacts) -> list[str]:
    if cfg.policies:
        known = set(REFERENCES) | set(ON_REQUEST_REFERENCES) | set(teacher_policies(cfg, art))
        for p in cfg.policies:
            if p.startswith((REFERENCE_PREFIX, TEACHER_PREFIX)):
                if p not in known:
                    raise BadInput(f"unknown policy {p!r}; references and teachers here: {', '.join(sorted(known))}")
            elif not art.model(p).exists():
                raise BadInput(f"no model {art.model(p)}; train it with `llmppo retrain` or drop it from --policy")
        return list(cfg.policies)
    found = sorted(p.stem for p in art.models.glob("*.zip")) if art.models.exists() else []
    extra = [*teacher_policies(cfg, art), *REFERENCES] if cfg.references else []
    return sorted(found, key=methods.rank) + extra


def follows_labels(policy: str) -> bool:
    """A teacher followed through its stored expert labels (every teacher policy but the rules on every state)."""
    return policy.startswith(TEACHER_PREFIX) and policy != RULES_POLICY


def eval_run_id(cfg: EvaluateConfig, art: Artifacts, policy: str, expert: dict[str, int] | None = None) -> str:
    """The run id of ``policy``'s evaluation under ``cfg``'s protocol.

    ``expert``: the labels a teacher policy follows, given explicitly (a subset, such as one training
    seed's own labels); the id then hashes their digest, so two subsets are two runs of one policy name.
    Without it, a teacher policy follows all its stored labels (``teacher_labels``).
    """
    if expert is not None and not follows_labels(policy):
        raise ValueError(f"{policy} follows no labels; only a teacher via its labels takes an expert dict")
    if policy == RULES_POLICY:
        identity = f"rules:{RULES_VERSION}:{cfg.captioner.version}"
    elif policy.startswith(TEACHER_PREFIX):
        digest = labels_digest(expert, {}) if expert is not None else teacher_labels(cfg, art, policy)[1]
        identity = f"labels:{policy}:{cfg.captioner.version}:{digest}"
    elif policy == PLANNER_POLICY:
        identity = PLANNER_IDENTITY
    elif policy.startswith(REFERENCE_PREFIX):
        identity = policy
    else:
        identity = model_identity(art, policy)
    return "eval-" + config_hash({"policy": policy, "identity": identity, "env": cfg.env_id, "episodes": cfg.episodes,
                                  "max_steps": cfg.max_steps, "seed_base": cfg.seeds.base})


def teacher_labels(cfg: EvaluateConfig, art: Artifacts, policy: str) -> tuple[dict[str, int], str]:
    """A stored teacher's expert labels (its only prompt version; for the rules, today's rules if stored)
    and their digest."""

    teacher = RULES_TEACHER if policy == RULES_VIA_LABELS else policy[len(TEACHER_PREFIX):]
    with Store(art.store, read_only=True) as store:
        pvs = store.prompt_versions("expert", teacher)
        if teacher == RULES_TEACHER and RULES_VERSION in pvs:
            pvs = [RULES_VERSION]
        if len(pvs) != 1:
            raise BadInput(f"teacher {teacher!r} has expert labels under {len(pvs)} prompt versions; cannot pick one")
        expert = store.load_expert(teacher, pvs[0])
    return expert, labels_digest(expert, {})


def make_agent(cfg: EvaluateConfig, policy: str, expert: dict[str, int] | None = None):
    """The object with ``predict`` (the planner: ``act_in``) that drives ``policy``; ``expert``: the labels a
    teacher policy follows, read already (a stored teacher's, or a subset of them)."""
    if expert is not None and not follows_labels(policy):
        raise ValueError(f"{policy} follows no labels; only a teacher via its labels takes an expert dict")
    if policy == RULES_POLICY:

        return RulesPolicy(cfg.captioner)
    if policy.startswith(TEACHER_PREFIX):

        if expert is None:
            expert = teacher_labels(cfg, Artifacts(cfg.home), policy)[0]
        return LabelPolicy(cfg.captioner, expert)
    if policy == PLANNER_POLICY:
        return LookAheadPlanner()
    if policy.startswith(REFERENCE_PREFIX):
        return REFERENCE_POLICIES[policy[len(REFERENCE_PREFIX):]]()

    return load_model(model_algo(Artifacts(cfg.home), policy), str(Artifacts(cfg.home).model(policy)))


def model_training(art: Artifacts, policy: str) -> dict:
    """A saved model's recorded training config ({} for references, teachers and a model without a readable card)."""

    if policy.startswith((REFERENCE_PREFIX, TEACHER_PREFIX)):
        return {}
    try:
        return json.loads(art.model_card(policy).read_text()).get("training") or {}
    except (OSError, ValueError):
        return {}  # a model without a readable card: SB3's PPO on Kinematics, as before backbones


def model_algo(art: Artifacts, policy: str) -> str:
    """The backbone a saved model was trained with, as its card records it (PPO when it names none)."""
    return model_training(art, policy).get("algo", methods.DEFAULT_ALGO)


_ENVS: dict[tuple, list] = {}
"""Evaluation envs of this process by their ``make_env`` arguments. Every episode starts from ``reset(seed)``, so a
policy evaluated after another (in ``llmppo evaluate``, or the next cell's in a pool worker) reuses its envs instead
of building, and so resetting, 50 new ones."""


def policy_env_args(cfg: EvaluateConfig, policy: str) -> tuple:
    """The ``make_env`` arguments of ``policy``'s evaluation env: its backbone's actions and the observation it was
    trained on.

    A scene model sees the caption's slots of its own granularity; on a road that captions
    otherwise (another lane count), BadInput names both.
    """
    art = Artifacts(cfg.home)
    training = model_training(art, policy)
    actions = methods.ALGOS[training.get("algo", methods.DEFAULT_ALGO)].actions  # SAC drives with ContinuousAction
    policy_obs, granularity = policy_obs_of(training)
    if policy_obs == "scene" and training.get("env_id", cfg.env_id) != cfg.env_id:
        trained = policy_captioner(training["env_id"], granularity).version
        here = policy_captioner(cfg.env_id, granularity).version
        raise BadInput(f"model {policy} sees the scene observation captioned {trained}, but {cfg.env_id} "
                       f"captions {here}: evaluate it on {training['env_id']}")
    return cfg.env_id, cfg.max_steps, cfg.sim, actions, policy_obs, granularity


def _check_fits(policy: str, agent, env, policy_obs: str, env_id: str) -> None:
    space = getattr(agent, "observation_space", None)
    if space is not None and tuple(space.shape) != tuple(env.observation_space.shape):
        raise BadInput(f"model {policy} takes observations of shape {tuple(space.shape)}, but its recorded policy "
                       f"observation {policy_obs!r} on {env_id} gives {tuple(env.observation_space.shape)}")


def _new_env(args: tuple):
    env_id, max_steps, sim, actions, policy_obs, granularity = args
    return make_env(env_id, max_steps, sim=sim, actions=actions, policy_obs=policy_obs, granularity=granularity)


def policy_env(cfg: EvaluateConfig, policy: str, agent=None):
    """A new evaluation env of ``policy`` (``policy_env_args``); BadInput when the model's input does not fit it."""
    env_id, *_, policy_obs, _ = args = policy_env_args(cfg, policy)
    env = _new_env(args)
    try:
        _check_fits(policy, agent, env, policy_obs, env_id)
    except BadInput:
        env.close()
        raise
    return env


def policy_envs(cfg: EvaluateConfig, policy: str, agent, n: int) -> list:
    """``n`` evaluation envs of ``policy``, this process's (``_ENVS``) where it has them; BadInput when the
    model's input does not fit them (its card is read once)."""
    env_id, *_, policy_obs, _ = args = policy_env_args(cfg, policy)
    pool = _ENVS.setdefault(args, [])
    if not pool:
        pool.append(_new_env(args))
    _check_fits(policy, agent, pool[0], policy_obs, env_id)
    while len(pool) < n:
        pool.append(_new_env(args))
    return pool[:n]


def evaluate_policy(cfg: EvaluateConfig, policy: str, run_id: str, expert: dict[str, int] | None = None) -> list[dict]:
    """Run ``cfg.episodes`` deterministic episodes of one policy; return evaluation rows.

    ``expert``: the labels a teacher policy follows (default: all its stored ones); pass the same dict to
    ``eval_run_id`` for ``run_id``. Label-following policies fill ``label_misses`` per episode.
    """

    torch.set_num_threads(1)
    agent = make_agent(cfg, policy, expert)
    envs = policy_envs(cfg, policy, agent, batch_size(cfg.episodes))
    results = run_episodes(envs, agent, [cfg.seeds.seed(i) for i in range(cfg.episodes)])
    return [{"run_id": run_id, "policy": policy, "env_id": cfg.env_id, "max_steps": cfg.max_steps} | r.row()
            | dict(zip(ACTION_COUNT_COLUMNS, r.action_counts))
            for r in results]


def evaluate_shipped(cfg: EvaluateConfig, policy: str, run_id: str, files: dict[str, bytes],
                     expert: dict[str, int] | None) -> list[dict]:
    """``evaluate_policy`` where the driver's disk may be out of reach (a Ray task on another
    machine): the model comes as bytes into a scratch home, a stored teacher's labels as a dict."""
    with tempfile.TemporaryDirectory(prefix="llmppo-eval-") as scratch:
        backends.unpack(Path(scratch), files)
        return evaluate_policy(replace(cfg, home=scratch), policy, run_id, expert)


NORM_FLOOR = REFERENCE_PREFIX + "always-slower"
NORM_TOP = (RULES_VIA_LABELS, RULES_POLICY)
"""The normalised score's anchors, on the same seeds: 0 is braking; 1 is the rules teacher via its labels
where it was evaluated, else (a store without rules labels) the rules teacher on every state."""
NORM_TOP_NOTES = {RULES_VIA_LABELS: "the rules teacher via its labels",
                  RULES_POLICY: "the rules teacher on every state"}


def normalised_score(env_return: float, floor: float | None, top: float | None) -> float | None:
    """(return - always-SLOWER's) / (the teacher's - always-SLOWER's); None without both anchors or a window."""
    if floor is None or top is None or top == floor:
        return None
    return (env_return - floor) / (top - floor)


def norm_top(rows: list[dict]) -> str | None:
    """Which policy of ``NORM_TOP`` is the normalised score's 1 among summary rows (None if neither is there)."""
    present = {r["policy"] for r in rows}
    return next((p for p in NORM_TOP if p in present), None)


def anchors(rows: list[dict]) -> tuple[float | None, float | None]:
    """The mean env returns of always-SLOWER and of the rules teacher (``norm_top``) among summary rows
    (None if absent)."""
    by = {r["policy"]: r["mean_return"] for r in rows}
    top = norm_top(rows)
    return by.get(NORM_FLOOR), None if top is None else by[top]


def norm_note(rows: list[dict]) -> str:
    """The table's note on the normalised score: which rules teacher is its 1."""
    top = NORM_TOP_NOTES.get(norm_top(rows) or RULES_POLICY)
    return f"(norm = (return - always SLOWER's) / (the return of {top} - always SLOWER's): 0 is braking, 1 = {top})"


TABLE_HEADER = (f"{'policy':<38} {'return':>7} {'norm':>5} {'SR%':>6} {'speed':>6} {'dist m':>7} {'SS_min':>6} {'SS_mean':>7} "
                f"{'miss%':>5}  action mix % ({'/'.join(a.replace('LANE_', '') for a in ACTION_NAMES)})")


def format_row(label: str, r: dict, norm: float | None = None) -> str:
    mix = "/".join(f"{100 * x:.0f}" for x in r["action_mix"])
    norm_text = "-" if norm is None else f"{norm:.2f}"
    miss = r.get("miss_share")
    miss_text = "-" if miss is None else f"{100 * miss:.1f}"
    return (f"{label:<38} {r['mean_return']:>7.2f} {norm_text:>5} {r['sr']:>6.1f} {r['mean_speed']:>6.2f} {r['distance']:>7.1f} "
            f"{r['ss_min']:>6} {r['ss_mean']:>7.2f} {miss_text:>5}  {mix}")


def format_table(rows: list[dict], env_id: str, max_steps: int) -> str:
    """Trained policies ranked by env return, then the references and teachers on the same seeds."""
    trained = sorted((r for r in rows if not is_reference(r["policy"])), key=lambda r: -r["mean_return"])
    refs = sorted((r for r in rows if is_reference(r["policy"])), key=lambda r: -r["mean_return"])
    episodes = sorted({r["episodes"] for r in rows})
    lines = [
        f"Evaluation on {env_id}: {'/'.join(map(str, episodes))} episodes of at most {max_steps} steps, the same "
        "seeds for every policy; ranked by env return (highway-env's own reward, no guidance term)",
        TABLE_HEADER,
    ]
    floor, top = anchors(rows)
    lines += [format_row(policy_label(r["policy"]), r, normalised_score(r["mean_return"], floor, top)) for r in trained]
    if refs:
        lines.append("-- on the same seeds:")
        lines += [format_row(policy_label(r["policy"]), r, normalised_score(r["mean_return"], floor, top)) for r in refs]
    paper = "; ".join(f"{m} SR {sr:.0f}% SS_mean {ss:.2f} SS_min {mn}" for m, (sr, ss, mn) in PAPER_TABLE1.items())
    lines.append(norm_note(rows))
    if any(r.get("miss_share") is not None for r in rows):
        lines.append("(miss% = steps at which a teacher followed through its labels found none and took IDLE)")
    lines.append(f"(paper, LLM-PPO Driver Table 1, {PAPER_ENV}: {paper}. SR% = episodes without a crash; "
                 "always SLOWER reaches SR 100% there, so read SR beside return and speed)")
    return "\n".join(lines)


def run(cfg: EvaluateConfig, jobs: int = 1, log=print, backend: str = defaults.BACKEND,
        ray_address: str | None = None) -> dict:
    """Evaluate the policies not evaluated yet with this protocol, on ``backend``; return the table."""
    cfg.validate()
    backends.check(backend, ray_address)
    check_positive("jobs", jobs)
    discover_policies(cfg, Artifacts(cfg.home))  # bad input fails before a Ray starts
    with backends.open_backend(backend, jobs, ray_address, log=log) as opened:
        return run_on(cfg, opened, log)


def run_on(cfg: EvaluateConfig, backend, log=print) -> dict:
    """``run`` on a backend that is open already (the experiment stage's)."""
    cfg.validate()
    art = Artifacts(cfg.home)
    policies = discover_policies(cfg, art)
    run_ids = {p: eval_run_id(cfg, art, p) for p in policies}
    with Store(art.store) as store:
        todo = [p for p in policies if not store.has_evaluation(run_ids[p], p, cfg.episodes)]
    started = time.time()
    if todo:
        log(f"evaluate: {len(todo)} of {len(policies)} policies x {cfg.episodes} episodes on {cfg.env_id}")
        if backend.ships_files:
            rel = Artifacts("")
            calls = [(cfg, p, run_ids[p],
                      {} if is_reference(p) else backends.pack(art.home, [str(rel.model(p)), str(rel.model_card(p))]),
                      teacher_labels(cfg, art, p)[0] if follows_labels(p) else None)
                     for p in todo]
            fn = evaluate_shipped
        else:  # a teacher's labels are read here: a worker opening the store would race this process's writes
            calls = [(cfg, p, run_ids[p], teacher_labels(cfg, art, p)[0] if follows_labels(p) else None) for p in todo]
            fn = evaluate_policy
        with closing(backend.map_unordered(fn, calls)) as results:
            for rows in results:  # each policy as it finishes: a crash loses only the unfinished
                with Store(art.store) as store:
                    store.add_evaluations(rows)
                log(f"evaluate: {rows[0]['policy']} done")
    else:
        log("evaluate: every policy already evaluated with this protocol; printing the stored results")
    with Store(art.store) as store:
        summary = {r["policy"]: r for r in store.evaluation_summary(list(run_ids.values()))}
    rows = [summary[p] for p in policies if p in summary]
    table = format_table(rows, cfg.env_id, cfg.max_steps)
    return {"rows": rows, "run_ids": run_ids, "table": table, "seconds": round(time.time() - started, 1)}
