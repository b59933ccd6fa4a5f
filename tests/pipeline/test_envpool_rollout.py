"""``rollout --sim envpool`` and ``rounds --sim envpool``: the training runs on EnvPool, every trajectory row is the
exact core's (the same policy rolled out with ``--sim fast`` writes the same bytes), a baseline trained on one
simulator never serves the other, and the run ids of fast and stock rollouts stay what they were."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from cli_runner import llmppo

from labels.caption.scene import Captioner, CaptionerConfig
from labels.vocab import round_first_episode
from pipeline.infra.common import Artifacts, config_hash
from pipeline.records import Store
from pipeline.stages import retrain, rollout
from pipeline.stages.rollout import RolloutConfig, baseline_training_config, roll_out_policy
from pipeline.stages.rounds import RoundsConfig, config_id_of
from trainer.algos.ppo import weights_sha256
from trainer.algos.registry import load_model
from trainer.envs.factory import lanes_count, make_env, make_vec_env

ENV = "highway-fast-v0"  # the tiny home's env (tests/conftest.py)
ENVPOOL = {"sim": "envpool", "envpool": "1.2.5"}


def _spy(monkeypatch, module, name: str, real) -> list[str]:
    """The ``sim`` of every ``module.name`` call (the env builders a stage imported)."""
    sims: list[str] = []
    monkeypatch.setattr(module, name, lambda *a, **kw: sims.append(kw["sim"]) or real(*a, **kw))
    return sims


def _run_ids(home) -> set[str]:
    return {p.name.removeprefix("run=") for p in (home / "trajectories").iterdir()}


def _same_parts(home_a, home_b, run_id: str) -> None:
    """The run's Parquet parts in both homes are the same files, byte for byte (rows and metadata)."""
    a, b = (sorted((h / "trajectories" / f"run={run_id}").glob("part-*.parquet")) for h in (home_a, home_b))
    assert [p.name for p in a] == [p.name for p in b] and a
    for pa, pb in zip(a, b):
        assert pq.read_table(pa).equals(pq.read_table(pb)), pa.name
        assert pa.read_bytes() == pb.read_bytes(), pa.name


def test_rollout_on_envpool_trains_there_records_on_the_exact_core_and_never_shares_a_baseline(tmp_path, monkeypatch):
    home, exact = tmp_path / "home", tmp_path / "exact"
    trained = _spy(monkeypatch, rollout, "make_vec_env", make_vec_env)
    recorded = _spy(monkeypatch, rollout, "make_env", make_env)
    args = ("rollout", "--env", ENV, "--timesteps", "256", "--episodes", "2")
    r = llmppo(home, *args)
    assert r.exit_code == 0, r.stderr
    fast_card = json.loads((home / "models" / "baseline.json").read_text())
    (fast_run,) = _run_ids(home)

    r = llmppo(home, *args, "--sim", "envpool")
    assert r.exit_code == 0, r.stderr
    assert "trained with another config; training a new baseline" in r.stderr  # the fast one is not reused
    card = json.loads((home / "models" / "baseline.json").read_text())
    assert card["sim"] == "envpool" and card["training"] == fast_card["training"] | ENVPOOL
    (pool_run,) = _run_ids(home) - {fast_run}  # another baseline, another run
    assert trained == ["fast", "envpool"] and set(recorded) == {"fast"}  # trained on EnvPool, recorded on fast

    # the same baseline rolled out with --sim fast: the same run id and the same rows, byte for byte
    model = load_model("ppo", str(home / "models" / "baseline.zip"))
    assert weights_sha256(model) == card["weights_sha256"]
    cfg = RolloutConfig(home=str(exact), env_id=ENV, timesteps=256, episodes=2, sim="fast")
    summary = roll_out_policy(model, card["weights_sha256"], "baseline", cfg, Artifacts(cfg.home), log=lambda m: None)
    assert summary["run_id"] == pool_run and summary["parts_written"] == 1
    _same_parts(home, exact, pool_run)

    # and back: the envpool baseline does not serve a fast request; the fast one trains again to its own run
    r = llmppo(home, *args)
    assert r.exit_code == 0, r.stderr
    assert "training a new baseline" in r.stderr and f"{fast_run} is complete" in r.stderr
    assert json.loads((home / "models" / "baseline.json").read_text())["training"] == fast_card["training"]


def test_rounds_on_envpool_retrain_there_and_roll_out_on_the_exact_core(labelled_copy, tmp_path, monkeypatch):
    trained = _spy(monkeypatch, retrain, "make_vec_env", make_vec_env)
    recorded = _spy(monkeypatch, rollout, "make_env", make_env)
    r = llmppo(labelled_copy, "rounds", "--rounds", "1", "-m", "il", "--env", ENV, "--timesteps", "256",
               "--episodes", "2", "--sim", "envpool")
    assert r.exit_code == 0, r.stderr
    assert trained == ["envpool"] and set(recorded) == {"fast"}
    cfg = RoundsConfig(home=str(labelled_copy), rounds=1, method="il", env_id=ENV, timesteps=256, episodes=2,
                       sim="envpool")
    with Store(Artifacts(cfg.home).store, read_only=True) as store:
        (row,) = store.rounds(cfg.series).values()
    assert row["config"] == cfg.identity() and row["config"]["sim"] == "envpool"
    name = cfg.retrain_config(1, frozenset()).model_name
    card = json.loads((labelled_copy / "models" / f"{name}.json").read_text())
    assert card["sim"] == "envpool" and card["training"]["sim"] == "envpool"

    # the round's policy rolled out with --sim fast on the round's episodes writes the same run, byte for byte
    exact = tmp_path / "exact"
    model = load_model("ppo", str(labelled_copy / "models" / f"{name}.zip"))
    rollout_cfg = RolloutConfig(home=str(exact), env_id=ENV, timesteps=256, episodes=2, sim="fast")
    extra = {"kind": "rollout", "round": 1, "series": cfg.series, "config_id": config_id_of(cfg)}
    summary = roll_out_policy(model, card["weights_sha256"], name, rollout_cfg, Artifacts(str(exact)),
                              first_episode=round_first_episode(1), extra=extra, log=lambda m: None)
    assert summary["run_id"] == row["rollout_run_id"]
    _same_parts(labelled_copy, exact, row["rollout_run_id"])


FAST_RUN_ID = "rollout-461b48644a"
"""A fast (or stock) rollout's run id for the config of ``_fixed``, computed before rollout and rounds took
--sim envpool: the change must not move it."""
FAST_ROUND_RUN_ID = "rollout-ff37ae91a5"
FAST_BASELINE_IDENTITY = "46057b44bd"
FAST_ROUNDS_CONFIG_ID = "a8913f6210"


def _fixed(sim: str, weights: str = "0" * 64, first_episode: int = 0, extra: dict | None = None) -> str:
    cfg = RolloutConfig(home="/nowhere", env_id=ENV, timesteps=256, episodes=2, sim=sim)
    captioner = Captioner(CaptionerConfig(lanes_count(ENV), cfg.granularity))
    return rollout._rollout_run(weights, "baseline", cfg, captioner, first_episode, extra)[0]


@pytest.mark.parametrize("sim", ["fast", "stock"])
def test_fast_and_stock_ids_are_unchanged(sim):
    assert _fixed(sim) == FAST_RUN_ID
    extra = {"round": 1, "series": "x", "config_id": "c", "kind": "rollout"}
    assert _fixed(sim, first_episode=1000, extra=extra) == FAST_ROUND_RUN_ID
    cfg = RolloutConfig(home="/nowhere", env_id=ENV, timesteps=256, episodes=2, sim=sim)
    assert config_hash(baseline_training_config(cfg)) == FAST_BASELINE_IDENTITY
    rounds = RoundsConfig(home="/nowhere", env_id=ENV, timesteps=256, episodes=2, sim=sim)
    assert config_id_of(rounds) == FAST_ROUNDS_CONFIG_ID


def test_envpool_identities_differ_and_the_run_id_follows_the_baselines_weights():
    fast = baseline_training_config(RolloutConfig(env_id=ENV, timesteps=256))
    assert baseline_training_config(RolloutConfig(env_id=ENV, timesteps=256, sim="envpool")) == fast | ENVPOOL
    rounds = RoundsConfig(env_id=ENV, timesteps=256)
    assert RoundsConfig(env_id=ENV, timesteps=256, sim="envpool").identity() == rounds.identity() | ENVPOOL
    # a rollout's rows depend on the policy and the exact core only: its id hashes the baseline's weights
    assert _fixed("envpool") == FAST_RUN_ID and _fixed("envpool", weights="1" * 64) != FAST_RUN_ID
