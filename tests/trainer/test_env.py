import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from labels.caption.scene import Captioner
from labels.table import LabelTable
from labels.vocab import POLICY_OBSERVATIONS, SIMS, SUPPORTED_ENVS
from trainer.envs.factory import env_config, make_env, make_vec_env
from trainer.guidance.wrappers import CriticShaping, ImitationBonus, PreferenceReward, SimilarityReward


@pytest.mark.parametrize("env_id", ["highway-fast-v0"])
def test_episodes_last_at_most_30_steps_and_repeat_with_the_seed(env_id):
    runs = []
    for _ in range(2):
        env = make_env(env_id)
        obs, _ = env.reset(seed=7)
        trace, done, steps = [obs], False, 0
        while not done:
            obs, r, term, trunc, info = env.step(3 if steps % 3 else 1)
            trace.append(obs)
            steps += 1
            done = term or trunc
        assert steps <= 30
        runs.append(np.stack(trace))
    assert np.array_equal(runs[0], runs[1])


def test_config_and_bad_env():
    assert env_config("highway-v0")["duration"] == 30
    with pytest.raises(ValueError, match="unknown env"):
        env_config("merge-v0")


def test_vec_env_is_seeded():
    a = make_vec_env("highway-fast-v0", n_envs=1, seed=5).reset()
    b = make_vec_env("highway-fast-v0", n_envs=1, seed=5).reset()
    assert np.array_equal(a, b)


def test_continuous_actions_run_on_the_fast_core_exactly_as_on_stock():
    """SAC's ContinuousAction: the fast core gives stock highway-env's observations, bit for bit."""
    traces = {}
    for sim in ("stock", "fast"):
        env = make_env("highway-fast-v0", sim=sim, actions="continuous")
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=2)
        trace = [obs]
        for _ in range(15):
            obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, size=2).astype(np.float32) * [1.0, 0.05])
            trace.append(obs)
            if term or trunc:
                break
        traces[sim] = np.stack(trace)
    assert env.action_space.shape == (2,)
    assert traces["stock"].tobytes() == traces["fast"].tobytes()


# gymnasium's env checker on every env the factory builds. Its warnings are failures too (an
# observation outside its space is only a warning there), except two that hold for stock
# highway-env itself: the checked env is wrapped (TimeLimit and ours), and Kinematics' Box is unbounded.
CHECK_ENV_EXPECTED_WARNINGS = ("is different from the unwrapped version", "observation space minimum value is -infinity",
                               "observation space maximum value is infinity")
CHECKED_ENVS = [
    *[(env_id, sim, policy_obs, "discrete", "coarse") for env_id in SUPPORTED_ENVS for sim in SIMS
      for policy_obs in POLICY_OBSERVATIONS
      if (env_id, sim) != ("highway-v0", "stock")],  # stock highway-v0 takes ~3 s a check; its fast twin is checked
    *[("highway-fast-v0", "fast", policy_obs, "continuous", "coarse") for policy_obs in POLICY_OBSERVATIONS],
    ("highway-fast-v0", "fast", "scene", "discrete", "fine"),
]


def _check_env(env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in CHECK_ENV_EXPECTED_WARNINGS)]
    assert not unexpected


@pytest.mark.parametrize("env_id, sim, policy_obs, actions, granularity", CHECKED_ENVS,
                         ids=["-".join(c) for c in CHECKED_ENVS])
def test_factory_envs_pass_gymnasiums_env_checker(env_id, sim, policy_obs, actions, granularity):
    """Spaces, seeding, determinism, and ``env.spec`` building the env again (the scene wrapper records its arguments)."""
    env = make_env(env_id, sim=sim, actions=actions, policy_obs=policy_obs, granularity=granularity)
    _check_env(env)
    again = env.spec.make()
    assert again.observation_space == env.observation_space and again.action_space == env.action_space
    assert np.array_equal(again.reset(seed=3)[0], env.reset(seed=3)[0])


class _EveryKey(dict):
    """A label for every state key: each guidance term applies at every step."""

    def __init__(self, label):
        super().__init__()
        self.label = label

    def get(self, key, default=None):
        return self.label


GUIDANCE_WRAPPERS = {  # weights that do not decay: a decaying term differs at the same state by design
    "imitation": lambda env, table: ImitationBonus(env, table, 1000, beta=0.3, alpha=0.2, schedule="constant", final=0.0),
    "shaping": lambda env, table: CriticShaping(env, table, 1000, gamma=0.3),
    "preference": lambda env, table: PreferenceReward(env, table, 1000, sigma=0.5),
    "ellm": lambda env, table: SimilarityReward(env, table, 1000, weight=0.1, threshold=0.5),
}


@pytest.mark.parametrize("name", list(GUIDANCE_WRAPPERS))
def test_guided_scene_envs_pass_gymnasiums_env_checker(name):
    table = LabelTable(Captioner(), expert=_EveryKey(1), critic=_EveryKey(np.linspace(-1, 1, 5, dtype=np.float32)),
                       preferences=_EveryKey(np.array([0, 1, 1, 0, 1], np.float32)),
                       suggestions=_EveryKey((("keep lane",), np.full((1, 5), 0.8, np.float32))))
    env = make_env("highway-fast-v0", policy_obs="scene", wrap=lambda env: GUIDANCE_WRAPPERS[name](env, table))
    _check_env(env)  # its spec builds the guided env again: each wrapper records its arguments
    env.reset(seed=0)
    _, _, _, _, info = env.step(1)
    guidance = env.env
    assert info["label_hit"][guidance.name] and info["guidance"][guidance.name] != 0.0  # the term applied
    assert guidance._saved_kwargs["table"] is table  # recorded, not copied
