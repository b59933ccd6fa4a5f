"""The method registry: a method added there alone trains, evaluates and reports (issue 13)."""

import pytest

from pipeline import methods


def test_registry_is_consistent():
    for m in methods.METHODS.values():
        assert all(t in methods.TERMS for t in m.terms)
        assert set(m.settings) <= set(methods.ALL_SETTINGS)
    assert methods.METHODS["il+rs"].tasks == ["expert", "critic"]
    assert methods.METHODS["prll"].uses_prll_loss and not methods.METHODS["prll-rs"].uses_prll_loss
    assert methods.sweepable()["gamma"] == ("shaping_gamma", {"rs", "il+rs"})
    assert methods.METHOD_NAMES[0] == "baseline"


@pytest.fixture
def toy_method(monkeypatch):
    """A new method defined only in the registry: shaping at a weight of its own choosing."""
    toy = methods.Method("toy", "toy: shaping only", ("shaping",), "a test")
    monkeypatch.setitem(methods.METHODS, "toy", toy)
    monkeypatch.setattr(methods, "METHOD_NAMES", (*methods.METHOD_NAMES, "toy"))
    return toy


def test_a_registry_only_method_trains_evaluates_and_reports(toy_method, labelled_copy, tmp_path):
    from pipeline.report import markdown as report
    from pipeline.stages import experiment

    env = "highway-fast-v0"
    cfg = experiment.ExperimentConfig(home=str(labelled_copy), name="toy", methods=["baseline", "toy"], seeds=[0],
                                      env_id=env, timesteps=64, eval_episodes=2, curve_every=64, curve_episodes=1,
                                      jobs=1)
    result = experiment.run(cfg, log=lambda m: None)
    assert result["ran"] == 2
    out = report.run(report.ReportConfig(home=str(labelled_copy), experiment="toy", out=str(tmp_path / "r")),
                     log=lambda m: None)
    md = out["markdown"]
    assert "toy: shaping only" in md and "PPO baseline" in md
    card = out["data"]["cells"]
    assert {c["method"] for c in card} == {"baseline", "toy"}


def test_backbones_and_their_names():
    from pipeline.infra.common import BadInput
    from trainer.algos.registry import BACKBONES

    assert set(BACKBONES) == set(methods.ALGOS)
    assert all(set(t.algos) <= set(methods.ALGOS) for t in methods.TERMS.values())
    assert methods.METHODS["ellm"].tasks == ["suggest"] and not methods.METHODS["ellm"].uses_prll_loss
    assert methods.sweepable()["ellm_weight"] == ("ellm_weight", {"ellm"})
    assert methods.model_name("prll", "sac") == "prll-sac" and methods.model_name("prll") == "prll"
    # PPO's recorded identities (cards, rounds) name no backbone and stay valid; others always do
    assert methods.algo_identity("ppo") == {} and methods.algo_identity("sac") == {"algo": "sac"}
    assert methods.split_name("il+rs-dqn") == ("il+rs", "dqn") and methods.split_name("prll-s0") is None
    assert methods.display("baseline-dqn") == "DQN baseline"
    assert methods.display("prll-sac") == "PRLL (regulariser + reward) (SAC)"
    assert sorted(["prll-sac", "baseline-dqn", "prll", "baseline"], key=methods.rank) == \
        ["baseline", "prll", "baseline-dqn", "prll-sac"]
    for m in ("prll", "prll-pr", "prll-rs", "ellm", "baseline"):
        methods.get(m).check_algo("sac")
    with pytest.raises(BadInput, match="cannot train on sac.*imitation"):
        methods.get("il").check_algo("sac")
    with pytest.raises(BadInput, match="unknown algo"):
        methods.get("prll").check_algo("a2c")


@pytest.mark.parametrize("n_envs", [1, 2, 4], ids=lambda n: f"{n}envs")
def test_the_imitation_weight_reaches_its_final_value_at_the_end_of_the_budget_on_any_number_of_envs(n_envs):
    """Each env's wrapper counts its own steps, so on N envs it must decay over timesteps / N of them
    (it once decayed over all timesteps and reached only 1/N of its schedule)."""
    from labels.caption.scene import Captioner
    from labels.table import LabelTable
    from pipeline.stages.retrain import RetrainConfig
    from trainer.envs.batched import BatchedVecEnv
    from trainer.envs.factory import make_env

    cfg = RetrainConfig(method="il", env_id="highway-fast-v0", timesteps=64, n_envs=n_envs, beta_final=0.25)
    wrap = cfg.spec.wrapper(cfg, LabelTable(Captioner()))
    venv = BatchedVecEnv([lambda: wrap(make_env("highway-fast-v0")) for _ in range(n_envs)])
    venv.seed(0)
    venv.reset()
    for _ in range(cfg.timesteps // n_envs):
        venv.step([1] * n_envs)
    betas = [env.beta_t() for env in venv.envs]
    assert betas == pytest.approx([cfg.beta * cfg.beta_final] * n_envs)
