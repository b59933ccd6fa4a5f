"""PPO training steps/s on EnvPool, as ratios measured in one run.

Three trainings of ``--timesteps`` env steps each, on highway-v0 with PPO's hyperparameters
(trainer/algos/hyperparams.py ``PPOConfig``, ``per_env``) and the Kinematics observation:

- ours: ``llmppo``'s retrain path (pipeline/stages/retrain.py ``train``) with ``--sim envpool``;
- sb3: plain SB3 PPO on a minimal VecEnv straight over ``envpool.make`` (no wrappers, no Monitor), same n_envs;
- fast: the same retrain path on our exact fast core at its default n_envs (``defaults.N_ENVS``).

It prints ratios only: ours / sb3 (the target: >= 0.9) and ours / fast (>= 4). The method is the
baseline (no labels), so the guidance terms' cost is not in it yet. ``--smoke`` runs a tiny budget.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from labels.vocab import HIGHWAY, PPO
from pipeline import defaults
from pipeline.stages.retrain import RetrainConfig, train
from trainer.algos.hyperparams import PPOConfig, per_env
from trainer.algos.ppo import make_ppo
from trainer.envs.envpool_vec import make_pool
from trainer.envs.factory import env_config


class RawEnvPool(VecEnv):
    """SB3's VecEnv contract straight over an EnvPool batch, as a user without our trainer would write it."""

    def __init__(self, env_id: str, n_envs: int, seed: int, max_steps: int = 30) -> None:
        self.pool = make_pool(env_id, env_config(env_id, max_steps), max_steps, n_envs, seed)
        self.ids = np.arange(n_envs, dtype=np.int32)
        super().__init__(n_envs, self.pool.observation_space, self.pool.action_space)

    def reset(self):
        return self.pool.reset(self.ids)[0]

    def step_async(self, actions):
        self._actions = np.asarray(actions).astype(np.int32)

    def step_wait(self):
        obs, rew, term, trunc, _ = self.pool.step(self._actions, self.ids)
        obs, done = obs.copy(), term | trunc
        infos = [{"TimeLimit.truncated": bool(trunc[i] and not term[i])} for i in range(self.num_envs)]
        if done.any():
            ids = np.where(done)[0].astype(np.int32)
            fresh, info = self.pool.reset(ids)
            for k, i in enumerate(info["env_id"]):
                infos[i]["terminal_observation"] = obs[i].copy()
                obs[i] = fresh[k]
        return obs, rew.astype(np.float32), done, infos

    def close(self):
        self.pool.close()

    def get_attr(self, attr_name, indices=None):
        return [None] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        pass

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def ours(sim: str, timesteps: int, n_envs: int | None) -> float:
    """Steps/s of ``llmppo retrain -m baseline`` (model build, learn, save, card) in a fresh home."""
    with tempfile.TemporaryDirectory() as home:
        cfg = RetrainConfig(home=home, method="baseline", env_id=HIGHWAY, timesteps=timesteps, sim=sim,
                            policy_obs="kinematics", n_envs=n_envs)
        started = time.perf_counter()
        train(cfg, progress=False, log=lambda m: None)
        return timesteps / (time.perf_counter() - started)


def plain_sb3(timesteps: int, n_envs: int) -> float:
    venv = RawEnvPool(HIGHWAY, n_envs, seed=0)
    started = time.perf_counter()
    model = make_ppo(venv, seed=0, config=per_env(PPOConfig(), n_envs))
    model.learn(timesteps)
    seconds = time.perf_counter() - started
    venv.close()
    return timesteps / seconds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--timesteps", type=int, default=2048)
    parser.add_argument("--n-envs", type=int, default=defaults.N_ENVS[PPO], help="EnvPool envs, ours and SB3's")
    parser.add_argument("--smoke", action="store_true", help="a tiny budget: the script runs, the numbers mean nothing")
    args = parser.parse_args(argv)
    steps = 256 if args.smoke else args.timesteps
    sb3 = plain_sb3(steps, args.n_envs)
    pool = ours("envpool", steps, args.n_envs)
    fast = ours("fast", steps, None)
    print(f"PPO training, highway-v0, {steps} steps each, n_envs {args.n_envs} on EnvPool: "
          f"ours on EnvPool / plain SB3 on EnvPool {pool / sb3:.2f}x; "
          f"ours on EnvPool / ours on the fast core (n_envs {defaults.N_ENVS[PPO]}) {pool / fast:.2f}x")


if __name__ == "__main__":
    main()
