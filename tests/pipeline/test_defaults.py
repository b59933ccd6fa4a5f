"""One place for each fact: the Makefile's defaults must equal the Python ones it restates."""

import re
from pathlib import Path

from labels import vocab
from pipeline import defaults, methods

MAKEFILE = (Path(__file__).resolve().parents[2] / "Makefile").read_text()


def make_default(name: str) -> str:
    m = re.search(rf"^{name} \?= (.*)$", MAKEFILE, re.M)
    assert m, f"the Makefile has no `{name} ?=` default"
    return m.group(1).strip()


def test_makefile_defaults_equal_the_python_ones():
    assert make_default("ENV") == vocab.DEFAULT_ENV
    assert make_default("TIMESTEPS") == str(defaults.TIMESTEPS)
    assert make_default("ROLLOUT_TIMESTEPS") == "$(TIMESTEPS)"
    assert make_default("LLMPPO_HOME") == defaults.HOME
    assert make_default("EPISODES") == str(defaults.ROLLOUT_EPISODES)
    assert make_default("EVAL_EPISODES") == str(defaults.EVAL_EPISODES)
    assert make_default("JOBS") == str(defaults.JOBS)
    assert make_default("SIM") == vocab.DEFAULT_SIM
    assert make_default("BACKEND") == defaults.BACKEND
    assert make_default("SEEDS").split() == [str(s) for s in defaults.EXPERIMENT_SEEDS]
    assert tuple(make_default("EXP_METHODS").split()) == defaults.EXPERIMENT_METHODS
    assert all(m in methods.METHODS for m in make_default("METHODS").split())
    assert make_default("ROUNDS") == str(defaults.ROUNDS)
    assert make_default("ROUND_METHOD") in methods.METHODS and methods.METHODS[make_default("ROUND_METHOD")].uses_labels
    assert make_default("GRANULARITY") in vocab.GRANULARITIES
    from labels.table import MISS_POLICIES

    assert make_default("ON_MISS") == MISS_POLICIES[0]
    assert make_default("POLICY_OBS") == vocab.DEFAULT_POLICY_OBS


def test_make_label_asks_what_the_makefiles_methods_need():
    """make label's --for is the union of METHODS and EXP_METHODS (no four-task list of its own)."""
    import subprocess

    out = subprocess.run(["make", "-n", "-s", "label"], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2], env={"PATH": "/usr/bin:/bin", "LLMPPO_HOME": "x"}).stdout
    asked = re.search(r"llmppo label --for (\S+)", out).group(1).split(",")
    wanted = set(make_default("METHODS").split()) | set(make_default("EXP_METHODS").split())
    assert set(asked) == wanted - {"baseline"} and "prll" in asked  # the PRLL tasks, inside the gate
    tasks, ungated = methods.label_plan(asked)
    assert set(tasks) == {"expert", "critic", "suggest", "prefer"} and not ungated
    empty = subprocess.run(["make", "-n", "-s", "label", "LABEL_FOR="], capture_output=True, text=True, check=True,
                           cwd=Path(__file__).resolve().parents[2], env={"PATH": "/usr/bin:/bin"}).stdout
    assert re.search(r"llmppo label\s*$", empty, re.M)  # nothing to ask --for: the CLI's default tasks


def test_cli_defaults_come_from_the_stage_defaults():
    import inspect

    from pipeline import cli
    from pipeline.stages import evaluate, experiment, retrain, rollout

    def default(fn, name):
        return inspect.signature(fn).parameters[name].default

    assert default(cli.rollout, "timesteps") == rollout.RolloutConfig.timesteps == defaults.ROLLOUT_TIMESTEPS
    assert default(cli.retrain, "timesteps") == retrain.RetrainConfig.timesteps == defaults.TIMESTEPS
    assert default(cli.experiment, "timesteps") == experiment.ExperimentConfig.timesteps
    assert default(cli.evaluate, "episodes") == evaluate.EvaluateConfig.episodes == defaults.EVAL_EPISODES
    for fn in (cli.rollout, cli.retrain, cli.evaluate, cli.experiment):
        assert default(fn, "env") == vocab.DEFAULT_ENV
    assert default(cli.experiment, "backend") == experiment.ExperimentConfig.backend == defaults.BACKEND
    assert default(cli.evaluate, "backend") == default(evaluate.run, "backend") == defaults.BACKEND


def test_the_label_preference_and_the_prll_backbones_restate_no_default():
    """What the sentinel test below cannot reach: `llmppo label`'s preference and the PRLL classes' own
    ``prll_alpha`` defaults (SB3 gives every argument a default; these restate ours)."""
    import inspect

    from pipeline import cli
    from trainer.algos.prll_dqn import PRLLDQN
    from trainer.algos.prll_ppo import PRLLPPO
    from trainer.algos.prll_sac import PRLLSAC

    assert inspect.signature(cli.label).parameters["preference"].default == [defaults.PREFERENCE]
    for algo in (PRLLPPO, PRLLDQN, PRLLSAC):
        assert inspect.signature(algo.__init__).parameters["prll_alpha"].default == defaults.PRLL_ALPHA, algo


SENTINELS = """
import inspect, json, sys
from pipeline import defaults
names = json.loads(sys.argv[1])
for i, name in enumerate(names):  # a value no literal default could equal by chance
    value = getattr(defaults, name.upper())
    setattr(defaults, name.upper(), 0.123456 + i if isinstance(value, float) else f"sentinel-{i}")
from pipeline import cli
from pipeline.stages import retrain
params = inspect.signature(cli.retrain).parameters
print(json.dumps({n: [params[n].default, getattr(retrain.RetrainConfig, n), getattr(defaults, n.upper())]
                  for n in names}))
"""


def test_the_cli_and_the_config_read_each_weight_from_defaults():
    """Change every weight in pipeline/defaults.py before the CLI and RetrainConfig are imported (a fresh
    process): both must show the changed values. A literal default beside an option would not change."""
    import json
    import subprocess
    import sys

    names = ["beta", "alpha", "beta_schedule", "beta_final", "shaping_gamma", "prll_alpha", "sigma", "ellm_weight",
             "ellm_threshold", "kick_lambda", "kick_final", "kick_warmup"]
    out = subprocess.run([sys.executable, "-c", SENTINELS, json.dumps(names)], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], check=True).stdout
    seen = json.loads(out.strip().splitlines()[-1])
    for name, (cli_default, config_default, changed) in seen.items():
        assert cli_default == config_default == changed, name
