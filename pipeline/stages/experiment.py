"""Experiment stage: a grid of methods x training seeds x swept settings, on one label store.

Every cell is one retraining (pipeline/stages/retrain.py) with a learning curve, then the same
final evaluation for all (pipeline/stages/evaluate.py: seeds 10000+i, greedy actions). All cells
share the baseline rollout and the label store that ``make rollout label`` built, the
budget and the evaluation seeds, so their numbers are comparable.

Resumable: a cell is finished when ``experiment_cells`` has it with the same config,
labels and model file; it is then skipped. A killed cell left no model (models are
renamed into place when complete), so it is trained again. Cells run ``jobs`` at a time
in worker processes, or as Ray tasks on a cluster (pipeline/infra/backends.py); either way only
this process writes to the store (one transaction per cell), and the numbers are the same.
Experiments started together on one home take turns at the store: every open waits while another
process holds it (labels/store/connection.py ``waiting``), for ``STAGE_WAIT_S`` at most (``LLMPPO_STORE_WAIT`` says otherwise).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
import tempfile
import time
from contextlib import closing
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import torch
from tqdm import tqdm

from labels.store.connection import STAGE_WAIT_S, stage_wait_s, waiting
from labels.table import MISS_POLICIES
from labels.teachers import degraded
from labels.vocab import DEFAULT_GRANULARITY, EVAL_RANGES, EXACT_SIMS, PROTOCOL_ONLY_RANGES, PROTOCOL_SEEDS, exact_sim
from pipeline import cards, defaults, methods
from pipeline.infra import backends
from pipeline.infra.common import (
    Artifacts,
    BadInput,
    atomic_write_bytes,
    atomic_write_json,
    check_env_and_sim,
    check_n_envs,
    check_positive,
    check_protocol,
    config_hash,
    file_sha256,
)
from pipeline.records import Stage, Store
from pipeline.stages import cloning, degrade, evaluate
from pipeline.stages.evaluate import EvaluateConfig, eval_run_id, evaluate_policy
from pipeline.stages.retrain import CurveSpec, RetrainConfig, load_labels, train
from pipeline.stages.rounds import RoundsConfig, config_id_of, runs_before, trajectory_runs
from pipeline.stages.rounds import run as run_rounds
from trainer.algos.hyperparams import MLP, PPOConfig
from trainer.envs.factory import DEFAULT_ENV, DEFAULT_POLICY_OBS, DEFAULT_SIM, EPISODE_STEPS

AGREEMENT = "agreement"
"""The teacher-quality sweep: value A trains on ``noisy:<teacher>@<A>`` (labels/teachers/degraded.py), the
experiment's teacher with each state's choice kept with probability A; the default cells are A = 1."""
SWEEPABLE = methods.sweepable() | {AGREEMENT: ("teacher", {m for m in methods.METHODS if methods.get(m).uses_labels})}


def swept_value(setting: str, training: dict) -> float:
    """The value of ``setting`` a cell trained with, from its recorded training config (a default cell's too)."""
    if setting == AGREEMENT:
        parsed = degraded.parse_name(training["teacher"])
        return parsed[2] if parsed and parsed[0] == degraded.NOISY else 1.0
    return float(cards.recorded(training, SWEEPABLE[setting][0]))


def swept_teacher(cfg_teacher: str, agreement: float, seed: int = degraded.DEFAULT_SEED) -> str:
    """The teacher an agreement sweep's point trains on (``seed``: the draw's hash seed); with the default seed
    also the name the report lists a point under."""
    return degraded.teacher_name(degraded.NOISY, cfg_teacher, agreement, seed=seed)


def draw_seed(draws: str, training_seed: int) -> int:
    """The hash seed of a training seed's noisy teachers."""
    return training_seed if draws == degraded.PER_SEED else degraded.DEFAULT_SEED


def dagger_series(experiment: str, seed: int, point: str = "") -> str:
    """The rounds series of an experiment's dagger cells of one seed (``point``: an agreement point's suffix)."""
    return f"{experiment}-dagger-s{seed}{point}"


def is_dagger_series(series: str, experiment: str) -> bool:
    """Whether ``series`` is one of ``experiment``'s own (``dagger_series``; not another experiment's whose name
    begins with this one's, e.g. quality-dagger's beside quality's)."""
    return re.fullmatch(re.escape(f"{experiment}-dagger-s") + r"\d+(-[a-z_]+[0-9pe+-]*)?", series) is not None


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"alpha=0.1,0.2,0.5"`` -> ("alpha", [0.1, 0.2, 0.5])."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or name not in SWEEPABLE:
        raise BadInput(f"bad sweep {text!r}; use <setting>=<v1>,<v2>,... with setting one of {', '.join(SWEEPABLE)}")
    try:
        parsed = [float(v) for v in values.replace(" ", ",").split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"bad sweep {text!r}: values must be numbers") from None
    if not parsed:
        raise BadInput(f"bad sweep {text!r}: no values")
    if not all(math.isfinite(v) for v in parsed):
        raise BadInput(f"bad sweep {text!r}: values must be finite numbers")
    return name, parsed


@dataclass
class ExperimentConfig:
    """Settings of the experiment stage."""

    home: str = defaults.HOME
    name: str = "main"
    """Experiment name: models go to models/exp/<name>/, rows to experiment_cells."""
    methods: list[str] = field(default_factory=lambda: list(defaults.EXPERIMENT_METHODS))
    algos: list[str] = field(default_factory=lambda: [methods.DEFAULT_ALGO])
    """Backbones (pipeline/methods.py ALGOS); each method runs on those it is defined on, its cells
    named ``<method>-<algo>-s<seed>`` off PPO (and their method column ``<method>-<algo>``)."""
    seeds: list[int] = field(default_factory=lambda: list(defaults.EXPERIMENT_SEEDS))
    sweeps: dict[str, list[float]] = field(default_factory=dict)
    """Setting -> values; each value is a cell per seed for every listed method that uses it."""
    env_id: str = DEFAULT_ENV
    timesteps: int = defaults.TIMESTEPS
    """PPO budget of every cell (env steps)."""
    max_steps: int = EPISODE_STEPS
    eval_episodes: int = defaults.EVAL_EPISODES
    """Final evaluation episodes per cell (the evaluation seeds 10000+i, the same for every cell and reference)."""
    curve_every: int = 0
    """Learning-curve interval in env steps; 0 picks timesteps / 5 (defaults.CURVE_POINTS)."""
    eval_seeds: str = "evaluation"
    """Final evaluation on the evaluation seeds (to report) or the validation seeds (to choose settings on)."""
    curve_episodes: int = defaults.CURVE_EPISODES
    """Learning-curve episodes per point (the curve seeds 40000+i, labels/vocab.py)."""
    teacher: str = "rules"
    granularity: str = DEFAULT_GRANULARITY
    sim: str = DEFAULT_SIM
    jobs: int = defaults.JOBS
    """Cells trained side by side (processes); 2 uses both cores of this machine. With ``ray`` and
    no address: the CPUs of the local Ray it starts (on a cluster, Ray's CPUs decide)."""
    policy_obs: str = DEFAULT_POLICY_OBS
    """What every cell's policy sees, the baseline's included (RetrainConfig.policy_obs): one per grid."""
    n_envs: int | None = None
    """Envs every cell trains on at once (RetrainConfig.n_envs), the baseline's included; None: each
    cell's backbone's default (``defaults.N_ENVS``)."""
    dagger_rounds: int = defaults.ROUNDS
    """dagger cells: labelling rounds with bc as the learner; the cell clones the aggregate of all of them."""
    dagger_episodes: int = defaults.ROLLOUT_EPISODES
    """dagger cells: episodes rolled out (and labelled) per round."""
    on_miss: str = MISS_POLICIES[0]
    """Every cell's miss policy (RetrainConfig.on_miss): part of each guided cell's config when not none."""
    backend: str = defaults.BACKEND
    """local (a process pool on this machine) or ray (Ray tasks); not part of any cell's identity:
    both give the same numbers."""
    ray_address: str | None = None
    """Ray cluster to join (``auto``, ``host:6379``, ``ray://host:10001``); none: start a local Ray."""
    own_data: bool = False
    """Each training seed trains on data of its own (a declared protocol, pipeline/stages/protocol.py): the
    rollout whose metadata names this experiment and the seed, that rollout's labels only, and for dagger
    its own rounds; so seeds differ in their data, not only in their optimiser."""
    protocol: dict | None = None
    """The declared protocol this grid runs (name, file, digest); only a protocol may evaluate on the
    held-out test seeds or train on the protocol seeds (labels/vocab.py TEST, PROTOCOL_SEEDS)."""
    teacher_draws: str = degraded.DRAWS[0]
    """An agreement sweep's draws (labels/teachers/degraded.py ``DRAWS``): one per agreement, or one per
    agreement and training seed."""
    settings: dict = field(default_factory=dict)
    """Every cell's guidance weights (``methods.ALL_SETTINGS``) and PPO's ``extractor`` where not the defaults (a
    protocol's ``[settings]``); each is part of the identity of the cells whose method uses it."""
    teacher_quality: dict | None = None
    """An agreement sweep's teachers: declared and measured agreement with the teacher (the protocol measures
    it on its seeds' keys); recorded in the run row for the report's quality curve, part of no cell's identity."""

    def validate(self) -> None:
        if not self.name or not self.name.replace("-", "").replace("_", "").isalnum():
            raise BadInput(f"bad experiment name {self.name!r}: use letters, digits, - and _")
        unknown = [m for m in self.methods if m not in methods.METHODS]
        if unknown or not self.methods:
            raise BadInput(f"unknown method(s) {', '.join(unknown) or '(none)'}; use {', '.join(methods.METHODS)}")
        if not self.algos or len(set(self.algos)) != len(self.algos) or not set(self.algos) <= set(methods.ALGOS):
            raise BadInput(f"algos must be distinct backbones of {', '.join(methods.ALGOS)}, got {self.algos}")
        for m in self.methods:
            if not any(self.algos_of(m)):
                methods.get(m).check_algo(self.algos[0])  # raises: the method runs on none of them
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(s < 0 for s in self.seeds):
            raise BadInput(f"seeds must be distinct non-negative integers, got {self.seeds}")
        for algo in self.algos:  # the cells train on ``sim``; they (and the references) evaluate on ``exact_sim``
            check_env_and_sim(self.env_id, self.sim, trains=methods.ALGOS[algo].actions, max_steps=self.max_steps)
        if self.protocol is None and self.eval_seeds in PROTOCOL_ONLY_RANGES:
            raise BadInput(f"the {self.eval_seeds} seeds are held out for declared protocols: use --eval-seeds "
                           "evaluation or validation, or `llmppo experiment --protocol FILE`")
        if self.protocol is None and set(self.seeds) & set(PROTOCOL_SEEDS):
            raise BadInput(f"seeds {PROTOCOL_SEEDS.start}..{PROTOCOL_SEEDS.stop - 1} are a declared protocol's training "
                           "seeds (labels/vocab.py PROTOCOL_SEEDS): use seeds below them, or --protocol FILE")
        for n in ("timesteps", "eval_episodes", "curve_episodes", "jobs", "dagger_rounds", "dagger_episodes"):
            check_positive(n, getattr(self, n))
        backends.check(self.backend, self.ray_address)
        for algo in self.algos:
            check_n_envs(defaults.n_envs_of(algo, self.n_envs), [algo], PPOConfig().n_steps)
        check_protocol(self.max_steps, granularity=self.granularity)
        if self.eval_seeds not in EVAL_RANGES:
            raise BadInput(f"unknown seed range {self.eval_seeds!r}; use {' or '.join(EVAL_RANGES)}")
        if self.curve_every < 0:
            raise BadInput("curve_every must be >= 0")
        others = [m for m in self.methods if not methods.get(m).rounds and methods.get(m).uses_labels]
        rounders = [m for m in self.methods if methods.get(m).rounds]
        if rounders and others and not self.own_data:
            raise BadInput(f"{rounders[0]} labels the states of its own rounds, and those labels would reach {', '.join(others)}: "
                           f"run {' and '.join(rounders)} as an experiment of its own, in a copy of the home (docs/experiments.md)")
        if rounders and self.settings.get("extractor", MLP) != MLP:
            raise BadInput(f"{rounders[0]}'s labelling rounds clone with the MLP: the {self.settings['extractor']} "
                           "extractor would clone their aggregate with another policy than the one that gathered it")
        if self.teacher_draws not in degraded.DRAWS:
            raise BadInput(f"unknown teacher draws {self.teacher_draws!r}; use {' or '.join(degraded.DRAWS)}")
        for value in self.sweeps.get(AGREEMENT, []):
            if not 0.0 <= value <= 1.0:
                raise BadInput(f"bad sweep agreement={value:g}: an agreement is in [0, 1]")
        if AGREEMENT in self.sweeps and degraded.parse_name(self.teacher):
            raise BadInput(f"--sweep agreement derives noisy teachers from --teacher; {self.teacher!r} is derived already")
        for setting in self.sweeps:
            if setting not in SWEEPABLE:
                raise BadInput(f"cannot sweep {setting!r}; use one of {', '.join(SWEEPABLE)}")
            if not SWEEPABLE[setting][1] & set(self.methods):
                raise BadInput(f"no method in the grid uses {setting} "
                               f"(it applies to {', '.join(sorted(SWEEPABLE[setting][1]))})")

    def algos_of(self, method: str) -> list[str]:
        """The grid's backbones this method is defined on."""
        parts = methods.get(method).parts
        return [a for a in self.algos if all(a in t.algos for t in parts)]

    @property
    def curve(self) -> CurveSpec:
        return CurveSpec(self.curve_every or max(self.timesteps // defaults.CURVE_POINTS, 1), self.curve_episodes)


@dataclass
class Cell:
    name: str
    method: str
    seed: int
    setting: str | None
    value: float | None
    retrain: RetrainConfig


def with_settings(rc: RetrainConfig, settings: dict) -> RetrainConfig:
    """``rc`` with these weights, and PPO's ``extractor`` among them, set."""
    weights = {k: v for k, v in settings.items() if k != "extractor"}
    rc = replace(rc, **weights)
    if "extractor" in settings:
        rc = replace(rc, ppo=replace(rc.ppo, extractor=settings["extractor"]))
    return rc


def plan(cfg: ExperimentConfig) -> list[Cell]:
    """Every cell of the grid, defaults first; a swept value equal to the default is that cell."""
    cells: list[Cell] = []
    base = RetrainConfig(home=cfg.home, env_id=cfg.env_id, timesteps=cfg.timesteps, max_steps=cfg.max_steps,
                         teacher=cfg.teacher, granularity=cfg.granularity, sim=cfg.sim, on_miss=cfg.on_miss,
                         policy_obs=cfg.policy_obs, n_envs=cfg.n_envs)
    base = with_settings(base, cfg.settings)
    for method, algo in [(m, a) for a in cfg.algos for m in cfg.methods if a in cfg.algos_of(m)]:
        on = methods.model_name(method, algo)  # the cell's method column: the method on its backbone
        for seed in cfg.seeds:
            name = f"{on}-s{seed}"
            data_runs = frozenset() if methods.get(method).rounds else None  # prepare_dagger fills in its rounds' runs
            cells.append(Cell(name, on, seed, None, None,
                              replace(base, method=method, algo=algo, seed=seed, name=f"exp/{cfg.name}/{name}",
                                      data_runs=data_runs)))
    for setting, values in cfg.sweeps.items():
        field_name, users = SWEEPABLE[setting]
        for method, algo in [(m, a) for a in cfg.algos for m in cfg.methods if m in users and a in cfg.algos_of(m)]:
            on = methods.model_name(method, algo)
            for value in values:
                if value == (1.0 if setting == AGREEMENT else getattr(base, field_name)):
                    continue  # the default cell already is this point
                for seed in cfg.seeds:
                    name = f"{on}-s{seed}-{setting}={value:g}"
                    swept = {field_name: swept_teacher(cfg.teacher, value, draw_seed(cfg.teacher_draws, seed))
                             if setting == AGREEMENT else value}
                    rc = replace(base, method=method, algo=algo, seed=seed, name=f"exp/{cfg.name}/{name}",
                                 data_runs=frozenset() if methods.get(method).rounds else None, **swept)
                    cells.append(Cell(name, on, seed, setting, value, rc))
    for c in cells:
        c.retrain.validate()
    return cells


def cell_config(cfg: ExperimentConfig, cell: Cell, labels_digest: str | None, data_digest: str | None = None) -> dict:
    """What makes a finished cell reusable: training config, labels (and for a cloning method the steps it
    clones), curve and evaluation protocol."""
    return {
        "training": cell.retrain.training_config() | ({"data": data_digest} if data_digest else {}),
        "labels_digest": labels_digest,
        "curve": cfg.curve.to_dict(),
        "eval": {"episodes": cfg.eval_episodes, "max_steps": cfg.max_steps, "env_id": cfg.env_id}
        | ({"seeds": cfg.eval_seeds} if cfg.eval_seeds != "evaluation" else {}),
    } | ({"dagger": {"rounds": cfg.dagger_rounds, "episodes": cfg.dagger_episodes}} if cell.retrain.spec.rounds else {})


def _eval_config(cfg: ExperimentConfig, cell: Cell) -> EvaluateConfig:
    return EvaluateConfig(home=cfg.home, env_id=cfg.env_id, episodes=cfg.eval_episodes, max_steps=cfg.max_steps,
                          policies=[cell.retrain.model_name], granularity=cfg.granularity, sim=exact_sim(cfg.sim),
                          seed_range=cfg.eval_seeds)


def cell_inputs(cells: list[Cell], labels: dict[str, tuple], art: Artifacts) -> dict[str, dict]:
    """Per cell, what its training reads from the home besides the labels, read here in the parent (a
    worker on a Ray cluster has no trajectories): a cloning method's data, a guided method's label cost."""
    out, loaded = {}, {}
    for c in cells:
        spec, table = c.retrain.spec, labels[c.name][0]
        data = cost = None
        if spec.learner != "rl":
            key = (c.method, c.retrain.teacher, c.retrain.data_runs)
            if key not in loaded:
                loaded[key] = cloning.load(art, table, c.retrain.policy_obs, c.retrain.data_runs)
            data = loaded[key]
        elif spec.uses_labels:
            cost = cloning.label_data_cost(art, table.captioner.version, c.retrain.data_runs)
        out[c.name] = {"data": data, "label_cost": cost}
    return out


def run_cell(cfg: ExperimentConfig, cell: Cell, labels, inputs: dict | None = None) -> dict:
    """Train (or reuse) the cell's model with its learning curve, then evaluate it.

    It never opens the store: ``labels`` were read by the parent, which also writes the
    results, so workers and parent never contend for the DuckDB file lock.
    """
    torch.set_num_threads(1)
    started = time.time()
    result = train(cell.retrain, log=lambda msg: None, curve=cfg.curve, progress=False, labels=labels,
                   **(inputs or {}))
    ev = _eval_config(cfg, cell)
    art = Artifacts(cfg.home)
    run_id = eval_run_id(ev, art, cell.retrain.model_name)
    rows = evaluate_policy(ev, cell.retrain.model_name, run_id)
    return {"cell": cell.name, "card": result["card"], "trained": not result["skipped"], "eval_run_id": run_id,
            "evaluations": rows, "seconds": round(time.time() - started, 2)}


def label_counts(card: dict) -> dict:
    """A guided cell's lookups over all its terms: exact hits, nearest hits, misses and lookups
    outside the critical gate (None without labels; gated None on cards from before it was counted)."""
    g = card.get("guidance") or {}
    if not card.get("teacher") or not g:
        return {"label_hits": None, "label_nearest": None, "label_misses": None, "label_gated": None}
    return {"label_hits": sum(g.get("hits", {}).values()), "label_nearest": sum((g.get("nearest") or {}).values()),
            "label_misses": sum(g.get("misses", {}).values()),
            "label_gated": sum(g["gated"].values()) if "gated" in g else None}


def backfill_gated(store: Store, experiment: str, recorded: dict[str, dict], art: Artifacts) -> int:
    """Give finished cells recorded before ``label_gated`` existed their count, from their model's card.

    Only where the card describes the recorded model and counted gated lookups; cells whose
    cards did not (they counted such lookups as misses) keep NULL, and the report says so.
    """
    filled = 0
    for name, row in recorded.items():
        if row["label_gated"] is not None or row["label_hits"] is None:
            continue
        try:
            card = json.loads(art.model_card(row["model"]).read_text())
        except (OSError, ValueError):
            continue
        gated = label_counts(card)["label_gated"]
        if card.get("model_sha256") == row["model_sha256"] and gated is not None:
            store.set_cell_gated(experiment, name, gated)
            filled += 1
    return filled


def cell_files(cell: Cell) -> list[str]:
    """What a cell writes under the home, relative to it: its logs, then its model, then the model's card."""
    rel, name = Artifacts(""), cell.retrain.model_name
    return [str(rel.logs / name), str(rel.model(name)), str(rel.model_card(name))]


def run_cell_shipped(cfg: ExperimentConfig, cell: Cell, labels, files: dict[str, bytes], inputs: dict | None = None) -> dict:
    """``run_cell`` where the driver's disk may be out of reach (a Ray task on another machine).

    The cell runs in a scratch home of its own, given the cell's model and card from the
    driver's home (so an up-to-date model is reused, as on the local backend); what it
    wrote comes back as bytes, and the driver writes it into its home.
    """
    with tempfile.TemporaryDirectory(prefix="llmppo-cell-") as scratch:
        backends.unpack(Path(scratch), files)
        here = replace(cell, retrain=replace(cell.retrain, home=scratch))
        result = run_cell(replace(cfg, home=scratch), here, labels, inputs)
        result["files"] = backends.pack(Path(scratch), cell_files(cell))
    return result


def adopt_trained(art: Artifacts, cell: Cell, labels_digest: str | None, log) -> str | None:
    """Copy in a model another experiment trained with this cell's very config, instead of training it again.

    A validation grid and a reporting grid train the same weights for the same seeds; only the
    evaluation seeds differ. The candidate is any experiment's cell whose card records this training
    config and labels digest: a cell of the same name first, then any other (a validation sweep's point
    that became the default, say); ``train`` then checks the rest (prompt versions, the cloned data, the
    learning-curve spec) and trains afresh if anything differs. Returns the source.
    """
    target = art.model(cell.retrain.model_name)
    if not (art.models / "exp").exists():
        return None
    wanted = cell.retrain.training_config()

    def fits(card_path: Path) -> dict | None:
        try:
            card = json.loads(card_path.read_text())
        except (OSError, ValueError):
            return None
        training = {k: v for k, v in (card.get("training") or {}).items() if k not in ("prompt_versions", "data")}
        source = card_path.with_suffix(".zip")
        if (training != wanted or card.get("labels_digest") != labels_digest or not source.exists()
                or file_sha256(source) != card.get("model_sha256")):
            return None
        return card

    own_card = art.model_card(cell.retrain.model_name)
    if target.exists() and fits(own_card) is not None:
        return None  # up to date: train() keeps it
    same_name = sorted((art.models / "exp").glob(f"*/{cell.name}.json"))
    others = sorted(p for p in (art.models / "exp").glob("*/*.json") if p not in same_name)
    for card_path in same_name + others:
        if card_path == own_card:
            continue
        card = fits(card_path)
        if card is None:
            continue
        source = card_path.with_suffix(".zip")
        atomic_write_bytes(target, source.read_bytes())
        atomic_write_json(art.model_card(cell.retrain.model_name),
                          card | {"name": cell.retrain.model_name, "adopted_from": card["name"]})
        log(f"experiment: cell {cell.name}: the same training as {card['name']}; its model is reused")
        return card["name"]
    return None


def derive_teachers(cfg: ExperimentConfig, cells: list[Cell], log) -> None:
    """Write (or bring up to date with the source's new keys) every derived teacher a cell trains on: an
    agreement sweep's noisy teachers. No teacher call; a teacher already up to date writes nothing."""
    for teacher in sorted({c.retrain.teacher for c in cells if degraded.parse_name(c.retrain.teacher)}):
        degrade.derive_named(cfg.home, teacher, log=log)


def prepare_dagger(cfg: ExperimentConfig, cells: list[Cell], log) -> None:
    """Run the labelling rounds of every dagger cell (bc as the learner: roll out, label the new states,
    clone again) and point the cell at the aggregate of the rollout's and its rounds' steps.

    Runs here, in the process that owns the store, before any worker starts: rounds call the teacher.
    Resumable as rounds are: a recorded round with the same config is skipped.
    """
    for cell in cells:
        if not cell.retrain.spec.rounds:
            continue
        base_run = own_data_run(cfg, cell, Artifacts(cfg.home))["run_id"] if cfg.own_data else None
        # the rounds roll out on the exact core whatever the cells train on: bc itself steps no env
        # the rounds' learner is bc under the cell's teacher: only an agreement point (another teacher) has rounds
        # of its own; a kickstart weight swept on dagger+ppo shares its seed's
        point = "" if cell.setting != AGREEMENT else f"-{cell.setting}{cell.value:g}".replace(".", "p")
        rc = RoundsConfig(home=cfg.home, rounds=cfg.dagger_rounds, method="bc", env_id=cfg.env_id, timesteps=cfg.timesteps,
                          seed=cell.seed, max_steps=cfg.max_steps, episodes=cfg.dagger_episodes,
                          teacher=cell.retrain.teacher, granularity=cfg.granularity, sim=exact_sim(cfg.sim),
                          policy_obs=cfg.policy_obs, name=dagger_series(cfg.name, cell.seed, point),
                          data_seed=cell.seed if cfg.own_data else None,
                          base_run=base_run)
        run_rounds(rc, log=log)
        runs = runs_before(trajectory_runs(Artifacts(cfg.home)), rc.series, cfg.dagger_rounds + 1, config_id_of(rc),
                           base_run)
        cell.retrain = replace(cell.retrain, data_runs=frozenset(r["run_id"] for r in runs),
                               only_keys=frozenset().union(*(r["keys"] for r in runs)) if cfg.own_data else None)


def own_rollout(runs: list[dict], experiment: str, seed: int, art: Artifacts) -> dict | None:
    """Seed ``seed``'s own rollout under experiment ``experiment`` (pipeline/stages/protocol.py writes it), or None
    while there is none or it is incomplete (a killed rollout has no ``_summary.json`` until a run finishes it)."""
    found = [r for r in runs if "round" not in r["meta"] and r["meta"].get("data_seed") == seed
             and r["meta"].get("experiment") == experiment]
    if len(found) > 1:
        raise BadInput(f"seed {seed} of {experiment} has {len(found)} rollouts of its own; expected one")
    if not found or not (art.run_dir(found[0]["run_id"]) / "_summary.json").exists():
        return None
    return found[0]


def own_data_run(cfg: ExperimentConfig, cell: Cell, art: Artifacts, runs: list[dict] | None = None) -> dict:
    """The complete own rollout of ``cell``'s seed; BadInput when there is none yet."""
    own = own_rollout(trajectory_runs(art) if runs is None else runs, cfg.name, cell.seed, art)
    if own is None:
        raise BadInput(f"cell {cell.name} has no complete rollout of its own (seed {cell.seed}): run the protocol "
                       "(`llmppo experiment --protocol FILE`), which rolls out each seed's baseline first")
    return own


def assign_own_data(cfg: ExperimentConfig, cells: list[Cell], art: Artifacts) -> None:
    """Point every guided cell at its seed's own rollout and the labels of that rollout's keys only (dagger:
    ``prepare_dagger`` did, with its rounds), so each seed's label table and digest are its own."""
    if not cfg.own_data:
        return
    runs = trajectory_runs(art)
    for cell in cells:
        if not cell.retrain.uses_labels or cell.retrain.only_keys is not None:
            continue
        own = own_data_run(cfg, cell, art, runs)
        cell.retrain = replace(cell.retrain, only_keys=frozenset(own["keys"]), data_runs=frozenset([own["run_id"]]))


def _labels(cells: list[Cell], art: Artifacts) -> dict[str, tuple]:
    """The labels each cell trains on, by cell name: read once per method, teacher and key set (read-only, so
    cells of one method and teacher share one table unless each seed has its own data); fails fast if missing."""
    loaded, labels = {}, {}
    for cell in cells:
        key = (cell.method, cell.retrain.teacher, cell.retrain.only_keys)
        if key not in loaded:
            loaded[key] = load_labels(cell.retrain, art)
        labels[cell.name] = loaded[key]
    return labels


def evaluate_references(cfg: ExperimentConfig, backend, log) -> dict[str, str]:
    """The teachers and reference drivers on the cells' evaluation seeds; policy -> eval run id.

    Stored like any evaluation (a second run finds them and runs nothing); the report reads
    the run ids from the experiment's ``runs`` row, so every table shows them beside the cells.
    """
    ev = EvaluateConfig(home=cfg.home, env_id=cfg.env_id, episodes=cfg.eval_episodes, max_steps=cfg.max_steps,
                        granularity=cfg.granularity, sim=exact_sim(cfg.sim), seed_range=cfg.eval_seeds)
    art = Artifacts(cfg.home)
    ev.policies = [evaluate.RULES_POLICY, *evaluate.store_teachers(ev, art), *evaluate.REFERENCES]
    return evaluate.run_on(ev, backend, log=log)["run_ids"]


def cell_row(cfg: ExperimentConfig, cell: Cell, card: dict, eval_run_id: str, config: dict) -> dict:
    """A finished cell's ``experiment_cells`` row, from its model card."""
    return {
        "experiment": cfg.name, "cell": cell.name, "method": cell.method, "seed": cell.seed,
        "setting": cell.setting, "value": cell.value, "model": cell.retrain.model_name,
        "model_sha256": card["model_sha256"], "eval_run_id": eval_run_id, "env_id": cfg.env_id,
        "timesteps": cfg.timesteps, "teacher": card.get("teacher"), "config": config,
        "train_seconds": card.get("train_seconds"),
        "env_steps": (sum(card["env_steps"].values()) if card.get("env_steps")  # cards before it: baseline only
                      else card["training"].get("timesteps") if not card.get("teacher") else None),
        **label_counts(card),
    }


def run_n_envs(cfg: ExperimentConfig) -> dict:
    """The run row's ``n_envs``: the envs its cells trained on, one number, or one per backbone where
    the backbones' defaults differ; left out when 1 (the runs from before the setting)."""
    used = {algo: defaults.n_envs_of(algo, cfg.n_envs) for algo in cfg.algos}
    if set(used.values()) == {cards.UNRECORDED["n_envs"]}:
        return {}
    return {"n_envs": used.popitem()[1] if len(set(used.values())) == 1 else used}


def run_row(cfg: ExperimentConfig, cells: int, ran: int, references: dict) -> dict:
    """The experiment's ``runs`` row config: its command line and the reference drivers' run ids."""
    return {"name": cfg.name, "methods": cfg.methods, "seeds": cfg.seeds, "sweeps": cfg.sweeps,
            **({"algos": cfg.algos} if cfg.algos != [methods.DEFAULT_ALGO] else {}),
            "timesteps": cfg.timesteps, "env_id": cfg.env_id, "eval_episodes": cfg.eval_episodes,
            "curve": cfg.curve.to_dict(), "teacher": cfg.teacher, "cells": cells,
            "eval_seeds": cfg.eval_seeds,
            "policy_obs": cfg.policy_obs,
            **({"sim": cfg.sim} if cfg.sim not in EXACT_SIMS else {}),
            **({"own_data": True} if cfg.own_data else {}),
            **({"protocol": cfg.protocol} if cfg.protocol else {}),
            **({"teacher_quality": cfg.teacher_quality} if cfg.teacher_quality else {}),
            **({"teacher_draws": cfg.teacher_draws} if cfg.teacher_draws != degraded.DRAWS[0] else {}),
            **({"settings": cfg.settings} if cfg.settings else {}),
            **run_n_envs(cfg),
            "ran": ran, "references": references}


def wanted_configs(cfg: ExperimentConfig, cells: list[Cell], labels: dict[str, tuple], inputs: dict[str, dict]) -> dict:
    """Per cell, the config a recorded cell must have to count as finished (``cell_config``)."""
    return {c.name: cell_config(cfg, c, labels[c.name][0].digest or None,
                                inputs[c.name]["data"].digest if inputs[c.name]["data"] else None) for c in cells}


def finished_cells(cfg: ExperimentConfig, cells: list[Cell], wanted: dict, art: Artifacts) -> list[str]:
    """The cells recorded with the config they want and the model they recorded (or none here)."""
    with Store(art.store) as store:
        recorded = store.experiment_cells(cfg.name)
        if backfill_gated(store, cfg.name, recorded, art):
            recorded = store.experiment_cells(cfg.name)
    done = []
    for c in cells:
        row, model = recorded.get(c.name), art.model(c.retrain.model_name)
        # a model that is not here was trained elsewhere and imported (pipeline/infra/results_io.py); a
        # killed cell leaves no row, so only a row without its model means "imported"
        if row and row["config"] == wanted[c.name] and (not model.exists() or file_sha256(model) == row["model_sha256"]):
            done.append(c.name)
    return done


def plan_line(cfg: ExperimentConfig, cells: list[Cell], done: list[str], todo: list[Cell], backend) -> str:
    """The run's first line: the grid, what is finished and what runs where."""
    where = (f"{min(cfg.jobs, max(len(todo), 1))} at a time" if cfg.backend == "local"
             else f"as {backend.describe()}")
    backbones = f" x {len(cfg.algos)} backbones" if len(cfg.algos) > 1 else ""
    return (f"experiment {cfg.name}: {len(cells)} cells ({len(cfg.methods)} methods{backbones} x {len(cfg.seeds)} seeds"
            f"{', sweeps ' + ', '.join(cfg.sweeps) if cfg.sweeps else ''}), {len(done)} finished, "
            f"{len(todo)} to run, {where}; {cfg.timesteps} steps each on {cfg.env_id}")


class CellRecorder:
    """Writes each cell's row the moment its result comes back (one transaction), and counts what ran."""

    def __init__(self, cfg: ExperimentConfig, art: Artifacts, cells: list[Cell], wanted: dict, done: int, log) -> None:
        self.cfg, self.art, self.wanted, self.log = cfg, art, wanted, log
        self.by_name = {c.name: c for c in cells}
        self.trained = 0
        self.cell_seconds: dict[str, float] = {}
        self.bar = tqdm(total=len(cells), initial=done, desc=f"experiment {cfg.name}", unit="cell", file=sys.stderr,
                        disable=None)

    def __call__(self, result: dict) -> None:
        cfg, art, cell, card = self.cfg, self.art, self.by_name[result["cell"]], result["card"]
        if "files" in result:  # a shipped cell: its model and logs land here before its row does
            if result["trained"]:
                shutil.rmtree(art.logs / cell.retrain.model_name, ignore_errors=True)  # as train() does
            backends.unpack(art.home, result.pop("files"))
        # waits while another process (another experiment, `llmppo sql`) holds the store: a reader that
        # peeks at it meanwhile must not make an hour-long experiment lose a finished cell
        with Store(art.store, wait_s=stage_wait_s(), log=self.log) as store:
            store.record_cell(cell_row(cfg, cell, card, result["eval_run_id"], self.wanted[cell.name]),
                              card["learning_curve"]["points"], result["evaluations"])
        self.trained += result["trained"]
        self.cell_seconds[cell.name] = result["seconds"]
        self.bar.update(1)
        self.bar.set_postfix_str(cell.name)
        episodes = result["evaluations"]
        sr = 100 * sum(not r["crashed"] for r in episodes) / max(len(episodes), 1)
        self.log(f"experiment {cfg.name}: cell {cell.name} recorded ({'trained' if result['trained'] else 'model reused'}"
                 f", SR {sr:.0f}% over {len(episodes)} episodes, {result['seconds']:.1f} s)")

    def close(self) -> None:
        self.bar.close()


def run_cells(cfg: ExperimentConfig, art: Artifacts, todo: list[Cell], labels: dict[str, tuple], inputs: dict,
              backend, record: CellRecorder, log) -> None:
    """Train and evaluate the cells still to run on ``backend``, recording each as it finishes."""
    for c in todo:
        adopt_trained(art, c, labels[c.name][0].digest or None, log)
    # the labels go to the workers once per table (Ray: one copy in the object store)
    by_id = {id(table): backend.share(table) for table in labels.values()}
    shared = {name: by_id[id(table)] for name, table in labels.items()}
    if backend.ships_files:
        calls = [(cfg, c, shared[c.name], backends.pack(art.home, cell_files(c)[1:]), inputs[c.name]) for c in todo]
        fn = run_cell_shipped
    else:
        calls = [(cfg, c, shared[c.name], inputs[c.name]) for c in todo]
        fn = run_cell
    try:
        with closing(backend.map_unordered(fn, calls)) as results:  # closing: a failure starts nothing new
            for result in results:
                record(result)
    finally:
        record.close()


def record_experiment(cfg: ExperimentConfig, art: Artifacts, cells: list[Cell], todo: list[Cell], wanted: dict,
                      references: dict, started: float, log) -> None:
    """The experiment's ``runs`` row."""
    with Store(art.store, wait_s=stage_wait_s(), log=log) as store:
        store.record_run(f"{Stage.EXPERIMENT}-" + config_hash({"name": cfg.name, "cells": wanted}), Stage.EXPERIMENT,
                         run_row(cfg, len(cells), len(todo), references),
                         datetime.fromtimestamp(started, timezone.utc), "ok", 0)


def check_not_a_protocol(cfg: ExperimentConfig, art: Artifacts) -> None:
    """An experiment without ``--protocol`` may not add cells to a protocol's experiment (its verdicts would mix them)."""
    if cfg.protocol is not None or not art.store.exists():
        return
    with Store(art.store, read_only=True) as store:
        found = store.con.execute(f"SELECT count(*) FROM runs WHERE stage = '{Stage.EXPERIMENT}' AND config->>'name' = ? "
                                  "AND (config->'protocol') IS NOT NULL", [cfg.name]).fetchone()[0]
    if found:
        raise BadInput(f"experiment {cfg.name} is a declared protocol's: run it with --protocol protocols/{cfg.name}.toml, "
                       "or name this experiment otherwise")


def run(cfg: ExperimentConfig, log=print, references=None, record: bool = True) -> dict:
    """Run every cell that is not finished yet; return counts, and each cell's wall time in seconds.

    ``references(cfg, backend, log)`` evaluates the reference rows and returns policy -> eval run id (or
    a list of run ids, one per seed); default ``evaluate_references``. A protocol passes its own, and
    ``record=False`` for a step that is not the experiment's run (its baselines alone, no references).

    Every open of the store waits for it (``STAGE_WAIT_S``, or ``LLMPPO_STORE_WAIT``) while another
    process holds it: experiments started together on one home take turns at it.
    """
    cfg.validate()
    with waiting(STAGE_WAIT_S, log):
        art = Artifacts(cfg.home)
        check_not_a_protocol(cfg, art)
        cells = plan(cfg)
        derive_teachers(cfg, cells, log)
        prepare_dagger(cfg, cells, log)
        assign_own_data(cfg, cells, art)
        labels = _labels(cells, art)
        inputs = cell_inputs(cells, labels, art)
        wanted = wanted_configs(cfg, cells, labels, inputs)
        done = finished_cells(cfg, cells, wanted, art)
        todo = [c for c in cells if c.name not in done]
        started = time.time()
        with backends.open_backend(cfg.backend, cfg.jobs, cfg.ray_address, log=log) as backend:
            log(plan_line(cfg, cells, done, todo, backend))
            recorder = CellRecorder(cfg, art, cells, wanted, len(done), log)
            run_cells(cfg, art, todo, labels, inputs, backend, recorder, log)
            references = (references or evaluate_references)(cfg, backend, log)
        if record:
            record_experiment(cfg, art, cells, todo, wanted, references, started, log)
    seconds = round(time.time() - started, 1)
    log(f"experiment {cfg.name}: {len(todo)} cells run ({recorder.trained} trained) in {seconds} s; "
        f"`llmppo report --experiment {cfg.name}` writes the report")
    return {"cells": len(cells), "skipped": len(done), "ran": len(todo), "trained": recorder.trained, "seconds": seconds,
            "cell_seconds": recorder.cell_seconds}
