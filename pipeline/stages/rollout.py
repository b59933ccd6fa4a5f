"""Stage 1, rollout: train (or reuse) a baseline PPO, roll it out, write steps to Parquet.

Output: ``trajectories/run=<run_id>/part-<n>.parquet``, one row per env step with the
columns of ``pipeline/trajectories.py`` and the ``state_key`` of the observation the action was taken in.
The run id is a hash of the config and the baseline model's weights, so a second run with
the same inputs finds its parts and writes nothing; a killed run resumes at the first
missing part (each part is written to a hidden temp file and renamed).

Under ``--sim envpool`` the baseline trains on EnvPool and the episodes roll out on the exact core
(``labels.vocab.exact_sim``): every row is the exact core's, whatever the policy was trained on.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import pyarrow.parquet as pq
from stable_baselines3 import PPO
from tqdm import tqdm

from labels import vocab
from labels.caption import action as action_captioner
from labels.caption.scene import Captioner, CaptionerConfig
from labels.store import StoreBusyError
from labels.store.connection import part_name
from labels.vocab import DEFAULT_GRANULARITY, ROLLOUT, ROUND_EPISODES, SeedRange, data_range, exact_sim
from pipeline import cards, defaults, methods, trajectories
from pipeline.infra.common import (
    Artifacts,
    BadInput,
    atomic_write_json,
    check_env_and_sim,
    check_n_envs,
    check_positive,
    check_protocol,
    config_hash,
    temp_path_for,
    to_jsonable,
    versions,
)
from pipeline.records import Stage, Store
from trainer.algos.hyperparams import PPOConfig, per_env
from trainer.algos.ppo import make_ppo, weights_sha256
from trainer.envs.factory import (
    DEFAULT_ENV,
    DEFAULT_POLICY_OBS,
    DEFAULT_SIM,
    EPISODE_STEPS,
    check_policy_obs,
    env_config,
    lanes_count,
    make_env,
    make_vec_env,
    policy_obs_identity,
    sim_identity,
)
from trainer.eval.callbacks import GuidanceLogger
from trainer.eval.progress import TrainingProgress


@dataclass
class RolloutConfig:
    """Settings of the rollout stage."""

    home: str = defaults.HOME
    """Artifacts folder (LLMPPO_HOME)."""
    env_id: str = DEFAULT_ENV
    """highway-v0 (default, the paper's env) or highway-fast-v0."""
    timesteps: int = defaults.ROLLOUT_TIMESTEPS
    """Env steps to train the baseline PPO for (when models/baseline.zip is missing or stale)."""
    episodes: int = defaults.ROLLOUT_EPISODES
    """Episodes to roll out and write."""
    seed: int = 0
    """Training seed of the baseline PPO."""
    max_steps: int = EPISODE_STEPS
    """Policy steps per episode at most (the paper: 30)."""
    episodes_per_part: int = 10
    """Episodes per Parquet part file (the unit of resume)."""
    deterministic: bool = False
    """Roll out the baseline's greedy action; sampling (the default) covers more states to label."""
    granularity: str = DEFAULT_GRANULARITY
    """Captioner granularity for the state keys: coarse | fine."""
    sim: str = DEFAULT_SIM
    """Simulator: fast (exact fast core, the default) or stock (highway-env's own code): both give the same
    trajectories, so the choice is not part of any identity. Or envpool: the baseline trains on EnvPool (part of
    its identity, ``sim_identity``) and the episodes still roll out on the exact core (``exact_sim``)."""
    policy_obs: str = DEFAULT_POLICY_OBS
    """What the baseline policy sees: kinematics or scene (plus the caption's slots). The Parquet ``obs``
    column is the Kinematics observation either way; a scene run's identity names it."""
    n_envs: int = defaults.N_ENVS[vocab.PPO]
    """Envs the baseline PPO trains on at once (one batch on the fast simulator; RetrainConfig.n_envs)."""
    data_seed: int | None = None
    """A protocol's training seed whose own data this is: episodes roll out on ``data_range(data_seed)``
    (labels/vocab.py) instead of the shared rollout seeds; None: the rollout seeds 20000+i."""
    ppo: PPOConfig = field(default_factory=PPOConfig)

    @property
    def seeds(self) -> SeedRange:
        """The seed range the episodes roll out on."""
        return ROLLOUT if self.data_seed is None else data_range(self.data_seed)

    def validate(self) -> None:
        check_env_and_sim(self.env_id, self.sim, trains=methods.ALGOS[vocab.PPO].actions, max_steps=self.max_steps)
        if self.data_seed is not None:
            try:
                data_range(self.data_seed)
            except ValueError as exc:
                raise BadInput(str(exc)) from None
        check_n_envs(self.n_envs, [vocab.PPO], self.ppo.n_steps)
        try:
            check_policy_obs(self.policy_obs)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        for name in ("timesteps", "episodes", "episodes_per_part"):
            check_positive(name, getattr(self, name))
        check_protocol(self.max_steps, self.seed, self.granularity)
        if self.episodes > ROUND_EPISODES:
            raise BadInput(f"episodes must be at most {ROUND_EPISODES}: labelling round 1 rolls out episodes "
                           f"{ROUND_EPISODES}+i of the rollout seeds, so a longer rollout would share its seeds")


def identity_config(cfg: RolloutConfig) -> dict:
    """The settings that make a rollout what it is: not where it is stored, not which simulator (the rows are
    the exact core's; a baseline trained on EnvPool has other weights, which the run id hashes)."""
    d = {k: v for k, v in to_jsonable(cfg).items() if k not in ("sim", "policy_obs", "n_envs", "data_seed")} | {"home": None}
    d["ppo"] = cfg.ppo.to_dict()  # what a card records of it: an MLP's extractor left out, as before the setting
    if cfg.data_seed is not None:  # runs from before the setting keep their ids
        d["data_seed"] = cfg.data_seed
    return d | policy_obs_identity(cfg.policy_obs, cfg.granularity) | cards.omit_unrecorded({"n_envs": cfg.n_envs})


def baseline_training_config(cfg: RolloutConfig) -> dict:
    return cards.baseline_identity(env_id=cfg.env_id, timesteps=cfg.timesteps, seed=cfg.seed, max_steps=cfg.max_steps,
                                   algo=vocab.PPO, algo_config=cfg.ppo,
                                   policy_obs_identity=policy_obs_identity(cfg.policy_obs, cfg.granularity),
                                   n_envs=cfg.n_envs, sim_identity=sim_identity(cfg.sim))


def ensure_baseline(cfg: RolloutConfig, art: Artifacts, log=print):
    """Load models/baseline.zip if it was trained with this config (simulator included), else train it on
    ``cfg.sim`` and save it."""
    wanted = baseline_training_config(cfg)
    path, card_path = art.model("baseline"), art.model_card("baseline")
    card = cards.up_to_date_card(art, "baseline", wanted, None, None, remedy="delete both files to train the baseline again")
    if card is not None:
        log(f"rollout: reusing {path} (trained with the same config)")
        model = PPO.load(str(path), device="cpu")
        card.setdefault("weights_sha256", weights_sha256(model))
        return model, card
    if path.exists() and card_path.exists():
        log(f"rollout: {path} was trained with another config; training a new baseline")
    started = time.time()
    venv = make_vec_env(cfg.env_id, n_envs=cfg.n_envs, seed=cfg.seed, max_steps=cfg.max_steps, sim=cfg.sim,
                        policy_obs=cfg.policy_obs, granularity=cfg.granularity)
    model = make_ppo(venv, seed=cfg.seed, config=per_env(cfg.ppo, cfg.n_envs))
    stats = GuidanceLogger()
    model.learn(cfg.timesteps, callback=[stats, TrainingProgress(cfg.timesteps, "baseline PPO")])
    venv.close()
    tmp = temp_path_for(path)
    model.save(str(tmp))
    os.replace(tmp, path)  # the temp name ends in .tmp, so SB3 does not append .zip
    card = cards.model_card(name="baseline", training=wanted, teacher=None, labels_digest=None, path=path,
                            weights_sha256=weights_sha256(model), train_seconds=time.time() - started,
                            policy_obs=cfg.policy_obs, sim=cfg.sim)
    atomic_write_json(card_path, card)
    log(f"rollout: trained baseline PPO for {cfg.timesteps} steps on {cfg.sim} in {card['train_seconds']} s -> {path}")
    return model, card


def part_seed(seed: int, first_episode: int) -> int:
    """The policy's random seed for the part starting at ``first_episode``: its sampled actions repeat per part."""
    return seed * 1_000_003 + first_episode


def roll_out_part(model, cfg: RolloutConfig, run_id: str, episodes: range, captioner: Captioner) -> dict:
    """Roll out the given episodes on the exact core; return Parquet columns. Seeds make it repeatable."""
    # A SAC policy drives with ContinuousAction; its ``action`` column holds the meta-action its
    # action caption reads as (labels/caption/action.py), so the column means one thing for all.
    continuous = isinstance(model.action_space, gym.spaces.Box)
    env = make_env(cfg.env_id, cfg.max_steps, sim=exact_sim(cfg.sim),
                   actions="continuous" if continuous else "discrete", policy_obs=cfg.policy_obs,
                   granularity=cfg.granularity)
    model.set_random_seed(part_seed(cfg.seed, episodes.start))
    cols = trajectories.empty_columns()
    for episode in episodes:
        seed = cfg.seeds.seed(episode)
        obs, _ = env.reset(seed=seed)
        done, step = False, 0
        while not done:
            key, text, features = captioner.describe(obs)
            action, _ = model.predict(obs, deterministic=cfg.deterministic)
            next_obs, reward, terminated, truncated, info = env.step(action if continuous else int(action))
            action = action_captioner.meta_action(action) if continuous else action
            trajectories.add_row(cols, run_id=run_id, episode=episode, step=step, seed=seed, obs=obs, action=action,
                                 reward=reward, terminated=terminated, truncated=truncated,
                                 crashed=info.get("crashed", False), speed=info.get("speed", 0.0),
                                 features=features, key=key, caption=text)
            obs, step, done = next_obs, step + 1, terminated or truncated
    env.close()
    return cols


def run(cfg: RolloutConfig, log=print) -> dict:
    """Train or reuse the baseline, then write every missing Parquet part of this run."""
    cfg.validate()
    art = Artifacts(cfg.home)
    model, card = ensure_baseline(cfg, art, log)
    summary = roll_out_policy(model, card["weights_sha256"], "baseline", cfg, art, log=log)
    record_rollout(art, summary["run_id"], cfg, summary, log)
    return summary


def _rollout_run(weights_sha256: str, policy: str, cfg: RolloutConfig, captioner: Captioner, first_episode: int,
                 extra: dict | None) -> tuple[str, dict]:
    """A rollout's run id (from its config, the policy's weights, the captioner and the first episode) and the
    metadata every part carries."""
    identity = {"config": identity_config(cfg), "weights": weights_sha256, "captioner": captioner.version}
    if first_episode:
        identity["first_episode"] = first_episode
    if extra:  # a labelling round's rollout belongs to its series and config, even at equal weights
        identity["extra"] = extra
    metadata = {
        "env_id": cfg.env_id,
        "env_config": env_config(cfg.env_id, cfg.max_steps),
        "captioner_version": captioner.version,
        "versions": versions(),
        "policy": policy,
        "weights_sha256": weights_sha256,
        **({"first_episode": first_episode} if first_episode else {}),
        **(extra or {}),
    }
    return f"{Stage.ROLLOUT}-" + config_hash(identity), metadata


def roll_out_policy(model, weights_sha256: str, policy: str, cfg: RolloutConfig, art: Artifacts,
                    first_episode: int = 0, extra: dict | None = None, log=print) -> dict:
    """Write every missing part of a rollout of ``model``: episodes ``first_episode + i`` of the rollout seeds.

    The run id hashes the config, the policy's weights, the captioner version and the first
    episode, so a second call finds its parts and writes nothing. Labelling rounds
    (pipeline/stages/rounds.py) roll out their retrained policies through here, on episodes of
    their own (``labels.vocab.round_first_episode``); ``extra`` goes into the metadata.
    """
    captioner = Captioner(CaptionerConfig(lanes_count(cfg.env_id), cfg.granularity))
    run_id, metadata = _rollout_run(weights_sha256, policy, cfg, captioner, first_episode, extra)
    out_dir = art.run_dir(run_id)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "_config.json", {"run_id": run_id, "config": to_jsonable(cfg), **metadata})
    last = first_episode + cfg.episodes
    parts = [range(s, min(s + cfg.episodes_per_part, last)) for s in range(first_episode, last, cfg.episodes_per_part)]
    written = skipped = steps = 0
    started = time.time()
    bar = tqdm(total=cfg.episodes, desc=f"rollout {policy}", unit="ep", file=sys.stderr, disable=None)
    for n, episodes in enumerate(parts):
        path = out_dir / part_name(n)
        if path.exists():
            skipped += 1
            bar.update(len(episodes))
            continue
        cols = roll_out_part(model, cfg, run_id, episodes, captioner)
        tmp = temp_path_for(path)
        pq.write_table(trajectories.part_table(cols, metadata), tmp)
        os.replace(tmp, path)
        written += 1
        steps += len(cols["step"])
        bar.update(len(episodes))
    bar.close()
    seconds = time.time() - started
    summary = {
        "run_id": run_id,
        "parts_written": written,
        "parts_skipped": skipped,
        "steps_written": steps,
        "seconds": round(seconds, 1),
        "path": str(out_dir),
    }
    atomic_write_json(out_dir / "_summary.json", summary)
    if written == 0:
        log(f"rollout: {run_id} is complete ({skipped} parts); nothing to do")
    else:
        log(f"rollout: wrote {written} parts ({steps} steps, {steps / max(seconds, 1e-9):.1f} steps/s) to {out_dir}")
    return summary


def write_states(states: dict[str, tuple], run_id: str, cfg: RolloutConfig, art: Artifacts, metadata: dict) -> Path:
    """Write single env steps (no whole episodes) as a one-part trajectory run, atomically.

    ``states``: state key -> its ``MissedStep`` (trainer/guidance/wrappers.py), e.g. the first step of each key a retraining found no label for. The
    rows have ``seed`` -1 (training episodes are not seeded one by one) and are what the
    label stage needs: a state key and its observation. A state only PRLL's regulariser
    missed has no step record: action, episode and step -1 (nothing reads them).
    """
    captioner = Captioner(CaptionerConfig(lanes_count(cfg.env_id), cfg.granularity))
    out_dir = art.run_dir(run_id)
    out_dir.mkdir(parents=True, exist_ok=True)
    metadata = {"env_id": cfg.env_id, "env_config": env_config(cfg.env_id, cfg.max_steps),
                "captioner_version": captioner.version, "versions": versions(), **metadata}
    atomic_write_json(out_dir / "_config.json", {"run_id": run_id, "config": to_jsonable(cfg), **metadata})
    cols = trajectories.empty_columns()
    for key in sorted(states):
        missed = states[key]
        key2, text, features = captioner.describe(missed.obs)
        if key2 != key:
            raise ValueError(f"state {key} recaptions as {key2}: not this run's captioner")
        trajectories.add_row(cols, run_id=run_id, episode=missed.episode, step=missed.step, seed=-1, obs=missed.obs,
                             action=missed.action, reward=missed.reward, terminated=missed.terminated,
                             truncated=missed.truncated, crashed=missed.crashed, speed=missed.speed,
                             features=features, key=key, caption=text)
    path = out_dir / part_name(0)
    tmp = temp_path_for(path)
    pq.write_table(trajectories.part_table(cols, metadata), tmp)
    os.replace(tmp, path)
    return path


def record_rollout(art: Artifacts, run_id: str, cfg: RolloutConfig, summary: dict, log) -> None:

    try:
        with Store(art.store) as store:
            store.record_run(run_id, Stage.ROLLOUT, to_jsonable(cfg) | {"summary": summary},
                             datetime.now(timezone.utc), "ok")
    except StoreBusyError as exc:
        log(f"rollout: warning: run not recorded in the store ({exc})")
