import numpy as np
import pytest

from trainer.envs.factory import env_config, make_env, make_vec_env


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
