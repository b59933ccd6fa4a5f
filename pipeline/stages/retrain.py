"""Stage 3, retrain: PPO with guidance looked up from the label store; no teacher in the loop.

The labels of one teacher are loaded into memory once (the store is opened read-only and
closed again before training), every step looks up the key of its observation, and a miss
gets no guidance term and is counted. The model is saved with a card (config, versions,
label digest, teacher, hit rate). A model whose card matches the config and the labels
is not trained again.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone

import gymnasium as gym
from stable_baselines3.common.logger import configure

from labels.caption.scene import ACTION_SENTENCES, Captioner, CaptionerConfig, coarse_slots
from labels.similarity import ENCODER
from labels.store import StoreBusyError, labels_digest
from labels.store.connection import STAGE_WAIT_S, waiting
from labels.table import MISS_POLICIES, LabelTable
from labels.teachers.gates import DEFAULT_GATE
from labels.teachers.gates import passes as gate_passes
from labels.teachers.preferences import resolve as resolve_preference
from labels.vocab import CURVE, DEFAULT_GRANULARITY, PPO as PPO_ALGO, exact_sim
from pipeline import cards, defaults, methods
from pipeline.infra.backends import die_with_parent
from pipeline.infra.common import (
    Artifacts,
    BadInput,
    atomic_write_json,
    check_env_and_sim,
    check_model_name,
    check_n_envs,
    check_positive,
    check_protocol,
    temp_path_for,
    to_jsonable,
)
from pipeline.records import Stage, Store
from pipeline.stages import cloning
from trainer.algos.bc import BCConfig, clone
from trainer.algos.hyperparams import EXTRACTORS, MLP, DQNConfig, PPOConfig, SACConfig, per_env
from trainer.algos.kickstart import ExpertLookup, KickstartPPO
from trainer.algos.ppo import make_ppo, weights_sha256
from trainer.algos.prll_ppo import SimilarityLookup
from trainer.algos.registry import make_model
from trainer.envs.factory import (
    DEFAULT_ENV,
    DEFAULT_POLICY_OBS,
    DEFAULT_SIM,
    EPISODE_STEPS,
    check_policy_obs,
    lanes_count,
    make_env,
    make_vec_env,
    policy_obs_identity,
    sim_identity,
)
from trainer.eval.callbacks import GuidanceLogger, LearningCurve
from trainer.eval.progress import TrainingProgress
from trainer.guidance.wrappers import SCHEDULES, LabelGuidance, MissedStep


@dataclass
class RetrainConfig:
    """Settings of the retrain stage (one method)."""

    home: str = defaults.HOME
    """Artifacts folder (LLMPPO_HOME)."""
    method: str = "il"
    """A method of the registry (pipeline/methods.py): baseline, il, rs, il+rs, prll-pr, prll-rs, prll, ellm."""
    algo: str = methods.DEFAULT_ALGO
    """Backbone (pipeline/methods.py ALGOS): ppo, dqn (meta-actions) or sac (ContinuousAction)."""
    env_id: str = DEFAULT_ENV
    timesteps: int = defaults.TIMESTEPS
    """Env steps of PPO training (~2 minutes with the fast simulator)."""
    seed: int = 0
    max_steps: int = EPISODE_STEPS
    teacher: str = "rules"
    """Whose labels to use (the label key's teacher column)."""
    prompt_version: str | None = None
    """Label prompt version; default: the only one the store has for this teacher (else say which)."""
    granularity: str = DEFAULT_GRANULARITY
    """Captioner granularity; must match the one the trajectories were labelled with."""
    beta: float = defaults.BETA
    """Imitation weight beta (eq. 1)."""
    alpha: float = defaults.ALPHA
    """Imitation penalty ratio alpha: a non-expert action costs beta*alpha (eq. 1)."""
    beta_schedule: str = defaults.BETA_SCHEDULE
    """How beta decays over training: constant | linear | exponential (from beta to beta * beta_final)."""
    beta_final: float = defaults.BETA_FINAL
    """beta at the end of training, as a fraction of beta (0 decays it away completely)."""
    shaping_gamma: float = defaults.SHAPING_GAMMA
    """Reward-shaping weight gamma (eq. 2)."""
    prll_alpha: float = defaults.PRLL_ALPHA
    """PRLL regulariser weight alpha: loss - alpha * sum_a pi(a|s) T(s, a)."""
    sigma: float = defaults.SIGMA
    """PRLL preference reward weight sigma in [0, 1]: r + sigma * 1[verdict = yes]."""
    preference: str = defaults.PREFERENCE
    """PRLL preference whose verdicts prll-rs rewards (cautious, urgent)."""
    ellm_weight: float = defaults.ELLM_WEIGHT
    """ELLM similarity reward weight: r + ellm_weight * cos (ELLM adds it at weight 1)."""
    ellm_threshold: float = defaults.ELLM_THRESHOLD
    """ELLM: the cosine above which a suggestion counts as achieved (trainer/guidance/wrappers.py SimilarityReward)."""
    kick_lambda: float = defaults.KICK_LAMBDA
    """bc+ppo: cross-entropy weight to the teacher's action after the warm-up, decaying linearly to 0."""
    kick_final: float = defaults.KICK_FINAL
    """bc+ppo: the cross-entropy weight at the end of training, as a fraction of ``kick_lambda``."""
    kick_warmup: float = defaults.KICK_WARMUP
    """bc+ppo: share of ``timesteps`` spent on value-only updates first (``warmup_steps``)."""
    name: str | None = None
    """Model name under models/; default: the method."""
    force: bool = False
    """Train even if an up-to-date model exists."""
    sim: str = DEFAULT_SIM
    """Simulator: fast (exact fast core, the default) or stock (highway-env's own code): both give the same
    trajectories, so the choice is not part of any run's identity. Or envpool (EnvPool's port, close but not
    identical): part of the identity with EnvPool's version (``sim_identity``); the learning curve still
    runs on the fast core (``exact_sim``)."""
    on_miss: str = MISS_POLICIES[0]
    """What a state without a label gets: none (no guidance term, counted as a miss) or nearest
    (the label of the closest labelled state by the caption's features, labels/table.py;
    counted as a nearest hit, apart from exact hits)."""
    policy_obs: str = DEFAULT_POLICY_OBS
    """What the policy sees: kinematics (highway-env's observation) or scene (plus the caption's slots,
    at ``granularity``); part of the model's identity when not kinematics."""
    n_envs: int | None = None
    """Envs stepped at once (one batch on the fast simulator); None: the backbone's default
    (``defaults.N_ENVS``). PPO's per-env rollout is ``ppo.n_steps // n_envs``, so the update size
    stays. Part of the identity when not 1 (``n_envs_used``), except for cloning, which steps no env."""
    only_keys: frozenset[str] | None = None
    """Train on the labels of these state keys only (labelling rounds: the keys of earlier rounds)."""
    data_runs: frozenset[str] | None = None
    """bc: the trajectory runs to clone from; default the rollout stage's (labelling rounds add their own)."""
    bc: BCConfig = field(default_factory=BCConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    sac: SACConfig = field(default_factory=SACConfig)

    def validate(self) -> None:
        methods.get(self.method).check_algo(self.algo)
        check_env_and_sim(self.env_id, self.sim, trains=self.actions, max_steps=self.max_steps)
        check_positive("timesteps", self.timesteps)
        check_n_envs(self.n_envs_used, [self.algo], self.ppo.n_steps)
        check_protocol(self.max_steps, self.seed, self.granularity)
        if self.name is not None:
            check_model_name(self.name)
        if self.beta_schedule not in SCHEDULES:
            raise BadInput(f"unknown beta schedule {self.beta_schedule!r}; use one of {', '.join(SCHEDULES)}")
        for name in ("beta", "alpha", "shaping_gamma", "prll_alpha", "sigma", "beta_final", "ellm_weight", "ellm_threshold",
                     "kick_lambda", "kick_final", "kick_warmup"):
            if not math.isfinite(getattr(self, name)):
                raise BadInput(f"{name} must be a finite number, got {getattr(self, name)}")
        for name in ("beta", "alpha", "shaping_gamma", "prll_alpha", "ellm_weight", "kick_lambda"):
            if getattr(self, name) < 0:
                raise BadInput(f"{name} must be >= 0")
        if self.spec.rounds and self.data_runs is None:
            raise BadInput(f"{self.method} trains on its own labelling rounds: run it in `llmppo experiment -m "
                           f"{self.method}`" + (", or as `llmppo rounds -m bc` (the series' last round is the DAgger "
                                                "policy)" if self.spec.clones else ""))
        if not 0 <= self.kick_warmup < 1:
            raise BadInput(f"kick_warmup is a share of the budget in [0, 1), got {self.kick_warmup}")
        if not 0 <= self.sigma <= 1:
            raise BadInput("sigma must be in [0, 1]")
        try:
            self.preference = resolve_preference(self.preference)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        if not 0 <= self.beta_final <= 1:
            raise BadInput("beta_final must be in [0, 1]")
        if not -1 <= self.ellm_threshold < 1:
            raise BadInput(f"ellm_threshold is a cosine in [-1, 1), got {self.ellm_threshold}")
        if not 0 <= self.kick_final <= 1:
            raise BadInput("kick_final must be in [0, 1]")
        if self.ppo.extractor not in EXTRACTORS:
            raise BadInput(f"unknown extractor {self.ppo.extractor!r}; use one of {', '.join(EXTRACTORS)}")
        if self.ppo.extractor != MLP and self.algo != PPO_ALGO:
            raise BadInput(f"the {self.ppo.extractor} extractor is PPO's; {self.algo} trains the MLP only")
        if self.on_miss not in MISS_POLICIES:
            raise BadInput(f"unknown miss policy {self.on_miss!r}; use one of {', '.join(MISS_POLICIES)}")
        try:
            check_policy_obs(self.policy_obs)
        except ValueError as exc:
            raise BadInput(str(exc)) from None

    @property
    def n_envs_used(self) -> int:
        """``n_envs``, or the default of this config's backbone."""
        return defaults.n_envs_of(self.algo, self.n_envs)

    @property
    def warmup_steps(self) -> int:
        """bc+ppo's value-only env steps at the start."""
        return int(self.kick_warmup * self.timesteps)

    @property
    def model_name(self) -> str:
        return self.name or methods.model_name(self.method, self.algo)

    @property
    def actions(self) -> str:
        """The env's action type: discrete meta-actions, or ContinuousAction for SAC."""
        return methods.ALGOS[self.algo].actions

    @property
    def algo_config(self):
        """The hyperparameters of this config's backbone for its ``n_envs`` (``hyperparams.per_env``)."""
        return per_env(getattr(self, self.algo), self.n_envs_used)

    @property
    def spec(self) -> methods.Method:
        return methods.get(self.method)

    @property
    def uses_labels(self) -> bool:
        return self.spec.uses_labels

    @property
    def label_tasks(self) -> list[str]:
        return self.spec.tasks

    def training_config(self) -> dict:
        algo = methods.algo_identity(self.algo)
        seen = policy_obs_identity(self.policy_obs, self.granularity)
        if self.method == methods.BASELINE:  # the rollout's baseline's identity, so either reuses the other's model
            return cards.baseline_identity(env_id=self.env_id, timesteps=self.timesteps, seed=self.seed,
                                           max_steps=self.max_steps, algo=self.algo, algo_config=getattr(self, self.algo),
                                           policy_obs_identity=seen, n_envs=self.n_envs_used,
                                           sim_identity=sim_identity(self.sim))
        d = to_jsonable(self) | {self.algo: getattr(self, self.algo).to_dict(), "n_envs": self.n_envs_used}
        for k in ("home", "name", "force", "sim", "only_keys", "data_runs", "algo", "policy_obs", "bc",
                  *(set(methods.ALGOS) - {self.algo})):
            d.pop(k)
        if self.spec.clones:  # no env step: the budget is the cloning's, not PPO's, and no envs are stepped
            d.pop("timesteps")
            d.pop("n_envs")
        if self.spec.learner != "rl":
            d["bc"] = self.bc.to_dict()
        d.update(algo)
        d.update(seen)
        if not self.spec.clones:  # the simulator only matters where envs are stepped
            d.update(sim_identity(self.sim))
        # keep only the weights this method uses, so a new setting elsewhere does not make
        # every saved model look stale
        for f in set(methods.ALL_SETTINGS) - set(self.spec.settings):
            d.pop(f)
        if "beta_schedule" in d and d.get("n_envs", 1) > 1:  # the schedule spans each env's own steps
            d["schedule_env_steps"] = methods.env_budget(self)  # (models that decayed over all steps differ)
        return cards.omit_unrecorded(d)  # models trained before a setting existed stay valid


def load_labels(cfg: RetrainConfig, art: Artifacts) -> tuple[LabelTable, dict[str, str]]:
    """Read the teacher's labels once, read-only, and close the store again.

    Returns the table and the prompt version used per task.
    """
    captioner = Captioner(CaptionerConfig(lanes_count(cfg.env_id), cfg.granularity))
    if not cfg.uses_labels:
        return LabelTable(captioner), {}
    versions_used: dict[str, str] = {}
    loaded: dict[str, dict] = {"expert": {}, "critic": {}, "suggest": {}, "prefer": {}}
    with Store(art.store, read_only=True) as store:
        for task in cfg.label_tasks:
            versions_used[task], loaded[task] = _load_task(store, cfg, task, captioner.version)
        suggestions = {}
        if "ellm" in cfg.spec.terms:  # ELLM pays per suggestion, once per episode: it needs them one by one
            suggestions = store.load_suggestion_cosines(cfg.teacher, versions_used["suggest"], ENCODER, ACTION_SENTENCES)
        if cfg.only_keys is not None:
            loaded = {task: {k: v for k, v in rows.items() if k in cfg.only_keys} for task, rows in loaded.items()}
            suggestions = {k: v for k, v in suggestions.items() if k in cfg.only_keys}
        gate = _inside_the_gate(store, cfg, loaded)
        state_features = {}
        if cfg.on_miss == "nearest":
            keys = set().union(*(rows.keys() for rows in loaded.values()))
            state_features = store.load_state_features(sorted(keys))
    expert, critic = loaded["expert"], loaded["critic"]
    similarity, preferences = loaded["suggest"], loaded["prefer"]
    digest = labels_digest(expert, critic, similarity, preferences, suggestions)
    table = LabelTable(captioner, expert, critic, similarity, preferences, suggestions, digest, cfg.on_miss,
                       state_features, gate)
    return table, versions_used


def _prompt_version(store: Store, cfg: RetrainConfig, task: str) -> str:
    """The prompt version whose ``task`` labels to read: the config's, else the only one the store has."""
    available = store.prompt_versions(task, cfg.teacher)
    if cfg.prompt_version:
        return cfg.prompt_version
    if len(available) == 1:
        return available[0]
    if not available:
        teachers = store.teachers(task)
        raise BadInput(f"the store has no {task} labels of teacher {cfg.teacher!r} "
                       f"(it has: {', '.join(teachers) or 'none'}); run `llmppo label` first")
    raise BadInput(f"teacher {cfg.teacher!r} has {task} labels under several prompt versions "
                   f"({', '.join(available)}); pick one with --prompt-version")


def _load_task(store: Store, cfg: RetrainConfig, task: str, captioner_version: str) -> tuple[str, dict]:
    """One task's labels and their prompt version; BadInput when another captioner made them, or there are none."""
    pv = _prompt_version(store, cfg, task)
    made_with = store.label_captioners(task, cfg.teacher, pv)
    if captioner_version not in made_with:
        raise BadInput(f"the {task} labels of teacher {cfg.teacher!r} were captioned with "
                       f"{', '.join(made_with) or 'no known captioner'}, but retraining on {cfg.env_id} "
                       f"at {cfg.granularity} granularity captions with {captioner_version}: "
                       "roll out and label with the same --env and --granularity")
    rows = {
        "expert": lambda: store.load_expert(cfg.teacher, pv),
        "critic": lambda: store.load_critic(cfg.teacher, pv),
        "suggest": lambda: store.load_similarity(cfg.teacher, pv),
        "prefer": lambda: store.load_preferences(cfg.teacher, pv, cfg.preference),
    }[task]()
    if not rows:
        what = {"suggest": "similarity (run label with --tasks suggest)",
                "prefer": f"{cfg.preference} preference"}.get(task, task)
        raise BadInput(f"no {what} labels of teacher {cfg.teacher!r} under prompt version {pv!r}")
    return pv, rows


def _inside_the_gate(store: Store, cfg: RetrainConfig, loaded: dict[str, dict]) -> str | None:
    """The gate PRLL's labels were asked under (None without them); drops, in ``loaded``, the rows of a
    gated task that lie outside it."""
    if not (loaded["suggest"] or loaded["prefer"]):
        return None
    gate = store.label_gate(cfg.teacher) or DEFAULT_GATE  # PRLL's labels exist inside this gate only: a lookup
    for task, gated in cfg.spec.label_needs.items():  # outside it is "gated", not a miss
        if gated and loaded[task]:  # rows asked outside the gate for ELLM are not PRLL's: drop them,
            features = store.load_state_features(list(loaded[task]))  # so its labels (and digest) stay its own
            loaded[task] = {k: v for k, v in loaded[task].items()
                            if k in features and gate_passes(gate, coarse_slots(features[k]))}
    return gate


@dataclass(frozen=True)
class CurveSpec:
    """Learning-curve evaluation during training: ``episodes`` greedy episodes every ``every`` steps."""

    every: int
    episodes: int

    def to_dict(self) -> dict:
        return {"every": self.every, "episodes": self.episodes, "seed_base": CURVE.base}


def train(cfg: RetrainConfig, position: int = 0, log=print, curve: CurveSpec | None = None,
          progress: bool = True, labels: tuple[LabelTable, dict[str, str]] | None = None,
          data=None, label_cost: dict | None = None) -> dict:
    """Train one method and save ``models/<name>.zip`` + card; skip if already up to date.

    With ``curve``, the policy is also evaluated during training (``LearningCurve``): the
    points go to the card, and SB3's logger writes them as CSV and TensorBoard events under
    ``logs/<name>/``. The curve does not change training (greedy actions, their own env).
    ``labels`` is what ``load_labels`` returns, for callers that already read the store; ``data``
    (pipeline/stages/cloning.py) and ``label_cost`` likewise, for callers that read the trajectories already.
    """
    cfg.validate()
    art = Artifacts(cfg.home)
    table, prompt_versions = labels or load_labels(cfg, art)
    data = cloned_data(cfg, art, table, data)
    wanted = cfg.training_config() | ({"prompt_versions": prompt_versions} if cfg.uses_labels else {})
    if data is not None:  # the steps it clones are part of what the model is
        wanted["data"] = data.digest
    wanted_curve = curve.to_dict() if curve else None
    card = None if cfg.force else cards.up_to_date_card(art, cfg.model_name, wanted, table.digest or None,
                                                        wanted_curve, remedy="train it again with --force")
    if card is not None:
        log(f"retrain: {art.model(cfg.model_name)} is up to date (same config and labels); use --force to train again")
        return {"name": cfg.model_name, "skipped": True, "card": card}
    started_at = datetime.now(timezone.utc)
    started = time.time()
    venv = make_vec_env(cfg.env_id, n_envs=cfg.n_envs_used, seed=cfg.seed, max_steps=cfg.max_steps, wrap=cfg.spec.wrapper(cfg, table),
                         sim=cfg.sim, actions=cfg.actions, policy_obs=cfg.policy_obs, granularity=cfg.granularity)
    model, lookup, kick = build_model(cfg, venv, table)
    stats, callbacks, learning_curve = training_callbacks(cfg, art, model, curve, progress, position)
    if label_cost is None and cfg.uses_labels and data is None:  # what the labels' states cost to visit
        label_cost = cloning.label_data_cost(art, table.captioner.version)
    cloned = fit(cfg, model, data, callbacks, log)
    missed = missed_states(venv, lookup)
    venv.close()
    count_lookups(stats, lookup, kick)
    seconds = time.time() - started
    save_model(model, art.model(cfg.model_name))
    card = model_card(cfg, art, table, prompt_versions, wanted, model, seconds, started_at, stats.summary(),
                      curve_record(wanted_curve, learning_curve, curve), cloned, data, label_cost)
    atomic_write_json(art.model_card(cfg.model_name), card)
    return {"name": cfg.model_name, "skipped": False, "card": card, "missed_states": missed}


def cloned_data(cfg: RetrainConfig, art: Artifacts, table: LabelTable, data=None):
    """What a cloning method clones (``data`` when the caller read it already); None for RL methods."""
    if cfg.spec.learner == "rl":
        return None
    return data if data is not None else cloning.load(art, table, cfg.policy_obs, cfg.data_runs)


def training_callbacks(cfg: RetrainConfig, art: Artifacts, model, curve: CurveSpec | None, progress: bool,
                       position: int) -> tuple[GuidanceLogger, list, LearningCurve | None]:
    """The guidance counts, the progress bar and the learning curve: (stats, every callback, the curve or None)."""
    stats = GuidanceLogger()
    callbacks = [stats]
    if progress:
        callbacks.append(TrainingProgress(cfg.timesteps, f"retrain {cfg.model_name}", position))
    learning_curve = curve_callback(cfg, art, model, curve) if curve and not cfg.spec.clones else None
    if learning_curve is not None:
        callbacks.append(learning_curve)
    return stats, callbacks, learning_curve


def fit(cfg: RetrainConfig, model, data, callbacks: list, log) -> dict | None:
    """Clone the data into the policy (cloning methods and bc+ppo), then learn with RL (all but cloning);
    returns the cloning's summary, or None."""
    cloned = None
    if data is not None:
        cloned = clone(model.policy, data.obs, data.actions, data.keys, cfg.bc, cfg.seed)
        if cfg.spec.learner == "kickstart":
            log(f"retrain: {cfg.model_name}: the actor starts from behaviour cloning ({cloned['labelled_steps']} "
                f"labelled steps, {100 * cloned['train_agreement']:.1f}% agreement); then {cfg.warmup_steps} steps of "
                f"value-only updates and PPO with a cross-entropy weight {cfg.kick_lambda:g} decaying to "
                f"{cfg.kick_final * cfg.kick_lambda:g}")
    if not cfg.spec.clones:
        model.learn(cfg.timesteps, callback=callbacks)
    return cloned


def count_lookups(stats: GuidanceLogger, lookup: SimilarityLookup | None, kick: ExpertLookup | None) -> None:
    """Add the regulariser's and the cross-entropy's lookups to the wrappers' counts."""
    if lookup is not None:  # the regulariser's lookups, beside the wrappers' ones
        stats.hits["prll_reg"] += lookup.hits
        stats.nearest["prll_reg"] += lookup.nearest
        stats.misses["prll_reg"] += lookup.misses
        stats.gated["prll_reg"] += lookup.gated
    if kick is not None:  # the cross-entropy's lookups
        stats.hits["kickstart"] += kick.hits
        stats.misses["kickstart"] += kick.misses


def save_model(model, path) -> None:
    """Save under a temporary name, then rename into place: a killed training leaves no model."""
    tmp = temp_path_for(path)
    model.save(str(tmp))
    os.replace(tmp, path)


def curve_record(wanted_curve: dict | None, learning_curve: LearningCurve | None, curve: CurveSpec | None) -> dict | None:
    """The card's ``learning_curve``: the spec and its points (none for a cloning method), or None without a curve."""
    if learning_curve:
        return {"spec": wanted_curve, "points": learning_curve.points}
    return {"spec": wanted_curve, "points": []} if curve else None


def model_card(cfg: RetrainConfig, art: Artifacts, table: LabelTable, prompt_versions: dict, wanted: dict, model,
               seconds: float, started_at: datetime, guidance: dict, learning_curve: dict | None, cloned: dict | None,
               data, label_cost: dict | None) -> dict:
    """The card saved beside the model: its config, labels, guidance counts, curve and cost."""
    return cards.model_card(
        name=cfg.model_name, training=wanted, teacher=cfg.teacher if cfg.uses_labels else None,
        labels_digest=table.digest or None, path=art.model(cfg.model_name), weights_sha256=weights_sha256(model),
        train_seconds=seconds,
        labels_loaded={"expert": len(table.expert), "critic": len(table.critic),
                       "similarity": len(table.similarity), "preferences": len(table.preferences)},
        prompt_versions=prompt_versions,
        captioner=table.captioner.version,
        policy_obs=cfg.policy_obs,
        guidance=guidance,
        sim=cfg.sim,
        learning_curve=learning_curve,
        **({"bc": cloned, "data_runs": data.runs} if cloned else {}),
        env_steps={"training": 0 if cfg.spec.clones else cfg.timesteps,
                   **(data.env_steps if data else label_cost or {})},
        steps_per_second=None if cfg.spec.clones else round(cfg.timesteps / seconds, 2),
        started_at=started_at.isoformat(),
    )


def curve_callback(cfg: RetrainConfig, art: Artifacts, model, curve: CurveSpec):
    """The learning curve's callback; SB3's logger writes its points as CSV and TensorBoard events."""
    log_dir = art.logs / cfg.model_name
    shutil.rmtree(log_dir, ignore_errors=True)  # the logs describe the model being trained now
    model.set_logger(configure(str(log_dir), ["csv", "tensorboard"]))
    return LearningCurve(lambda: make_env(cfg.env_id, cfg.max_steps, sim=exact_sim(cfg.sim), actions=cfg.actions,
                                          policy_obs=cfg.policy_obs, granularity=cfg.granularity),
                         curve.every, curve.episodes)


def build_model(cfg: RetrainConfig, venv, table: LabelTable):
    """The model a method trains, seeded: its backbone (PRLL's subclass when it has the regulariser), or
    KickstartPPO for bc+ppo. Returns (model, the regulariser's lookup or None, the kickstart lookup or None)."""
    lookup = SimilarityLookup(table) if cfg.spec.uses_prll_loss else None
    if cfg.spec.learner != "kickstart":
        return make_model(cfg.algo, venv, cfg.seed, cfg.algo_config, cfg.prll_alpha, lookup), lookup, None
    kick = ExpertLookup(table)
    model = make_ppo(venv, seed=cfg.seed, config=cfg.algo_config, algo=KickstartPPO, kick_lambda=cfg.kick_lambda,
                     kick_final=cfg.kick_final, warmup_steps=cfg.warmup_steps, total_steps=cfg.timesteps, expert_fn=kick)
    return model, lookup, kick


def missed_states(venv, lookup: SimilarityLookup | None = None) -> dict:
    """The first missed step of every state key the guidance wrappers (or PRLL's regulariser) found no label for.

    A state only the regulariser missed has no step record (it sees observations in batches):
    its row is (obs, action -1, reward 0, no flags, speed 0, episode -1, step -1).
    """
    missed: dict[str, tuple] = {}
    for env in venv.envs:
        while isinstance(env, gym.Wrapper):
            if isinstance(env, LabelGuidance):
                for key, step in env.missed.items():
                    missed.setdefault(key, step)
            env = env.env
    for key, obs in (lookup.missed.items() if lookup is not None else ()):
        missed.setdefault(key, MissedStep(obs, -1, 0.0, False, False, False, 0.0, -1, -1))
    return missed


def describe(result: dict) -> str:
    card = result["card"]
    g = card.get("guidance") or {}
    head = f"retrain: {card['name']}: {card['training'].get('timesteps', 0)} steps in {card['train_seconds']} s"
    if result["skipped"]:
        head = f"retrain: {card['name']}: up to date"
    if not card.get("teacher"):
        return head + " (no labels used)"
    if card.get("bc") and methods.get(card["training"].get("method", "il")).clones:
        b = card["bc"]
        held = "n/a" if b["heldout_agreement"] is None else f"{100 * b['heldout_agreement']:.1f}%"
        return (f"retrain: {card['name']}: {'up to date' if result['skipped'] else 'cloned'} from {b['labelled_steps']} "
                f"labelled steps of {b['keys']} keys ({b['best_epoch']} of {b['epochs']} epochs); agreement with the "
                f"teacher {100 * b['train_agreement']:.1f}% on its training steps, {held} on {b['heldout_keys']} held-out "
                f"keys; 0 env steps (the data cost {card['env_steps'].get('rollouts', 0)} rollout steps)")
    nearest, gated = g.get("nearest") or {}, g.get("gated") or {}
    terms = sorted(set(g["hits"]) | set(g["misses"]) | set(nearest) | set(gated))
    rates = []
    for t in terms:
        h, n, m = g["hits"].get(t, 0), nearest.get(t, 0), g["misses"].get(t, 0)
        near = f", {n} nearest {100 * n / max(h + n + m, 1):.1f}%" if n else ""
        out = f", {gated[t]} outside the gate" if gated.get(t) else ""
        rates.append(f"{t} {100 * h / max(h + n + m, 1):.1f}% ({h} hits{near}, {m} misses{out})")
    seen = f" over {g['distinct_keys_seen']} distinct state keys seen" if g.get("distinct_keys_seen") else ""
    loaded = ", ".join(f"{n} {k}" for k, n in card["labels_loaded"].items() if n)
    return f"{head}; label hit rate {'; '.join(rates)}{seen}; labelled keys loaded: {loaded}"


def _record(art: Artifacts, results: list[dict], log) -> None:
    """Write one ``runs`` row per trained model (teacher_calls is 0 by construction)."""
    fresh = [r for r in results if not r["skipped"]]
    if not fresh:
        return
    try:
        with Store(art.store) as store:
            for r in fresh:
                card = r["card"]
                started = datetime.fromisoformat(card["started_at"])
                store.record_run(f"{Stage.RETRAIN}-{card.get('weights_sha256', card['model_sha256'])[:10]}", Stage.RETRAIN,
                                 card["training"] | {"name": card["name"], "guidance": card["guidance"]},
                                 started, "ok", 0)
    except StoreBusyError as exc:
        log(f"retrain: warning: runs not recorded ({exc})")


def _train_in_worker(args):
    cfg, position = args
    return train(cfg, position=position, log=lambda msg: None)


def run(cfg: RetrainConfig, methods: list[str] | None = None, jobs: int = 1, log=print) -> list[dict]:
    """Train each method (the config's own, or ``methods``), ``jobs`` at a time in processes.

    Two trainings side by side use both cores of this machine; one training is single-threaded.
    The store is opened only to read the labels and to record the runs; each open waits for it
    (``STAGE_WAIT_S``, or ``LLMPPO_STORE_WAIT``) while another process holds it.
    """
    check_positive("jobs", jobs)
    configs = [replace(cfg, method=m, name=None if len(methods or []) > 1 else cfg.name) for m in (methods or [cfg.method])]
    for c in configs:
        c.validate()
    art = Artifacts(cfg.home)
    with waiting(STAGE_WAIT_S, log):
        if any(c.uses_labels for c in configs):
            load_labels(next(c for c in configs if c.uses_labels), art)  # fail fast, before any worker starts
        if jobs <= 1 or len(configs) == 1:
            results = [train(c, log=log) for c in configs]
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(jobs, len(configs)), mp_context=ctx,
                                     initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
                results = list(pool.map(_train_in_worker, [(c, i) for i, c in enumerate(configs)]))
        for r in results:
            log(describe(r))
        _record(art, results, log)
    return results
