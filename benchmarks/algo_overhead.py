"""Guidance overhead per backbone: retrain steps/s of a guided method / plain SB3 of the same algorithm.

For each backbone (PPO, DQN, SAC) and each of PRLL's systems (``prll``: the regulariser in
the loss, its lookup per step and the preference reward wrapper; ``ellm``: the similarity
reward wrapper), one short training with the guidance and the guidance logger against the
plain SB3 class on the same env config, seed and hyperparameters. Both use learning rate
0, so they take exactly the same actions in exactly the same states (our code draws no
random numbers): the ratio is the guidance's own cost, not a difference in crashes and
resets. Rounds alternate plain, guided, plain, ...; each printed ratio is the median of
the per-round ratios (this shared machine's speed drifts within a minute). Target >= 0.95.
The same ratio per CPU second of the training process follows: training is single-threaded,
so it equals the wall ratio on a free core, and it leaves out the time other jobs take the core
away (not their effect on caches and memory bandwidth, which still blurs it).

On a loaded 2-core machine the end-to-end ratio swings by +-30% between rounds, so an
accounting follows each line, timed in one interleaved loop that drift cannot blur: the
update (``train()``) of the PRLL subclass against the plain class's, on the very same
model and buffer (the fastest of 15 each), and the per-step cost of the wrappers' caption +
lookup against one env step; ``implied`` is the throughput ratio those costs give.

    python benchmarks/algo_overhead.py --env highway-fast-v0 --rounds 3 --steps 768
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from pipeline import methods  # noqa: E402
from pipeline.stages import label, retrain, rollout  # noqa: E402
from trainer.algos.prll_ppo import SimilarityLookup  # noqa: E402
from trainer.algos.registry import make_model  # noqa: E402
from trainer.envs.factory import make_vec_env  # noqa: E402
from trainer.eval.callbacks import GuidanceLogger  # noqa: E402


def steps_per_s(cfg: retrain.RetrainConfig, table, guided: bool) -> tuple[float, float]:
    """One training of ``cfg.timesteps`` steps at learning rate 0, plain SB3 or with the method's guidance.

    Returns (steps per wall second, steps per CPU second of this process). Training runs on
    one thread (torch and the env), so on a free core the two agree; on a shared machine the
    CPU rate leaves out the time other jobs hold the core, the wall rate is what a user waits for.
    """
    cfg = replace(cfg, **{cfg.algo: replace(cfg.algo_config, learning_rate=0.0)})
    wrap = cfg.spec.wrapper(cfg, table) if guided else None
    venv = make_vec_env(cfg.env_id, seed=cfg.seed, max_steps=cfg.max_steps, wrap=wrap, sim=cfg.sim, actions=cfg.actions)
    lookup = SimilarityLookup(table) if guided and cfg.spec.uses_prll_loss else None
    model = make_model(cfg.algo, venv, cfg.seed, cfg.algo_config, cfg.prll_alpha, lookup)
    t, cpu = time.perf_counter(), time.process_time()
    model.learn(cfg.timesteps, callback=[GuidanceLogger()] if guided else [])
    seconds, cpu_seconds = time.perf_counter() - t, time.process_time() - cpu
    venv.close()
    return cfg.timesteps / seconds, cfg.timesteps / cpu_seconds


def accounting(cfg: retrain.RetrainConfig, table, repeats: int = 15) -> dict:
    """Per env step [ms]: collecting (env + predict), the plain update, the PRLL update's extra, the lookups.

    Updates alternate plain / PRLL on the same model and buffer; each is the fastest of
    ``repeats`` (the run least disturbed by the other jobs on this machine).
    """
    from trainer.algos.registry import BACKBONES

    cfg = replace(cfg, **{cfg.algo: replace(cfg.algo_config, learning_rate=0.0)})
    b = BACKBONES[cfg.algo]
    venv = make_vec_env(cfg.env_id, seed=cfg.seed, max_steps=cfg.max_steps, sim=cfg.sim, actions=cfg.actions)
    model = make_model(cfg.algo, venv, cfg.seed, cfg.algo_config, cfg.prll_alpha, SimilarityLookup(table))
    on_policy = cfg.algo == "ppo"
    t = time.perf_counter()
    if on_policy:  # one rollout, no update
        collect = cfg.ppo.n_steps
        _, callback = model._setup_learn(collect, None)
        model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=collect)
    else:  # the random-action warm-up, no update; then a buffer to sample from
        collect = cfg.algo_config.learning_starts
        model.learn(collect)
    env_ms = 1e3 * (time.perf_counter() - t) / collect
    grad_steps = 32

    def update(cls) -> float:
        t = time.perf_counter()
        if on_policy:
            cls.train(model)
        else:
            cls.train(model, gradient_steps=grad_steps, batch_size=model.batch_size)
        return time.perf_counter() - t

    plain_s, prll_s = [], []
    for _ in range(repeats):
        plain_s.append(update(b.plain))
        prll_s.append(update(b.prll))
    per_update = cfg.ppo.n_steps if on_policy else grad_steps / cfg.algo_config.train_freq  # env steps per timed call
    plain_ms = 1e3 * min(plain_s) / per_update
    extra_ms = 1e3 * (min(prll_s) - min(plain_s)) / per_update if cfg.spec.uses_prll_loss else 0.0
    # the wrappers' lookups (caption + key + dict, one per reward term); the buffer's is in env_ms
    obs = model.env.reset()
    n = 200
    t = time.perf_counter()
    for i in range(n):
        o = obs[0] + 1e-7 * i  # a fresh observation each time: no caption cache hit
        for _ in [p for p in cfg.spec.parts if p.wrap is not None]:
            table.similarity.get(table.captioner.key(o))
    lookup_ms = 1e3 * (time.perf_counter() - t) / n
    venv.close()
    base = env_ms + plain_ms
    return {"env_ms": env_ms, "plain_ms": plain_ms, "extra_ms": extra_ms, "lookup_ms": lookup_ms,
            "implied": base / (base + max(extra_ms, 0.0) + lookup_ms)}


def report(ratios: list[float]) -> str:
    return f"{statistics.median(ratios):.3f}  (median of {len(ratios)} rounds, range {min(ratios):.3f}-{max(ratios):.3f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=768, help="env steps per training (DQN and SAC start learning at 200)")
    p.add_argument("--algos", default=",".join(methods.ALGOS))
    p.add_argument("--methods", default="prll,ellm")
    args = p.parse_args()
    torch.set_num_threads(1)
    quiet = lambda m: None  # noqa: E731

    with tempfile.TemporaryDirectory() as tmp:
        print(f"algo_overhead: small pipeline in {tmp}", flush=True)
        rollout.run(rollout.RolloutConfig(home=tmp, env_id=args.env, timesteps=1024, episodes=20), log=quiet)
        label.run(label.LabelConfig(home=tmp, tasks=["suggest", "prefer"]), log=quiet)
        for algo in args.algos.split(","):
            for method in args.methods.split(","):
                cfg = retrain.RetrainConfig(home=tmp, method=method, algo=algo, env_id=args.env, timesteps=args.steps)
                cfg.validate()
                table, _ = retrain.load_labels(cfg, retrain.Artifacts(tmp))
                wall, cpu = [], []
                for _ in range(args.rounds):
                    plain = steps_per_s(cfg, table, guided=False)
                    guided = steps_per_s(cfg, table, guided=True)
                    wall.append(guided[0] / plain[0])
                    cpu.append(guided[1] / plain[1])
                print(f"{methods.display(methods.model_name(method, algo)):<40} / plain SB3 {algo.upper()}, steps/s:  "
                      f"{report(wall)}  (target >= 0.95)", flush=True)
                print(f"    per CPU second of the training process: {report(cpu)}", flush=True)
                a = accounting(cfg, table)
                print(f"    accounting per env step: env + predict {a['env_ms']:.2f} ms, plain update {a['plain_ms']:.2f} ms, "
                      f"PRLL update extra {a['extra_ms']:.3f} ms, lookups {a['lookup_ms']:.3f} ms; "
                      f"implied ratio {a['implied']:.3f}", flush=True)


if __name__ == "__main__":
    main()
