"""--n-envs: training on N envs stepped as one batch (trainer/envs/batched.py), recorded in the identity."""

from __future__ import annotations

import json

import pytest
import torch
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from pipeline import defaults, methods
from pipeline.stages import experiment, retrain, rollout
from trainer.algos.hyperparams import DQNConfig, PPOConfig, SACConfig
from trainer.algos.ppo import make_ppo
from trainer.algos.prll_dqn import make_dqn
from trainer.algos.prll_sac import make_sac
from trainer.envs.batched import BatchedVecEnv
from trainer.envs.factory import make_env

FAST = "highway-fast-v0"


def test_n_envs_is_in_the_identity_only_when_not_1_and_keeps_the_update_size():
    one = retrain.RetrainConfig(method="il", env_id=FAST, n_envs=1)
    eight = retrain.RetrainConfig(method="il", env_id=FAST, n_envs=8)
    assert "n_envs" not in one.training_config()
    # ppo.n_steps stays the update size; imitation's schedule spans each env's share of the budget
    assert eight.training_config() == one.training_config() | {"n_envs": 8, "schedule_env_steps": defaults.TIMESTEPS // 8}
    assert eight.algo_config.n_steps * 8 == one.algo_config.n_steps == PPOConfig().n_steps
    base = retrain.RetrainConfig(method="baseline", env_id=FAST, n_envs=1)
    assert retrain.RetrainConfig(method="baseline", env_id=FAST, n_envs=4).training_config() == \
        base.training_config() | {"n_envs": 4}


def test_without_n_envs_each_backbone_trains_on_its_own_default_and_cloning_records_none():
    for algo in ("ppo", "dqn", "sac"):
        default = retrain.RetrainConfig(method="baseline", algo=algo, env_id=FAST)
        explicit = retrain.RetrainConfig(method="baseline", algo=algo, env_id=FAST, n_envs=defaults.N_ENVS[algo])
        assert default.n_envs_used == defaults.N_ENVS[algo]
        assert default.training_config() == explicit.training_config() and default.algo_config == explicit.algo_config
    assert retrain.RetrainConfig(method="il", env_id=FAST).n_envs_used == defaults.N_ENVS["ppo"]
    for n in (1, 2, 8):  # bc steps no env: n_envs is not what makes a clone, nor a reason to clone again
        assert "n_envs" not in retrain.RetrainConfig(method="bc", env_id=FAST, n_envs=n).training_config()
    assert set(defaults.N_ENVS) == set(methods.ALGOS)
    assert all(PPOConfig().n_steps % defaults.N_ENVS[a] == 0 for a in defaults.N_ENVS)


def test_an_experiment_run_records_the_envs_its_cells_trained_on():
    def row(algos, n_envs=None):
        return experiment.run_n_envs(experiment.ExperimentConfig(name="x", methods=["baseline"], seeds=[0], algos=algos,
                                                                 n_envs=n_envs))

    assert row(["ppo"], 1) == {} and row(["dqn"]) == {}  # as the runs from before the setting
    assert row(["ppo"]) == {"n_envs": defaults.N_ENVS["ppo"]} and row(["ppo", "dqn"], 4) == {"n_envs": 4}
    assert len(set(defaults.N_ENVS.values())) > 1  # else the next line's row is one number
    assert row(["ppo", "dqn", "sac"]) == {"n_envs": {a: defaults.N_ENVS[a] for a in ("ppo", "dqn", "sac")}}


def test_ppo_on_a_batch_trains_the_weights_of_ppo_on_the_same_envs_stepped_one_by_one():
    def fns():
        return [lambda: Monitor(make_env(FAST, 30), info_keywords=("crashed",))] * 4

    models = []
    for venv in (DummyVecEnv(fns()), BatchedVecEnv(fns())):
        venv.seed(5)
        model = make_ppo(venv, seed=5, config=PPOConfig(n_steps=32))
        model.learn(256)
        models.append(model)
    pairs = zip(models[0].policy.state_dict().values(), models[1].policy.state_dict().values())
    assert all(torch.equal(a, b) for a, b in pairs)


def test_dqn_and_sac_on_n_envs_take_n_times_the_gradient_steps_so_updates_per_env_step_stay():
    for algo, default in (("dqn", DQNConfig()), ("sac", SACConfig())):
        one = retrain.RetrainConfig(method="baseline", algo=algo, env_id=FAST)
        four = retrain.RetrainConfig(method="baseline", algo=algo, env_id=FAST, n_envs=4)
        assert one.algo_config == default and four.algo_config.gradient_steps == 4 * default.gradient_steps
        assert four.training_config() == one.training_config() | {"n_envs": 4}  # the recorded config stays the base one


def test_dqn_and_sac_on_a_batch_train_the_weights_of_the_same_envs_stepped_one_by_one():
    """SAC drives with ContinuousAction, so this also checks a batch of continuous-action envs."""
    for make, actions, config in ((make_dqn, "discrete", DQNConfig(learning_starts=40, gradient_steps=3)),
                                  (make_sac, "continuous", SACConfig(learning_starts=40, batch_size=32, gradient_steps=3))):
        def fns():
            return [lambda: Monitor(make_env(FAST, 30, actions=actions), info_keywords=("crashed",))] * 3

        models = []
        for venv in (DummyVecEnv(fns()), BatchedVecEnv(fns())):
            venv.seed(3)
            model = make(venv, seed=3, config=config)
            model.learn(150)
            models.append(model)
        assert models[0]._n_updates == models[1]._n_updates == 3 * ((150 - 40) // 3 + 1)
        pairs = list(zip(models[0].policy.state_dict().values(), models[1].policy.state_dict().values()))
        assert pairs and all(torch.equal(a, b) for a, b in pairs)


def test_retrain_on_a_batch_records_it_and_a_second_run_trains_nothing(labelled_copy):
    cfg = retrain.RetrainConfig(home=str(labelled_copy), method="il", env_id=FAST, timesteps=256, n_envs=4)
    first = retrain.run(cfg, log=lambda m: None)
    card = json.loads((labelled_copy / "models" / "il.json").read_text())
    assert card["training"]["n_envs"] == 4 and card["env_steps"]["training"] == 256
    assert sum(card["guidance"]["hits"].values()) + sum(card["guidance"]["misses"].values()) >= 256
    second = retrain.run(cfg, log=lambda m: None)
    assert not any(r["skipped"] for r in first) and all(r["skipped"] for r in second)


@pytest.mark.parametrize("method,algo", [("il", "dqn"), ("baseline", "sac")])
def test_retrain_of_an_off_policy_backbone_on_a_batch_records_it(labelled_copy, method, algo):
    cfg = retrain.RetrainConfig(home=str(labelled_copy), method=method, algo=algo, env_id=FAST, timesteps=256, n_envs=2)
    retrain.run(cfg, log=lambda m: None)
    card = json.loads((labelled_copy / "models" / f"{cfg.model_name}.json").read_text())
    assert card["training"]["n_envs"] == 2 and card["training"][algo]["gradient_steps"] == 1
    assert card["env_steps"]["training"] == 256
    assert method == "baseline" or sum(card["guidance"]["hits"].values()) > 0


def test_guidance_terms_on_a_batch_are_those_of_the_envs_stepped_one_by_one(labelled_copy):
    import numpy as np

    from pipeline.infra.common import Artifacts
    from trainer.envs.fastsim.equivalence import fixed_actions

    cfg = retrain.RetrainConfig(home=str(labelled_copy), method="il+rs", env_id=FAST, policy_obs="scene")
    table, _ = retrain.load_labels(cfg, Artifacts(cfg.home))
    wrap = cfg.spec.wrapper(cfg, table)

    def fns():
        return [lambda: Monitor(make_env(FAST, 30, wrap=wrap, policy_obs="scene"), info_keywords=("crashed",))] * 3

    plain, batched = DummyVecEnv(fns()), BatchedVecEnv(fns())
    plain.seed(2), batched.seed(2)
    assert plain.reset().tobytes() == batched.reset().tobytes()
    actions = np.array([fixed_actions(300 + i, 40) for i in range(3)]).T
    terms = 0
    for step in actions:
        a, b = plain.step(step), batched.step(step)
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes() and (a[2] == b[2]).all()
        for ia, ib in zip(a[3], b[3]):
            assert ia["guidance"] == ib["guidance"] and ia.get("state_key") == ib.get("state_key")
            terms += len(ia["guidance"])
    assert terms >= 2 * 3 * 40  # imitation and shaping, every step


def test_the_rollout_baseline_on_a_batch_is_the_retrain_baseline_and_its_run_identity_names_it():
    one = rollout.RolloutConfig(env_id=FAST, n_envs=1)
    four = rollout.RolloutConfig(env_id=FAST, n_envs=4)
    assert rollout.identity_config(four) == rollout.identity_config(one) | {"n_envs": 4}
    assert "n_envs" not in rollout.identity_config(one)  # rollouts made before the setting keep their run ids
    for n in (1, 4):
        assert rollout.baseline_training_config(rollout.RolloutConfig(env_id=FAST, n_envs=n)) == \
            retrain.RetrainConfig(method="baseline", env_id=FAST, n_envs=n,
                                  timesteps=rollout.RolloutConfig().timesteps).training_config()


def test_the_generated_commands_name_n_envs_when_it_is_not_the_default():
    from pipeline.report.commands import experiment_command

    run = {"name": "x", "methods": ["il"], "seeds": [0], "env_id": FAST, "timesteps": 256, "eval_episodes": 2,
           "curve": {"every": 128, "episodes": 1}, "policy_obs": "scene"}
    ppo = defaults.N_ENVS["ppo"]
    assert "--n-envs" not in experiment_command(run | {"n_envs": ppo})
    assert " --n-envs 8 " in experiment_command(run | {"n_envs": 8})
    assert " --n-envs 1 " in experiment_command(run)  # a run from before the setting trained on 1
    three = run | {"algos": ["ppo", "dqn", "sac"]}
    assert "--n-envs" not in experiment_command(three | {"n_envs": dict(defaults.N_ENVS)})
    assert " --n-envs 1 " in experiment_command(three)
    assert "(n_envs per backbone: ppo 4, dqn 1, sac 1)" in experiment_command(three | {"n_envs": {"ppo": 4, "dqn": 1,
                                                                                                  "sac": 1}})


def test_the_n_envs_choice_pairs_each_cell_with_its_1_env_twin_of_any_experiment():
    from benchmarks.select_n_envs import pairs, table

    def cell(experiment, method, seed, n_envs, ret, beta_final=0.25):
        training = {"method": method, "seed": seed, "beta_final": beta_final, **({"n_envs": n_envs} if n_envs != 1 else {})}
        return {"experiment": experiment, "cell": f"{method}-s{seed}", "method": method, "seed": seed, "sr": 90.0,
                "config": json.dumps({"eval": {"seeds": "validation"}, "training": training}), "env_return": ret}

    rows = [cell("a", "il", 0, 1, 25.0), cell("b", "il", 1, 1, 24.0), cell("b", "il", 0, 1, 20.0, beta_final=0.0),
            cell("n", "il", 1, 2, 24.5), cell("n", "il", 0, 2, 25.5), cell("n", "baseline", 0, 2, 23.0),
            cell("m", "il", 0, 8, 1.0)]
    found, alone = pairs(rows, "n")
    assert [(a["experiment"], b["seed"]) for a, b in found["il"]] == [("a", 0), ("b", 1)]  # same config, seed order
    assert [r["method"] for r in alone] == ["baseline"]
    assert "| il | 2 | 24.50 ± 0.71" in table(found, 2)[2] and "0.50 [" in table(found, 2)[2]


def test_the_rollout_commands_behind_a_store_name_the_envs_its_baseline_trained_on(tmp_path):
    from datetime import datetime, timezone

    from pipeline.records import Store
    from pipeline.report.commands import pipeline_commands

    base = {"env_id": FAST, "timesteps": 256, "episodes": 2, "seed": 0, "granularity": "coarse", "policy_obs": "scene"}
    with Store(tmp_path / "labels.duckdb") as store:
        for i, extra in enumerate(({}, {"n_envs": defaults.N_ENVS["ppo"]}, {"n_envs": 8})):  # {}: from before the setting
            store.record_run(f"rollout-{i}", "rollout", base | extra, datetime.now(timezone.utc), "ok")
        commands = pipeline_commands(store)
    assert [c.split("--granularity coarse")[1] for c in commands] == [
        " --n-envs 1" if defaults.N_ENVS["ppo"] != 1 else "", "", " --n-envs 8"]
