"""PPO training steps/s on EnvPool, as ratios measured in one run, in paired rounds.

Every training is highway-v0 with PPO's hyperparameters (trainer/algos/hyperparams.py ``PPOConfig``,
``per_env``) and the Kinematics observation, timed end to end (env and model built, learn; ours also loads
its labels and saves the model and its card):

- sb3-envpool: plain SB3 PPO on a minimal VecEnv straight over ``envpool.make`` (no wrappers, no Monitor),
  ``--n-envs`` envs;
- ours-envpool-n<N>: ``llmppo retrain -m baseline --sim envpool`` (pipeline/stages/retrain.py ``train``) at each
  N of ``--n-envs-grid``, of ``--n-envs`` and of PPO's default (pipeline/defaults.py ``N_ENVS``);
- ours-il-envpool: ``llmppo retrain -m il --sim envpool``, ``--n-envs`` envs, on the rules teacher's expert labels
  of ``--home`` (its labels.duckdb is copied into a temp home, which the retrain writes its model into);
- ours-fast: ``llmppo retrain -m baseline`` on our exact fast core at its default n_envs (today's default);
- sb3-stock: plain SB3 PPO on stock highway-env (one env, trainer/envs/factory.py ``make_env(sim="stock")``), at
  its own small budget ``--stock-timesteps`` (it runs ~2-3 steps/s here).

Each round runs every training once, in an order that reverses from one round to the next, and each ratio
is taken within its round; the printed ratios are medians over ``--rounds`` (this machine's speed drifts by
+-50% between runs). The targets (``TARGETS``): ours il on EnvPool / plain SB3 on EnvPool >= 0.9 (the label
lookup and the guidance terms cost at most a few percent), ours il on EnvPool / ours on the fast core >= 4
(its denominator is the baseline, not il, on fast: the stricter comparison), plain SB3 on EnvPool / plain SB3
on stock >= 100. The n_envs grid gives ours on EnvPool at each N over ours at PPO's default N: it changes no
default. ``--out`` writes all of it as JSON; ``--smoke`` runs tiny budgets (numbers mean nothing) with labels
from a tiny rollout and label in a temp home.

    python benchmarks/envpool_speed.py --rounds 3 --out results/envpool-speed.json   # on a quiet machine, no nice
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from labels.vocab import HIGHWAY, PPO
from pipeline import defaults
from pipeline.infra.common import Artifacts, BadInput, atomic_write_json, check_n_envs, versions
from pipeline.stages import label as label_stage
from pipeline.stages import rollout as rollout_stage
from pipeline.stages.retrain import RetrainConfig, load_labels, train
from trainer.algos.hyperparams import PPOConfig, per_env
from trainer.algos.ppo import make_ppo
from trainer.envs.envpool_vec import envpool_version, make_pool
from trainer.envs.factory import env_config, make_env

TARGETS = {
    "ours-il-envpool/sb3-envpool": 0.9,
    "ours-il-envpool/ours-fast": 4.0,
    "sb3-envpool/sb3-stock": 100.0,
}
"""The speed targets, each a floor on the median over rounds of its ratio."""
SMOKE = {"timesteps": 256, "stock_timesteps": 16, "rounds": 1}
"""``--smoke``: the budgets of a run that only checks the script works (overriding the flags)."""
SMOKE_STOCK_PPO = PPOConfig(n_steps=16, batch_size=16)
"""Stock PPO's rollout under ``--smoke``: 16 steps, since stock runs ~2 steps/s."""
POLICY_OBS = "kinematics"
"""What every policy here sees: the env's own observation, the only one plain SB3 on EnvPool has."""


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


def il_config(home: str, timesteps: int, n_envs: int) -> RetrainConfig:
    """``llmppo retrain -m il --sim envpool --force`` in ``home`` (its model of the previous round is there)."""
    return RetrainConfig(home=home, method="il", env_id=HIGHWAY, timesteps=timesteps, sim="envpool",
                         policy_obs=POLICY_OBS, n_envs=n_envs, force=True)


def ours(cfg: RetrainConfig) -> tuple[float, dict]:
    """Steps/s of one retrain (labels loaded, envs and model built, learn, model and card saved) and its card."""
    started = time.perf_counter()
    result = train(cfg, progress=False, log=lambda m: None)
    return cfg.timesteps / (time.perf_counter() - started), result["card"]


def ours_baseline(sim: str, timesteps: int, n_envs: int | None) -> float:
    """Steps/s of ``llmppo retrain -m baseline`` in a fresh temp home."""
    with tempfile.TemporaryDirectory() as home:
        cfg = RetrainConfig(home=home, method="baseline", env_id=HIGHWAY, timesteps=timesteps, sim=sim,
                            policy_obs=POLICY_OBS, n_envs=n_envs)
        return ours(cfg)[0]


def plain_sb3(make_venv, timesteps: int, config: PPOConfig) -> float:
    """Steps/s of plain SB3 PPO (the VecEnv and the model built, learn) over ``make_venv()``."""
    started = time.perf_counter()
    venv = make_venv()
    model = make_ppo(venv, seed=0, config=config)
    model.learn(timesteps)
    seconds = time.perf_counter() - started
    venv.close()
    return model.num_timesteps / seconds


def sb3_envpool(timesteps: int, n_envs: int) -> float:
    return plain_sb3(lambda: RawEnvPool(HIGHWAY, n_envs, seed=0), timesteps, per_env(PPOConfig(), n_envs))


def sb3_stock(timesteps: int, config: PPOConfig) -> float:
    """Plain SB3 PPO on one env of highway-env's own code (no Monitor, no wrappers)."""
    return plain_sb3(lambda: DummyVecEnv([lambda: make_env(HIGHWAY, sim="stock")]), timesteps, config)


def tiny_labelled_home(home: str) -> None:
    """The rules teacher's expert labels of highway-v0 in ``home`` by the project's own stages, at tiny budgets."""
    quiet = lambda m: None  # noqa: E731
    rollout_stage.run(rollout_stage.RolloutConfig(home=home, timesteps=32, episodes=1, episodes_per_part=1,
                                                  ppo=PPOConfig(n_steps=32, batch_size=32, n_epochs=1)), log=quiet)
    label_stage.run(label_stage.LabelConfig(home=home, tasks=["expert"]), log=quiet)


def copy_labels(source: str, home: str, timesteps: int, n_envs: int) -> dict:
    """Copy ``source``'s label store into ``home`` (the source is only read); BadInput when it has no rules
    expert labels of highway-v0 that il can load. Returns what the JSON records of them."""
    store = Artifacts(source).store
    if not store.exists():
        raise BadInput(f"{store} does not exist: il needs the rules teacher's expert labels of {HIGHWAY} "
                       f"(`llmppo rollout` and `llmppo label`), or --home naming a home that has them")
    shutil.copyfile(store, Artifacts(home).store)
    try:
        table, prompt_versions = load_labels(il_config(home, timesteps, n_envs), Artifacts(home))
    except BadInput as exc:
        raise BadInput(f"{source}: {exc}") from None
    return {"home": source, "teacher": "rules", "expert_labels": len(table.expert), "digest": table.digest,
            "prompt_versions": prompt_versions}


def round_ratios(s: dict[str, float], n_envs: int) -> dict[str, float]:
    """One round's ratios of steps/s, each between two trainings of that round."""
    pool = s[f"ours-envpool-n{n_envs}"]
    return {
        "ours-envpool/sb3-envpool": pool / s["sb3-envpool"],
        "ours-envpool/ours-fast": pool / s["ours-fast"],
        "ours-il-envpool/sb3-envpool": s["ours-il-envpool"] / s["sb3-envpool"],
        "ours-il-envpool/ours-fast": s["ours-il-envpool"] / s["ours-fast"],
        "sb3-envpool/sb3-stock": s["sb3-envpool"] / s["sb3-stock"],
    }


def spread(values: list[float]) -> str:
    return f"median of {len(values)} rounds, range {min(values):.2f}-{max(values):.2f}"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--timesteps", type=int, default=2048, help="env steps of every training but stock's")
    parser.add_argument("--stock-timesteps", type=int, default=256, help="env steps of plain SB3 on stock highway-env")
    parser.add_argument("--rounds", type=int, default=3, help="paired rounds; each ratio is their median")
    parser.add_argument("--n-envs", type=int, default=defaults.N_ENVS[PPO], help="EnvPool envs of sb3, ours and il")
    parser.add_argument("--n-envs-grid", default="1,4,8,16", help="n_envs of ours on EnvPool to compare")
    parser.add_argument("--home", default=None, help="home whose label store has the rules teacher's expert labels "
                        f"of highway-v0, only read (default: LLMPPO_HOME or {defaults.HOME}; under --smoke, tiny labels "
                        "of its own)")
    parser.add_argument("--out", default=None, help="write the result as JSON here")
    parser.add_argument("--smoke", action="store_true",
                        help=f"tiny budgets ({SMOKE}) and tiny labels of its own: the script runs, the numbers mean nothing")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    n_steps = PPOConfig().n_steps
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    for name in ("timesteps", "stock_timesteps"):
        if not args.smoke and (getattr(args, name) < 1 or getattr(args, name) % n_steps):
            parser.error(f"--{name.replace('_', '-')} must be a positive multiple of PPO's n_steps ({n_steps})")
    try:  # the default n_envs is always measured: the grid's ratios are to it
        args.grid = sorted({int(n) for n in args.n_envs_grid.split(",") if n} | {args.n_envs, defaults.N_ENVS[PPO]})
        for n in args.grid:
            check_n_envs(n, [PPO], n_steps)
    except (ValueError, BadInput) as exc:
        parser.error(f"--n-envs-grid, --n-envs: {exc}")
    return args


def measure(args, il_home: str) -> list[dict]:
    """``args.rounds`` rounds of every training once, the order reversed every other round."""
    steps, default_n = args.timesteps, defaults.N_ENVS[PPO]
    stock_ppo = SMOKE_STOCK_PPO if args.smoke else PPOConfig()
    il_hit_rates = []

    def il() -> float:
        rate, card = ours(il_config(il_home, steps, args.n_envs))
        il_hit_rates.append(card["guidance"]["hit_rate"])
        return rate

    trainings = {"sb3-envpool": lambda: sb3_envpool(steps, args.n_envs)}
    for n in args.grid:
        trainings[f"ours-envpool-n{n}"] = lambda n=n: ours_baseline("envpool", steps, n)
    trainings["ours-il-envpool"] = il
    trainings["ours-fast"] = lambda: ours_baseline("fast", steps, None)
    trainings["sb3-stock"] = lambda: sb3_stock(args.stock_timesteps, stock_ppo)

    # untimed: the process's first-call costs (torch's first update, the fast core's start-up check)
    ours_baseline("envpool", PPOConfig().n_steps, default_n)
    ours_baseline("fast", PPOConfig().n_steps, None)
    rounds = []
    for r in range(args.rounds):
        order = list(trainings) if r % 2 == 0 else list(trainings)[::-1]
        s = {name: trainings[name]() for name in order}
        rounds.append({"order": order, "steps_per_s": s, "ratios": round_ratios(s, args.n_envs),
                       "n_envs_vs_default": {str(n): s[f"ours-envpool-n{n}"] / s[f"ours-envpool-n{default_n}"]
                                             for n in args.grid},
                       "il_label_hit_rate": il_hit_rates[-1]})
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{k} {v:.1f}" for k, v in s.items()) + " steps/s",
              flush=True)
    return rounds


def summarise(args, rounds: list[dict], labels: dict) -> dict:
    """Medians over rounds and the targets' verdicts; prints one line per ratio."""
    default_n = defaults.N_ENVS[PPO]
    per = {k: [rd["ratios"][k] for rd in rounds] for k in rounds[0]["ratios"]}
    per_n = {n: [rd["n_envs_vs_default"][n] for rd in rounds] for n in rounds[0]["n_envs_vs_default"]}
    med = {k: statistics.median(v) for k, v in per.items()}
    targets = {k: {"floor": floor, "median": med[k], "met": med[k] >= floor} for k, floor in TARGETS.items()}

    def target(k: str) -> str:
        return f"target >= {TARGETS[k]}: {'met' if targets[k]['met'] else 'not met'}; {spread(per[k])}"

    print(f"PPO training, highway-v0, {args.timesteps} steps each, n_envs {args.n_envs} on EnvPool: "
          f"ours on EnvPool / plain SB3 on EnvPool {med['ours-envpool/sb3-envpool']:.2f}x; "
          f"ours on EnvPool / ours on the fast core (n_envs {default_n}) {med['ours-envpool/ours-fast']:.2f}x")
    k = "ours-il-envpool/sb3-envpool"
    print(f"ours il on EnvPool / plain SB3 on EnvPool {med[k]:.2f}x ({target(k)})")
    k = "ours-il-envpool/ours-fast"
    print(f"ours il on EnvPool / ours on the fast core (n_envs {default_n}) {med[k]:.2f}x ({target(k)})")
    k = "sb3-envpool/sb3-stock"
    print(f"plain SB3 on EnvPool / plain SB3 on stock highway-v0 {med[k]:.2f}x "
          f"({args.stock_timesteps} steps on stock; {target(k)})")
    for n, values in per_n.items():
        if n != str(default_n):
            print(f"ours on EnvPool, n_envs {n} / n_envs {default_n} {statistics.median(values):.2f}x ({spread(values)})")
    hit_rate = statistics.median(rd["il_label_hit_rate"] for rd in rounds)
    print(f"il: {labels['expert_labels']} rules expert labels from {labels['home']}, "
          f"label hit rate {100 * hit_rate:.1f}% (median)")
    return {"medians": {"ratios": med,
                        "steps_per_s": {name: statistics.median(rd["steps_per_s"][name] for rd in rounds)
                                        for name in rounds[0]["steps_per_s"]},
                        "n_envs_vs_default": {n: statistics.median(v) for n, v in per_n.items()},
                        "il_label_hit_rate": hit_rate},
            "targets": targets}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="envpool-speed-") as scratch:
        source = args.home
        if source is None and args.smoke:
            source = str(Path(scratch) / "source")
            tiny_labelled_home(source)
        source = source or os.environ.get("LLMPPO_HOME", defaults.HOME)
        il_home = Path(scratch) / "il"
        il_home.mkdir()
        try:
            labels = copy_labels(source, str(il_home), args.timesteps, args.n_envs)
        except BadInput as exc:
            print(f"envpool_speed: {exc}", file=sys.stderr)
            return 2
        rounds = measure(args, str(il_home))
    summary = summarise(args, rounds, labels)
    if args.out:
        stock_ppo = SMOKE_STOCK_PPO if args.smoke else PPOConfig()
        config = {"env_id": HIGHWAY, "policy_obs": POLICY_OBS, "seed": 0, "timesteps": args.timesteps,
                  "stock_timesteps": args.stock_timesteps, "stock_ppo": stock_ppo.to_dict(), "rounds": args.rounds,
                  "n_envs": args.n_envs, "n_envs_grid": args.grid, "default_n_envs": defaults.N_ENVS[PPO],
                  "smoke": args.smoke, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                  "load_average": {"start": load_start, "end": os.getloadavg()},
                  "versions": versions() | {"envpool": envpool_version()}}
        result = {"script": "benchmarks/envpool_speed.py", "argv": sys.argv[1:] if argv is None else argv,
                  "config": config, "labels": labels, "rounds": rounds, **summary}
        atomic_write_json(Path(args.out), result)  # a temp file renamed into place
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
