"""The protocol stage: run a declared protocol (``llmppo experiment --protocol FILE``), seeds with data of their own.

For every training seed s of protocols/<name>.toml (pipeline/protocols.py):

1. its baseline PPO (the experiment's ``baseline-s<s>`` cell, trained on the protocol's simulator);
2. that baseline rolled out on the exact core on seed s's own rollout seeds (labels/vocab.py
   ``data_range``), a trajectory run whose metadata names the experiment and ``data_seed`` s;
3. the teacher's labels for it (the store asks each state once, whoever's rollout saw it);
4. the methods, each cell of seed s on the labels of its own rollout's keys only (its own
   ``labels_digest``) and, for bc, its steps; dagger on rounds of its own (experiment.py ``own_data``);
   a few seeds at a time (``seed_groups``: one, or as many as keep every job busy), so that a run
   stopped early leaves whole groups of seeds with every method;
5. the reference rows on the same held-out test episodes (50000+i): always-SLOWER, always-IDLE,
   random, the rules teacher on every state, the rules teacher via each seed's own labels (with its
   miss share) and the look-ahead planner as a ceiling on the first ``planner_episodes``.

Then results/<name>.json is written (``llmppo results export``). Every step is the resumable,
idempotent stage it calls, so a second run trains, rolls out and asks nothing again; a protocol whose
results exist under another digest is refused (a changed protocol needs a new name).
"""

from __future__ import annotations

import json
from contextlib import closing
from dataclasses import dataclass, replace
from pathlib import Path

from labels.store.connection import STAGE_WAIT_S, stage_wait_s, waiting
from labels.vocab import PPO, TEST, exact_sim
from pipeline import defaults, methods
from pipeline.infra.common import Artifacts, BadInput
from pipeline.infra.results_io import ResultsConfig, export
from pipeline.protocols import Protocol, load
from pipeline.records import Stage, Store
from pipeline.stages import degrade, evaluate
from pipeline.stages.experiment import AGREEMENT, ExperimentConfig, draw_seed, own_rollout, plan, swept_teacher
from pipeline.stages.experiment import run as run_experiment
from pipeline.stages.label import LabelConfig
from pipeline.stages.label import run as run_label
from pipeline.stages.retrain import train
from pipeline.stages.rollout import RolloutConfig, record_rollout, roll_out_policy
from pipeline.stages.rounds import trajectory_runs
from trainer.algos.registry import load_model

FIXED_REFERENCES = ["ref:always-slower", "ref:always-idle", "ref:random", evaluate.RULES_POLICY]
"""Reference rows every protocol evaluates on its test episodes, besides the per-seed teacher and the planner."""


@dataclass
class ProtocolRunConfig:
    """Settings of a protocol run that are not part of the protocol: where and how, never what."""

    file: str
    home: str = defaults.HOME
    results: str = "results"
    """Folder of results/<name>.json."""
    jobs: int = defaults.JOBS
    backend: str = defaults.BACKEND
    ray_address: str | None = None


def experiment_config(p: Protocol, cfg: ProtocolRunConfig) -> ExperimentConfig:
    """The experiment grid a protocol declares."""
    return ExperimentConfig(home=cfg.home, name=p.name, methods=list(p.methods), seeds=list(p.seeds), env_id=p.env,
                            timesteps=p.timesteps, eval_episodes=p.eval_episodes, eval_seeds=TEST.name,
                            curve_episodes=p.curve_episodes, curve_every=max(p.timesteps // p.curve_points, 1),
                            teacher=p.teacher, granularity=p.granularity, sim=p.sim, jobs=cfg.jobs,
                            policy_obs=p.policy_obs, dagger_rounds=p.dagger_rounds, dagger_episodes=p.dagger_episodes,
                            backend=cfg.backend, ray_address=cfg.ray_address, own_data=True, protocol=p.identity(),
                            sweeps={AGREEMENT: list(p.agreements)} if p.agreements else {},
                            teacher_draws=p.teacher_draws, settings=dict(p.settings))


NO_PROTOCOL = "(no protocol)"


def recorded_digests(runs: list[dict], name: str) -> set[str]:
    """The protocol digests that experiment ``name``'s run rows record (``NO_PROTOCOL`` for a row without one)."""
    out = set()
    for r in runs:
        config = json.loads(r["config"]) if isinstance(r["config"], str) else r["config"]
        if r.get("stage") == Stage.EXPERIMENT and config.get("name") == name:
            out.add(config["protocol"]["sha256"] if config.get("protocol") else NO_PROTOCOL)
    return out


def check_unchanged(p: Protocol, cfg: ProtocolRunConfig) -> None:
    """Refuse a protocol whose results (the results file or this home's store) were made under another digest."""
    path = Path(cfg.results) / f"{p.name}.json"
    found: set[str] = set()
    if path.exists():
        try:
            found |= recorded_digests(json.loads(path.read_text()).get("runs") or [], p.name) or {NO_PROTOCOL}
        except (ValueError, AttributeError):
            raise BadInput(f"{path} is not a results file; move it away or name the protocol otherwise") from None
    art = Artifacts(cfg.home)
    if art.store.exists():
        with Store(art.store, read_only=True) as store:
            _, rows = store.query(f"SELECT stage, config FROM runs WHERE stage = '{Stage.EXPERIMENT}'")
        found |= recorded_digests([{"stage": s, "config": c} for s, c in rows], p.name)
    if NO_PROTOCOL in found:
        raise BadInput(f"experiment {p.name} was run without a protocol ({path} or {art.store}); name the protocol otherwise")
    if found - {p.digest()}:
        raise BadInput(f"protocol {p.name} has results under another version of {p.file} (digest "
                       f"{sorted(found - {p.digest()})[0][:12]}, now {p.digest()[:12]}): a changed protocol needs a new "
                       "name (copy the file to protocols/<new-name>.toml and set name)")


def ensure_baselines(ecfg: ExperimentConfig, log) -> None:
    """Step 1: every seed's baseline cell, trained and evaluated like any cell (references come at the end; no run
    row, so the experiment's latest run row is always one with its reference rows)."""
    run_experiment(replace(ecfg, methods=[methods.BASELINE], sweeps={}), log=log, references=lambda *args: {}, record=False)


def baseline_model(ecfg: ExperimentConfig, seed: int, log):
    """Seed ``seed``'s baseline model and its card; trained again (the same config, so the same weights on
    this machine) when its cell came from a results file without the model."""
    art = Artifacts(ecfg.home)
    cell = next(c for c in plan(replace(ecfg, methods=[methods.BASELINE], seeds=[seed], sweeps={})))
    name = cell.retrain.model_name
    if not art.model(name).exists():
        log(f"protocol: {name} is recorded but its model is not here; training it again to roll it out")
        train(cell.retrain, log=log, progress=False, curve=ecfg.curve)
        with Store(art.store, read_only=True) as store:
            recorded = store.experiment_cells(ecfg.name).get(cell.name) or {}
        card = json.loads(art.model_card(name).read_text())
        if recorded.get("model_sha256") not in (None, card["model_sha256"]):
            log(f"protocol: warning: {name} trained again to other weights than its recorded cell's; its seed's "
                "rollout, labels and cells will differ from the results file's, and train again")
    card = json.loads(art.model_card(name).read_text())
    return load_model(PPO, str(art.model(name))), card, name


def roll_out_seeds(p: Protocol, ecfg: ExperimentConfig, log) -> None:
    """Step 2: each seed's baseline rolled out on the exact core on that seed's own rollout seeds."""
    art = Artifacts(ecfg.home)
    runs = trajectory_runs(art) if art.trajectories.exists() else []
    for seed in p.seeds:
        if own_rollout(runs, p.name, seed, art) is not None:
            continue  # complete: a killed rollout is finished below (its written parts are kept)
        model, card, name = baseline_model(ecfg, seed, log)
        rc = RolloutConfig(home=ecfg.home, env_id=p.env, timesteps=p.timesteps, episodes=p.rollout_episodes, seed=seed,
                           granularity=p.granularity, sim=exact_sim(p.sim), policy_obs=p.policy_obs, data_seed=seed)
        rc.validate()
        summary = roll_out_policy(model, card["weights_sha256"], name, rc, art,
                                  extra={"experiment": p.name, "data_seed": seed}, log=log)
        record_rollout(art, summary["run_id"], rc, summary, log)


def label_seeds(p: Protocol, home: str, log) -> None:
    """Step 3: the teacher's answers for every state the seeds' rollouts saw (asked once per state)."""
    guided = [m for m in p.methods if methods.get(m).uses_labels]
    # the expert labels at least: the teacher via each seed's labels is a reference row of every protocol
    summary = run_label(LabelConfig(home=home, **({"for_methods": guided} if guided else {"tasks": ["expert"]})), log=log)
    if summary.get("complete") is False:
        raise BadInput("protocol: some labels are missing (teacher calls failed); run the protocol again to ask the rest")


def draws(p: Protocol) -> dict[float, dict[int, str]]:
    """The agreement sweep's noisy teachers: A -> training seed -> the teacher that seed trains on (one draw per A,
    ``noisy:rules@0.80``, or each seed's own, ``noisy:rules@0.80+s100``: the protocol's ``teacher_draws``)."""
    return {a: {s: swept_teacher(p.teacher, a, draw_seed(p.teacher_draws, s)) for s in p.seeds} for a in p.agreements}


def derived_teachers(p: Protocol) -> list[str]:
    """Every noisy teacher of the protocol's agreement sweep, each once."""
    return list(dict.fromkeys(t for by_seed in draws(p).values() for t in by_seed.values()))


def derive_seed_teachers(p: Protocol, home: str, log) -> None:
    """Step 3b: the agreement sweep's noisy teachers, derived from the teacher's labels (no call)."""
    for teacher in derived_teachers(p):
        degrade.derive_named(home, teacher, log=log)


def check_placed(p: Protocol, home: str) -> None:
    """Every placed teacher has expert labels in the home's store (BadInput before anything is written)."""
    if not p.placed:
        return
    art = Artifacts(home)
    have = set()
    if art.store.exists():
        with Store(art.store, read_only=True) as store:
            have = set(store.teachers("expert"))
    missing = [t for t in p.placed if t not in have]
    if missing:
        raise BadInput(f"protocol field placed: teacher {missing[0]!r} has no expert labels in {art.store} (import "
                       "the results file that carries them first: `llmppo results import results/<name>.json`)")
    base = evaluate.EvaluateConfig(home=home, env_id=p.env, granularity=p.granularity)
    try:
        source = evaluate.teacher_labels(base, art, evaluate.TEACHER_PREFIX + p.teacher)[0] if p.teacher in have else {}
        for teacher in p.placed:
            labels = evaluate.teacher_labels(base, art, evaluate.TEACHER_PREFIX + teacher)[0]
            if source and not set(labels) & set(source):
                raise BadInput(f"teacher {teacher!r} shares no labelled state with {p.teacher}")
    except BadInput as exc:
        raise BadInput(f"protocol field placed: {exc}") from None


def teacher_quality(p: Protocol, base: evaluate.EvaluateConfig) -> dict:
    """Per teacher of the curve (a noisy teacher under its one-draw name, ``swept_teacher(teacher, A)``): its
    declared agreement, the measured one with the protocol's teacher and on how many keys. The teacher and its
    noisy copies on each seed's own keys, each seed against the draw it trains on (``per_seed``; ``measured``:
    their mean); a placed teacher on every key both labelled (its committed labels)."""
    art = Artifacts(base.home)
    source = seed_labels(p, base, evaluate.TEACHER_PREFIX + p.teacher)
    out = {p.teacher: {"declared": 1.0, "measured": 1.0, "keys": len(set().union(*source.values())),
                       "per_seed": {str(s): 1.0 for s in p.seeds}}}
    for a, by_seed in draws(p).items():
        per_seed = {}
        for seed, teacher in by_seed.items():
            labels = evaluate.teacher_labels(base, art, evaluate.TEACHER_PREFIX + teacher)[0]
            keys = [k for k in source[seed] if k in labels]
            if not keys:
                raise BadInput(f"teacher {teacher!r} has no label on seed {seed}'s own keys")
            per_seed[str(seed)] = sum(labels[k] == source[seed][k] for k in keys) / len(keys)
        out[swept_teacher(p.teacher, a)] = {"declared": a, "measured": sum(per_seed.values()) / len(per_seed),
                                            "keys": len(set().union(*source.values())), "per_seed": per_seed,
                                            "draws": p.teacher_draws}
    every = evaluate.teacher_labels(base, art, evaluate.TEACHER_PREFIX + p.teacher)[0]
    for teacher in p.placed:
        labels = evaluate.teacher_labels(base, art, evaluate.TEACHER_PREFIX + teacher)[0]
        keys = [k for k in labels if k in every]
        if not keys:
            raise BadInput(f"teacher {teacher!r} shares no labelled state with {p.teacher}")
        out[teacher] = {"declared": None, "measured": sum(labels[k] == every[k] for k in keys) / len(keys),
                        "keys": len(keys), "placed": True}
    return out


def seed_labels(p: Protocol, base: evaluate.EvaluateConfig, policy: str = evaluate.RULES_VIA_LABELS,
                teacher_of: dict[int, str] | None = None) -> dict[int, dict[str, int]]:
    """Each seed's own labels of a teacher (``policy``: the rules via labels, or ``teacher:<name>``; ``teacher_of``:
    seed -> the teacher whose labels that seed reads instead): its expert actions (the prompt version the
    evaluate stage picks) for the keys the seed's rollout saw."""
    art = Artifacts(base.home)
    runs = trajectory_runs(art)
    loaded = {}

    def expert_of(seed: int) -> dict[str, int]:
        name = evaluate.TEACHER_PREFIX + teacher_of[seed] if teacher_of else policy
        if name not in loaded:
            loaded[name] = evaluate.teacher_labels(base, art, name)[0]
        return loaded[name]

    out = {}
    for seed in p.seeds:
        own = own_rollout(runs, p.name, seed, art)
        if own is None:
            raise BadInput(f"seed {seed} of {p.name} has no complete rollout of its own")
        out[seed] = {k: v for k, v in expert_of(seed).items() if k in own["keys"]}
    return out


def reference_rows(p: Protocol, home: str):
    """Step 5 as the experiment's ``references`` hook: policy -> eval run id, or a run id per seed."""

    def run_references(ecfg: ExperimentConfig, backend, log) -> dict:
        base = evaluate.EvaluateConfig(home=home, env_id=p.env, episodes=p.eval_episodes, granularity=p.granularity,
                                       sim=exact_sim(p.sim), seed_range=TEST.name, protocol=p.name)
        ids = evaluate.run_on(replace(base, policies=list(FIXED_REFERENCES)), backend, log)["run_ids"]
        if p.planner_episodes:
            planner = replace(base, episodes=p.planner_episodes, policies=[evaluate.PLANNER_POLICY])
            ids |= evaluate.run_on(planner, backend, log)["run_ids"]
        ids[evaluate.RULES_VIA_LABELS] = per_seed_teacher(p, base, backend, log)
        for a, by_seed in draws(p).items():  # each noisy teacher via each seed's own labels: the curve's teacher line
            policy = evaluate.TEACHER_PREFIX + swept_teacher(p.teacher, a)
            ids[policy] = per_seed_teacher(p, base, backend, log, policy, by_seed)
        return ids

    return run_references


def per_seed_teacher(p: Protocol, base, backend, log, policy: str = evaluate.RULES_VIA_LABELS,
                     teacher_of: dict[int, str] | None = None) -> list[str]:
    """A teacher (the rules, or ``teacher:<name>``; each seed's own draw of it where ``teacher_of`` names them) via
    each seed's own labels (IDLE on a miss) on the test episodes, listed under ``policy``; one run id per seed."""
    art = Artifacts(base.home)
    subsets = seed_labels(p, base, policy, teacher_of)
    ids = {seed: evaluate.eval_run_id(base, art, policy, expert=subset) for seed, subset in subsets.items()}
    with Store(art.store, read_only=True) as store:
        todo = [s for s in p.seeds if not store.has_evaluation(ids[s], policy, base.episodes)]
    if todo:
        log(f"protocol: {policy} via the own labels of {len(todo)} seeds x {base.episodes} test episodes")
    calls = [(base, policy, ids[s], subsets[s]) for s in todo]
    with closing(backend.map_unordered(evaluate.evaluate_policy, calls)) as results:
        for rows in results:
            with Store(art.store, wait_s=stage_wait_s(), log=log) as store:
                store.add_evaluations(rows)
    return [ids[s] for s in p.seeds]


def seed_groups(ecfg: ExperimentConfig) -> list[list[int]]:
    """The seeds whose method cells run together in step 4: consecutive seeds, one at a time where a seed has
    at least ``jobs`` cells besides its baseline (trained in step 1), else as many as keep every job busy
    (a 200k-step protocol of one method would otherwise train one cell at a time on a pool of two). Sized by
    ``jobs``, also on Ray, where the cluster may run more at once."""
    first = replace(ecfg, seeds=ecfg.seeds[:1])
    per_seed = sum(1 for c in plan(first) if c.retrain.method != methods.BASELINE)
    size = max(1, -(-ecfg.jobs // max(per_seed, 1)))
    return [ecfg.seeds[i:i + size] for i in range(0, len(ecfg.seeds), size)]


def run(cfg: ProtocolRunConfig, log=print) -> dict:
    """Run the protocol's every missing step, then write results/<name>.json; return the experiment's counts."""
    p = load(cfg.file)
    ecfg = experiment_config(p, cfg)
    ecfg.validate()
    plan(ecfg)  # every cell's settings checked before anything runs
    check_unchanged(p, cfg)
    check_placed(p, cfg.home)
    log(f"protocol {p.name} ({p.file}, digest {p.digest()[:12]}): {len(p.methods)} methods x {len(p.seeds)} seeds, "
        f"{p.timesteps} steps on {p.sim}, {p.eval_episodes} test episodes ({TEST.base}+i) on the exact core")
    with waiting(STAGE_WAIT_S, log):
        ensure_baselines(ecfg, log)
        roll_out_seeds(p, ecfg, log)
        label_seeds(p, cfg.home, log)
        derive_seed_teachers(p, cfg.home, log)
        if p.agreements:
            base = evaluate.EvaluateConfig(home=cfg.home, env_id=p.env, granularity=p.granularity)
            ecfg = replace(ecfg, teacher_quality=teacher_quality(p, base))
        references = reference_rows(p, cfg.home)
        for seeds in seed_groups(ecfg):  # a run stopped early leaves whole groups, every method compared
            run_experiment(replace(ecfg, seeds=seeds), log=log, references=references)
        result = run_experiment(ecfg, log=log, references=references)  # all recorded: the run row of the whole
    out = Path(cfg.results) / f"{p.name}.json"
    export(ResultsConfig(home=cfg.home, experiment=p.name, path=str(out)), log=log)
    log(f"protocol {p.name}: `llmppo report --experiment {p.name}` writes its report")
    return result | {"results": str(out)}
