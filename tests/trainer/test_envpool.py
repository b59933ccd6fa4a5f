"""``--sim envpool`` at the trainer level (trainer/envs/envpool_vec.py): SB3's VecEnv contract over one EnvPool
batch, reproducible seeds, our Kinematics format, the config translation, and the guidance stack unchanged."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

from labels.caption.scene import Captioner, CaptionerConfig
from labels.table import LabelTable
from labels.vocab import FASTER, HIGHWAY, HIGHWAY_FAST, KINEMATICS_SIZE, LANES, SUPPORTED_ENVS
from trainer.envs import envpool_vec
from trainer.envs.envpool_vec import (
    CONFIG_KEYS,
    ENVPOOL_IDS,
    EnvPoolUnsupported,
    envpool_kwargs,
    port_of,
)
from trainer.envs.factory import env_config, make_env, make_vec_env, sim_identity
from trainer.guidance.wrappers import ImitationBonus

MAX_SPEED = 40.0
"""highway-env's ``Vehicle.MAX_SPEED``: Kinematics normalises vx by 2 * MAX_SPEED, y by lanes x 4 m."""


def _trace(venv, steps: int, rng_seed: int = 0):
    """(observations, rewards, dones, infos) of ``steps`` vector steps under a fixed FASTER-biased action sequence."""
    rng = np.random.default_rng(rng_seed)
    out = [venv.reset().copy()]
    rewards, dones, infos = [], [], []
    for _ in range(steps):
        actions = np.where(rng.random(venv.num_envs) < 0.6, FASTER, rng.integers(0, 5, venv.num_envs))
        obs, reward, done, info = venv.step(actions)
        out.append(obs.copy())
        rewards.append(reward)
        dones.append(done)
        infos.append(info)
    return np.stack(out), np.stack(rewards), np.stack(dones), infos


def test_finished_envs_reset_at_once_with_terminal_observation_and_truncation():
    venv = make_vec_env(HIGHWAY_FAST, n_envs=3, seed=1, max_steps=8, sim="envpool")
    obs, _, dones, infos = _trace(venv, 40)
    ends = [(t, i) for t in range(len(infos)) for i in range(3) if dones[t, i]]
    assert any(infos[t][i]["TimeLimit.truncated"] for t, i in ends)  # some ran out of time...
    assert any(infos[t][i]["crashed"] and not infos[t][i]["TimeLimit.truncated"] for t, i in ends)  # ...some crashed
    for t, i in ends:
        info = infos[t][i]
        terminal = info["terminal_observation"]
        assert terminal.shape == (5, 5) and terminal.dtype == np.float32
        assert not np.array_equal(terminal, obs[t + 1, i])  # the returned observation is the next episode's first
        assert info["episode"]["l"] <= 8  # Monitor saw the episode end
        assert info["TimeLimit.truncated"] == (info["episode"]["l"] == 8 and not info["crashed"])
    # an env that did not finish carries on: no terminal observation, the step count goes on
    assert all("terminal_observation" not in infos[t][i] for t in range(len(infos)) for i in range(3) if not dones[t, i])
    venv.close()


def test_one_seed_gives_byte_identical_trajectories_and_env_i_is_the_pool_of_one_seeded_s_plus_i():
    a, b = (make_vec_env(HIGHWAY, n_envs=2, seed=7, sim="envpool") for _ in range(2))
    ta, tb = _trace(a, 40), _trace(b, 40)
    assert ta[0].tobytes() == tb[0].tobytes() and ta[1].tobytes() == tb[1].tobytes()
    assert ta[2].tobytes() == tb[2].tobytes() and ta[2].any()
    a.seed(7)  # seeding again restarts the pool from the seed at the next reset
    assert _trace(a, 40)[0].tobytes() == ta[0].tobytes()
    a.seed(8)
    assert _trace(a, 5)[0].tobytes() != ta[0][:6].tobytes()
    single = make_env(HIGHWAY, sim="envpool")
    assert single.reset(seed=8)[0].tobytes() == ta[0][0, 1].tobytes()  # env 1 of seed 7 is the pool of one seeded 8
    for venv in (a, b):
        venv.close()


@pytest.mark.parametrize("env_id", SUPPORTED_ENVS)
def test_observation_is_our_kinematics_format_with_speed_and_crashed(env_id):
    """Same space and dtype; same feature order and normalisation as highway-env's (through the fast core):
    presence, x, y (lane centres at lane * 4 m / (lanes * 4 m)), vx (/ 80 m/s), vy; info has speed and crashed."""
    lanes = LANES[env_id]
    for sim in ("fast", "envpool"):
        env = make_env(env_id, sim=sim)
        assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (5, 5), np.float32)
        assert env.action_space == gym.spaces.Discrete(5)
        for seed in range(3):
            obs, info = env.reset(seed=seed)
            assert obs.dtype == np.float32 and obs.shape == (5, 5)
            assert set(info) >= {"speed", "crashed"} and not info["crashed"]
            ego = obs[0]
            assert ego[0] == 1.0 and -1 <= ego[1] <= 1 and ego[4] == 0.0
            assert np.isclose(ego[3] * 2 * MAX_SPEED, info["speed"])  # vx normalised alike (heading 0 at reset)
            assert np.isclose(ego[2] * lanes, round(ego[2] * lanes))  # the ego on a lane centre
            assert np.all(np.abs(obs[1:, 1]) <= 1) and np.all(obs[:, 0] == 1.0)  # others relative, present
            Captioner(CaptionerConfig(lanes)).describe(obs)  # the captioner reads it
            obs, reward, terminated, truncated, info = env.step(FASTER)
            assert isinstance(info["speed"], float) and isinstance(info["crashed"], bool)
            assert np.isclose(obs[0, 3] * 2 * MAX_SPEED, info["speed"], atol=0.5)
        env.close()


@pytest.mark.parametrize("env_id", SUPPORTED_ENVS)
def test_stock_highway_config_translates_to_the_ports_defaults(env_id):
    """Every highway-env key the port takes has the stock value as the port's default (docs/simulator.md)."""
    import envpool
    import highway_env  # noqa: F401

    stock = gym.make(env_id).unwrapped.config
    port = envpool.make_spec(ENVPOOL_IDS[env_id]).config
    port = dict(zip(port._fields, port)) if hasattr(port, "_fields") else dict(port)
    ported = {k: stock[k] for k in (*CONFIG_KEYS, "reward_speed_range", "centering_position", "observation", "action")}
    for key, value in envpool_kwargs(ported).items():
        if key not in ("duration",):  # the port's registration sets its own episode length; we always pass ours
            assert port[key] == pytest.approx(value), key
    assert envpool_kwargs(env_config(env_id, 30)) == {"duration": 30, "policy_frequency": 1}


@pytest.mark.parametrize("config, message", [
    ({"action": {"type": "ContinuousAction"}}, "--algo sac"),
    ({"observation": {"type": "OccupancyGrid"}}, "observation Kinematics"),
    ({"other_vehicles_type": "highway_env.vehicle.behavior.AggressiveVehicle"}, "'other_vehicles_type'"),
])
def test_a_config_the_port_cannot_serve_is_refused_naming_it(config, message):
    with pytest.raises(EnvPoolUnsupported, match=message):
        envpool_kwargs(config)


def test_unported_env_and_missing_envpool_are_refused(monkeypatch):
    with pytest.raises(EnvPoolUnsupported, match="no port of merge-v0"):
        port_of("merge-v0")
    import envpool

    monkeypatch.setattr(envpool, "list_all_envs", lambda: ["Merge-v0"])
    with pytest.raises(EnvPoolUnsupported, match="has no Highway-v0"):
        make_vec_env(HIGHWAY, n_envs=2, sim="envpool")
    monkeypatch.setitem(sys.modules, "envpool", None)  # what `import envpool` meets where it is not installed
    with pytest.raises(EnvPoolUnsupported, match=r"pip install envpool==1\.2\.5"):
        make_vec_env(HIGHWAY, n_envs=2, sim="envpool")


def test_identity_names_envpool_and_its_version_only():
    assert sim_identity("fast") == sim_identity("stock") == {}
    assert sim_identity("envpool") == {"sim": "envpool", "envpool": envpool_vec.envpool_version()}


class _EveryKey(dict):
    def get(self, key, default=None):
        return 1  # IDLE is every state's expert action


def test_guidance_and_scene_observation_run_unchanged_on_each_env_of_the_batch():
    """Each env has its own wrapper stack: the imitation term is in every info, keyed on the Kinematics head of
    the scene observation the action was taken in, and the wrappers count their own steps."""
    captioner = Captioner(CaptionerConfig(LANES[HIGHWAY]))
    table = LabelTable(captioner, expert=_EveryKey())
    venv = make_vec_env(HIGHWAY, n_envs=2, seed=3, sim="envpool", policy_obs="scene",
                        wrap=lambda env: ImitationBonus(env, table, 1000, beta=0.3, alpha=0.2, schedule="constant",
                                                        final=0.0))
    obs = venv.reset()
    assert obs.shape == (2, venv.observation_space.shape[0])
    for t in range(35):
        keys = [captioner.key(o[:KINEMATICS_SIZE]) for o in obs]
        obs, reward, done, infos = venv.step(np.array([1, FASTER]))
        for i, info in enumerate(infos):
            assert info["state_key"] == keys[i] and info["label_hit"]["imitation"]
            assert info["guidance"]["imitation"] == pytest.approx(0.3 if i == 0 else -0.06)
    stacks = [env.env for env in venv.envs]  # Monitor -> SceneObservation -> ImitationBonus
    assert [s.env.steps for s in stacks] == [35, 35]
    venv.close()


def test_a_wrapper_that_changes_actions_is_refused():
    class Flip(gym.ActionWrapper):
        def action(self, action):
            return 4 - action

    with pytest.raises(EnvPoolUnsupported, match="changes actions"):
        make_vec_env(HIGHWAY, n_envs=2, sim="envpool", wrap=Flip)
