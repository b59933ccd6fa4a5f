"""Evaluate: the ungameable columns and the reference drivers, on a fresh home; retrain's captioner check."""

import pytest

from labels.vocab import VALIDATION
from pipeline.infra.common import BadInput
from pipeline.records import Store
from pipeline.stages import evaluate

ENV = "highway-fast-v0"  # the fast env: these tests check bookkeeping, not driving


def test_fresh_home_prints_new_columns_and_reference_rows(tmp_path):
    out = evaluate.run(evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=2), log=lambda m: None)
    table = out["table"]
    for column in ("return", "SR%", "speed", "dist m", "SS_min", "SS_mean", "action mix"):
        assert column in table.splitlines()[1]
    for row in ("rules teacher on every state", "reference: always SLOWER", "reference: always IDLE",
                "reference: uniform random"):
        assert row in table
    by_policy = {r["policy"]: r for r in out["rows"]}
    assert by_policy["ref:always-slower"]["action_mix"] == [0.0, 0.0, 0.0, 0.0, 1.0]
    # the table's numbers are SQL over evaluations, computed here independently
    with Store(tmp_path / "labels.duckdb", read_only=True) as store:
        _, rows = store.query(
            "SELECT policy, avg(total_reward), 100 * avg(CASE WHEN crashed THEN 0 ELSE 1 END), avg(distance), "
            "sum(n_slower) / sum(survival_steps) FROM evaluations GROUP BY policy")
    assert len(rows) == 4
    for policy, ret, sr, dist, slower_share in rows:
        r = by_policy[policy]
        assert r["mean_return"] == pytest.approx(ret) and r["sr"] == pytest.approx(sr)
        assert r["distance"] == pytest.approx(dist) and r["action_mix"][4] == pytest.approx(slower_share)
    # a second run computes nothing
    log = []
    evaluate.run(evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=2), log=log.append)
    assert any("already evaluated" in m for m in log)


def test_unknown_reference_is_bad_input(tmp_path):
    with pytest.raises(BadInput, match="unknown policy 'ref:always-faster'"):
        evaluate.run(evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=1, policies=["ref:always-faster"]))


def test_retrain_refuses_labels_of_another_captioner(labelled_copy):
    """A store labelled at coarse granularity must not silently train plain PPO under the name il."""
    from cli_runner import llmppo

    result = llmppo(labelled_copy, "retrain", "-m", "il", "--granularity", "fine", "--timesteps", "64", "--env", ENV)
    assert result.exit_code == 2, result.stderr
    message = result.stderr.strip().splitlines()
    assert len(message) == 1 and "cap2-coarse-3lanes" in message[0] and "cap3-fine-3lanes" in message[0]
    assert not (labelled_copy / "models" / "il.zip").exists()
    # another env's lanes are another captioner too
    result = llmppo(labelled_copy, "retrain", "-m", "il", "--timesteps", "64", "--env", "highway-v0")
    assert result.exit_code == 2 and "cap2-coarse-4lanes" in result.stderr


def test_a_policy_on_envs_another_policy_used_drives_as_on_new_ones(labelled_copy, monkeypatch):
    """Evaluation envs are kept per process (``_ENVS``): every episode starts from reset(seed), so reuse changes no row."""
    cfg = evaluate.EvaluateConfig(home=str(labelled_copy), env_id=ENV, episodes=3)
    monkeypatch.setattr(evaluate, "_ENVS", {})
    fresh = evaluate.evaluate_policy(cfg, "baseline", "r")
    ((key, envs),) = evaluate._ENVS.items()
    elsewhere = evaluate.evaluate_policy(evaluate.replace(cfg, seed_range="validation"), "baseline", "r")
    assert [r["seed"] for r in elsewhere] == [VALIDATION.seed(i) for i in range(3)]  # the same envs, other roads
    assert evaluate.evaluate_policy(cfg, "baseline", "r") == fresh
    assert evaluate._ENVS == {key: envs} and len(envs) == 3
