"""Transfer: the scene policy observation, behaviour cloning from the cache, the shuffled control."""

from __future__ import annotations

import json
import re
from collections import Counter

import numpy as np
import pytest

from labels.caption.scene import Captioner, CaptionerConfig, coarse_slots, kinematics, scene_vector
from labels.teachers.rules import RulesTeacher
from pipeline.infra.common import BadInput
from pipeline.records import Store
from pipeline.stages import evaluate, retrain, shuffle

FAST = "highway-fast-v0"


def q(home, sql: str):
    with Store(home / "labels.duckdb", read_only=True) as store:
        store.attach_trajectories(home / "trajectories")
        return store.query(sql)[1]


# ---------------------------------------------------------------- the scene observation
def test_scene_vector_is_the_coarse_slots_one_hot(env_observations):
    captioner = Captioner(CaptionerConfig(3, "coarse"))
    for obs in env_observations[:40]:
        vec = captioner.scene(obs)
        assert vec.dtype == np.float32 and vec.shape == (25 + 3 + 3 + 1 + 3 + 3 + 3,)
        assert np.array_equal(vec[:25], obs.reshape(-1))
        slots = coarse_slots(captioner.features(obs))
        lane, speed, changing, ahead, left, right = np.split(vec[25:], [3, 6, 7, 10, 13])
        assert int(lane.argmax()) == slots["lane"] and lane.sum() == 1
        assert ("slow", "moderate", "fast")[int(speed.argmax())] == slots["speed"] and speed.sum() == 1
        assert bool(changing[0]) == slots["changing"]
        assert ("clear", "closing", "close")[int(ahead.argmax())] == slots["ahead"] and ahead.sum() == 1
        assert ("none", "free", "blocked")[int(left.argmax())] == slots["left"]
        assert ("none", "free", "blocked")[int(right.argmax())] == slots["right"]
        # a scene observation captions (and keys) as the Kinematics one it came from
        assert captioner.key(vec) == captioner.key(obs)


def test_two_states_with_one_caption_have_one_scene_tail_and_different_captions_differ(env_observations):
    captioner = Captioner(CaptionerConfig(3, "fine"))
    tails = {}
    for obs in env_observations:
        tails.setdefault(captioner.caption(obs), set()).add(captioner.scene(obs)[25:].tobytes())
    assert all(len(t) == 1 for t in tails.values())
    assert len({next(iter(t)) for t in tails.values()}) == len(tails)
    assert len(scene_vector(captioner.features(env_observations[0]), "fine")) == 3 + 3 + 2 + 3 * 17


def test_scene_env_wraps_outside_the_guidance_and_the_policy_sees_the_slots():
    from trainer.envs.factory import SceneObservation, make_env

    env = make_env(FAST, policy_obs="scene")
    assert isinstance(env, SceneObservation) and env.observation_space.shape == (25 + 16,)
    obs, _ = env.reset(seed=3)
    raw = env.env.unwrapped.observation_type.observe()
    assert np.array_equal(kinematics(obs), raw.reshape(-1))
    env.close()
    with pytest.raises(ValueError, match="unknown policy observation 'pixels'"):
        make_env(FAST, policy_obs="pixels")


def test_kick_final_is_in_the_identity_only_when_not_zero():
    """bc+ppo models trained before the floor existed decayed to 0: they keep their identity."""
    before = retrain.RetrainConfig(method="bc+ppo", env_id=FAST, kick_final=0.0).training_config()
    assert "kick_final" not in before and before["kick_lambda"] == 1.0
    floor = retrain.RetrainConfig(method="bc+ppo", env_id=FAST, kick_final=0.5).training_config()
    assert floor == before | {"kick_final": 0.5}
    assert "kick_final" not in retrain.RetrainConfig(method="il", env_id=FAST, kick_final=0.5).training_config()
    with pytest.raises(BadInput, match="kick_final must be in"):
        retrain.RetrainConfig(method="bc+ppo", env_id=FAST, kick_final=1.5).validate()


def test_policy_obs_is_in_the_identity_only_when_not_kinematics():
    base = retrain.RetrainConfig(method="baseline", env_id=FAST, policy_obs="kinematics")
    assert "policy_obs" not in base.training_config()
    scene = retrain.RetrainConfig(method="baseline", env_id=FAST, policy_obs="scene")
    assert scene.training_config() == base.training_config() | {"policy_obs": "scene", "policy_granularity": "coarse"}
    il = retrain.RetrainConfig(method="il", env_id=FAST, policy_obs="scene", granularity="fine").training_config()
    assert il["policy_obs"] == "scene" and il["policy_granularity"] == "fine"
    with pytest.raises(BadInput, match="unknown policy observation"):
        retrain.RetrainConfig(policy_obs="camera").validate()


def test_evaluate_loads_each_model_with_its_own_observation(labelled_copy):
    home = labelled_copy
    for name, obs in (("kin", "kinematics"), ("scn", "scene")):
        retrain.run(retrain.RetrainConfig(home=str(home), method="baseline", env_id=FAST, timesteps=64, name=name,
                                          policy_obs=obs), log=lambda m: None)
    card = json.loads((home / "models" / "scn.json").read_text())
    assert card["policy_obs"] == "scene" and card["training"]["policy_obs"] == "scene"
    result = evaluate.run(evaluate.EvaluateConfig(home=str(home), env_id=FAST, episodes=2, policies=["kin", "scn"]),
                          log=lambda m: None)
    assert {r["policy"] for r in result["rows"]} == {"kin", "scn"}
    # a scene model on a road its captioner does not read, and a card that lies about the input, exit 2
    with pytest.raises(BadInput, match="captioned cap2-coarse-3lanes, but highway-v0 captions cap2-coarse-4lanes"):
        evaluate.evaluate_policy(evaluate.EvaluateConfig(home=str(home), episodes=1), "scn", "x")
    card["training"].pop("policy_obs")
    (home / "models" / "scn.json").write_text(json.dumps(card))
    with pytest.raises(BadInput, match=r"takes observations of shape \(41,\), but its recorded policy observation "
                                       r"'kinematics' on highway-fast-v0 gives \(5, 5\)"):
        evaluate.evaluate_policy(evaluate.EvaluateConfig(home=str(home), env_id=FAST, episodes=1), "scn", "x")


# ---------------------------------------------------------------- behaviour cloning
def test_bc_on_the_scene_copies_every_label_it_trained_on(labelled_copy):
    home = labelled_copy
    cfg = retrain.RetrainConfig(home=str(home), method="bc", env_id=FAST, policy_obs="scene")
    out = retrain.train(cfg, log=lambda m: None)
    card = out["card"]
    steps, keys = q(home, "SELECT count(*), count(DISTINCT t.state_key) FROM trajectories t "
                          "JOIN expert_actions e USING (state_key) WHERE e.teacher = 'rules'")[0]
    b = card["bc"]
    assert (b["labelled_steps"], b["keys"]) == (steps, keys)
    assert b["train_agreement"] == 1.0
    assert 0 < b["heldout_keys"] < keys and 0 <= b["heldout_agreement"] <= 1
    assert card["env_steps"]["training"] == 0
    assert card["env_steps"]["rollouts"] == q(home, "SELECT count(*) FROM trajectories")[0][0]
    assert card["env_steps"]["policy_training"] == 256  # the baseline that rolled the data out
    # its greedy action is the label on every training step (agreement recomputed here, not read back)
    from trainer.algos.registry import load_model

    model = load_model("ppo", str(home / "models" / "bc.zip"))
    captioner = Captioner(CaptionerConfig(3, "coarse"))
    expert = dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = 'rules'"))
    from trainer.algos.bc import heldout_keys

    held = heldout_keys(expert, cfg.bc.holdout, cfg.seed)
    rows = q(home, "SELECT obs, state_key FROM trajectories")
    trained = [(o, k) for o, k in rows if k not in held]
    actions, _ = model.predict(np.stack([captioner.scene(np.asarray(o, np.float32)) for o, _ in trained]),
                               deterministic=True)
    assert [int(a) for a in actions] == [expert[k] for _, k in trained]
    # a second run finds it up to date; zero teacher calls either way
    calls = q(home, "SELECT count(*) FROM teacher_calls")[0][0]
    assert retrain.train(cfg, log=lambda m: None)["skipped"]
    assert q(home, "SELECT count(*) FROM teacher_calls")[0][0] == calls


def test_bc_is_deterministic_and_heldout_keys_are_a_fixed_share():
    from trainer.algos.bc import heldout_keys

    keys = [f"k{i}" for i in range(50)]
    assert heldout_keys(keys, 0.2, 0) == heldout_keys(list(reversed(keys)), 0.2, 0)
    assert len(heldout_keys(keys, 0.2, 0)) == 10 and heldout_keys(keys, 0.2, 0) != heldout_keys(keys, 0.2, 1)
    assert heldout_keys(["only"], 0.2, 0) == set()


def test_bc_without_expert_labels_exits_2(tiny_home, tmp_path):
    import shutil

    home = tmp_path / "h"
    shutil.copytree(tiny_home, home)
    with Store(home / "labels.duckdb") as store:
        store.con.execute("DELETE FROM expert_actions")
    with pytest.raises(BadInput, match="no expert labels of teacher 'rules'"):
        retrain.train(retrain.RetrainConfig(home=str(home), method="bc", env_id=FAST), log=lambda m: None)


# ---------------------------------------------------------------- the shuffled control
def test_shuffled_labels_keep_the_action_counts_on_other_keys(labelled_copy):
    home = labelled_copy
    out = shuffle.run(str(home), "rules", log=lambda m: None)
    assert out["teacher"] == "shuffled:rules" and out["teacher_calls"] == 0
    rules = dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = 'rules'"))
    shuffled = dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = 'shuffled:rules'"))
    assert set(shuffled) == set(rules)
    assert Counter(shuffled.values()) == Counter(rules.values())
    assert sum(shuffled[k] != rules[k] for k in rules) > len(rules) / 3
    critic = q(home, "SELECT teacher, count(*), round(sum(score), 6) FROM critic_scores GROUP BY 1 ORDER BY 1")
    assert critic[0][1:] == critic[1][1:]
    # each shuffled key carries one rules key's whole critic row, with that key's expert action
    perm = shuffle.permutation(list(rules))
    assert all(shuffled[k] == rules[perm[k]] for k in rules)
    assert q(home, "SELECT count(*) FROM teacher_calls WHERE teacher = 'shuffled:rules'")[0][0] == 0
    # idempotent, and the control is a teacher like any other for retraining
    assert shuffle.run(str(home), "rules", log=lambda m: None)["written"] == {"expert/rules-2": 0, "critic/rules-2": 0}
    table, _ = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="il", env_id=FAST,
                                                         teacher="shuffled:rules"), retrain.Artifacts(str(home)))
    assert table.expert == shuffled


def test_shuffling_a_teacher_without_labels_exits_2(labelled_copy):
    with pytest.raises(BadInput, match="teacher 'http:gemma' has no expert or critic labels"):
        shuffle.run(str(labelled_copy), "http:gemma", log=lambda m: None)


def test_the_rules_teacher_reads_only_the_slots_so_the_scene_holds_its_whole_input(env_observations):
    """What makes exact cloning possible: two states with one scene tail get one rules action."""
    captioner, rules = Captioner(CaptionerConfig(3, "coarse")), RulesTeacher()
    by_tail = {}
    for obs in env_observations:
        by_tail.setdefault(captioner.scene(obs)[25:].tobytes(), set()).add(rules.act(coarse_slots(captioner.features(obs))))
    assert all(len(actions) == 1 for actions in by_tail.values())


# ---------------------------------------------------------------- the normalised score
def test_normalised_score_matches_independent_sql(labelled_copy):
    home = labelled_copy
    result = evaluate.run(evaluate.EvaluateConfig(home=str(home), env_id=FAST, episodes=3), log=lambda m: None)
    # 1 is the rules teacher via its labels (the store has them), not the rules on every state
    (floor,), (top,), (base,) = (q(home, f"SELECT avg(total_reward) FROM evaluations WHERE policy = '{p}'")[0]
                                 for p in ("ref:always-slower", "teacher:rules@labels", "baseline"))
    want = (base - floor) / (top - floor)
    line = next(line for line in result["table"].splitlines() if line.startswith("PPO baseline"))
    assert line.split()[3] == f"{want:.2f}"
    assert evaluate.normalised_score(top, floor, top) == 1.0 and evaluate.normalised_score(floor, floor, top) == 0.0
    assert evaluate.normalised_score(1.0, 2.0, 2.0) is None and evaluate.normalised_score(1.0, None, 2.0) is None


# ---------------------------------------------------------------- the transfer grid's methods
TINY = dict(env_id=FAST, timesteps=256, curve_every=128, curve_episodes=2, eval_episodes=3, policy_obs="scene")


def test_dagger_cells_run_their_rounds_and_clone_the_aggregate(labelled_copy):
    """dagger clones its rounds' aggregate; dagger+ppo, in the same grid, shares those rounds and starts PPO from the
    same clone."""
    from pipeline.stages import experiment

    home = labelled_copy
    cfg = experiment.ExperimentConfig(home=str(home), name="tr", methods=["dagger", "dagger+ppo"], seeds=[0], jobs=1,
                                      dagger_rounds=1, dagger_episodes=3, **TINY)
    experiment.run(cfg, log=lambda m: None)
    card = json.loads((home / "models" / "exp" / "tr" / "dagger-s0.json").read_text())
    kicked = json.loads((home / "models" / "exp" / "tr" / "dagger+ppo-s0.json").read_text())
    assert kicked["data_runs"] == card["data_runs"] and kicked["bc"] == card["bc"]
    assert kicked["env_steps"]["training"] == TINY["timesteps"] and kicked["training"]["kick_lambda"] > 0
    rounds = q(home, "SELECT round, new_keys, teacher_calls FROM rounds WHERE series = 'tr-dagger-s0'")
    assert [r[0] for r in rounds] == [1] and rounds[0][2] == rounds[0][1] > 0  # rules: one expert call per new key
    # the cell cloned the rollout's steps and its round's: every step of both runs with a label
    steps = q(home, "SELECT count(*) FROM trajectories t JOIN expert_actions e USING (state_key) "
                    f"WHERE e.teacher = 'rules' AND t.run_id IN ({', '.join(repr(r) for r in card['data_runs'])})")[0][0]
    assert card["bc"]["labelled_steps"] == steps
    assert len(card["data_runs"]) == 3  # round 0's rollout, round 1's rollout and its (empty) training misses
    assert card["env_steps"]["training"] == 0 and card["env_steps"]["rollouts"] > 0
    (cells,) = q(home, "SELECT count(*) FROM experiment_cells WHERE experiment = 'tr' AND method = 'dagger'")
    assert cells == (1,)
    (series,) = q(home, "SELECT count(DISTINCT series) FROM rounds WHERE series LIKE 'tr-%'")
    assert series == (1,)
    for rounder in ("dagger", "dagger+ppo"):
        with pytest.raises(BadInput, match=re.escape(f"{rounder} labels the states of its own rounds")):
            experiment.ExperimentConfig(home=str(home), methods=[rounder, "il"], **TINY).validate()
        with pytest.raises(BadInput, match=re.escape(f"{rounder} trains on its own labelling rounds")):
            retrain.RetrainConfig(method=rounder).validate()


@pytest.mark.slow  # two grids of two PPO cells with curves (~11 s): make test-slow
def test_kickstarted_cells_start_from_bc_and_an_identical_training_is_reused(labelled_copy):
    from pipeline.stages import experiment

    home = labelled_copy
    grid = dict(methods=["baseline", "bc+ppo"], seeds=[0], jobs=1, **TINY)
    first = experiment.run(experiment.ExperimentConfig(home=str(home), name="val", **grid), log=lambda m: None)
    assert first["trained"] == 2
    card = json.loads((home / "models" / "exp" / "val" / "bc+ppo-s0.json").read_text())
    assert card["bc"]["train_agreement"] == 1.0 and card["guidance"]["hits"]["kickstart"] > 0
    assert card["training"]["kick_warmup"] == 0.08 and card["env_steps"]["training"] == 256
    logs = []
    again = experiment.run(experiment.ExperimentConfig(home=str(home), name="rep", **grid), log=logs.append)
    assert again["trained"] == 0 and sum("its model is reused" in m for m in logs) == 2
    sha = q(home, "SELECT cell, model_sha256 FROM experiment_cells WHERE experiment IN ('val', 'rep') ORDER BY 1, 2")
    assert sha[0][1] == sha[1][1] and sha[2][1] == sha[3][1]
    steps = dict(q(home, "SELECT method, env_steps FROM experiment_cells WHERE experiment = 'rep'"))
    assert steps["baseline"] == 256 and steps["bc+ppo"] == 256 + card["env_steps"]["rollouts"] + 256


def test_a_cloning_cell_trains_where_the_trajectories_are_out_of_reach(labelled_copy):
    """A Ray worker gets the cell's model files only: the parent reads the cloned steps and ships them."""
    from pipeline.stages import experiment

    home = labelled_copy
    cfg = experiment.ExperimentConfig(home=str(home), name="ray", methods=["bc", "il"], seeds=[0], jobs=1, **TINY)
    cells = experiment.plan(cfg)
    labels = experiment._labels(cells, retrain.Artifacts(str(home)))
    inputs = experiment.cell_inputs(cells, labels, retrain.Artifacts(str(home)))
    bc = next(c for c in cells if c.method == "bc")
    result = experiment.run_cell_shipped(cfg, bc, labels[bc.name], {}, inputs[bc.name])
    assert result["card"]["bc"]["labelled_steps"] == len(inputs[bc.name]["data"].keys) > 0
    il = next(c for c in cells if c.method == "il")
    card = experiment.run_cell_shipped(cfg, il, labels[il.name], {}, inputs[il.name])["card"]
    assert card["env_steps"]["rollouts"] == q(home, "SELECT count(*) FROM trajectories")[0][0]
    # the cloned steps are part of a cloning cell's identity: new trajectory steps make it stale
    assert "data" in experiment.cell_config(cfg, bc, None, inputs[bc.name]["data"].digest)["training"]


def test_a_sweep_point_that_becomes_the_default_is_adopted_by_its_training_config(labelled_copy):
    """Validation sweeps kick_final; the chosen value becomes the default and the reporting grid's cell,
    of another name, reuses that model instead of training it again."""
    from dataclasses import replace

    from pipeline.infra.common import Artifacts
    from pipeline.stages import experiment

    home = labelled_copy
    grid = experiment.ExperimentConfig(home=str(home), name="val", methods=["baseline", "bc+ppo"], seeds=[0],
                                       jobs=1, sweeps={"kick_final": [0.5]}, **TINY)
    swept = [c for c in experiment.plan(grid) if c.setting == "kick_final"]
    assert [c.name for c in swept] == ["bc+ppo-s0-kick_final=0.5"]
    # train only the swept cell's model, as the validation grid's cell would be
    cfg = swept[0].retrain
    retrain.train(cfg, progress=False, log=lambda m: None)
    as_default = replace(swept[0], name="bc+ppo-s0", setting=None, value=None,
                         retrain=replace(cfg, name="exp/rep/bc+ppo-s0"))
    art = Artifacts(home)
    digest = retrain.load_labels(cfg, art)[0].digest
    # the reporting grid's cell holds a model of the old default: stale, so it is replaced, not kept
    art.model("exp/rep/bc+ppo-s0").parent.mkdir(parents=True)
    art.model("exp/rep/bc+ppo-s0").write_bytes(b"the old default's model")
    art.model_card("exp/rep/bc+ppo-s0").write_text(json.dumps({"training": {"kick_final": 0.0}}))
    logs = []
    assert experiment.adopt_trained(art, as_default, digest, logs.append) == "exp/val/bc+ppo-s0-kick_final=0.5"
    assert art.model("exp/rep/bc+ppo-s0").read_bytes() == art.model(cfg.model_name).read_bytes()
    assert experiment.adopt_trained(art, as_default, digest, logs.append) is None  # up to date now: kept
    other = replace(as_default, name="bc+ppo-s1", retrain=replace(cfg, seed=1, name="exp/rep/bc+ppo-s1"))
    assert experiment.adopt_trained(art, other, digest, logs.append) is None  # another seed: trained afresh
