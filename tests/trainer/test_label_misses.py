"""Each episode's label misses (trainer/eval/metrics.py ``label_misses``), alone and in a batch."""

from labels.caption.scene import Captioner, CaptionerConfig
from labels.vocab import FASTER, IDLE
from trainer.envs.factory import lanes_count, make_env
from trainer.eval.metrics import run_episode, run_episodes
from trainer.eval.policies import REFERENCE_POLICIES, LabelPolicy, RulesPolicy

ENV = "highway-fast-v0"


def _partial_labels(cap: Captioner, seed: int, steps: int) -> dict[str, int]:
    """FASTER on the keys that one always-IDLE episode sees: other episodes hit some and miss others."""
    env = make_env(ENV, steps)
    obs, _ = env.reset(seed=seed)
    keys, done = {cap.key(obs)}, False
    while not done:
        obs, _, term, trunc, _ = env.step(IDLE)
        keys.add(cap.key(obs))
        done = term or trunc
    return {k: FASTER for k in keys}


def test_misses_are_counted_per_episode_also_in_a_batch():
    cap = Captioner(CaptionerConfig(lanes_count(ENV)))
    expert = _partial_labels(cap, 10_000, 8)
    seeds = [10_000 + i for i in range(4)]
    alone, policy = make_env(ENV, 8), LabelPolicy(cap, expert)
    one_by_one = [run_episode(alone, policy, seed, i) for i, seed in enumerate(seeds)]
    assert sum(r.label_misses for r in one_by_one) == policy.misses
    assert all(0 <= r.label_misses <= r.survival_steps for r in one_by_one)
    assert len({r.label_misses for r in one_by_one}) > 1  # episodes differ: a batch must keep them apart
    batched = run_episodes([make_env(ENV, 8) for _ in range(2)], LabelPolicy(cap, expert), seeds)
    assert batched == one_by_one
    # no labels: every step a miss, every action IDLE; policies that follow no labels record None
    empty = run_episode(alone, LabelPolicy(cap, {}), seeds[1])
    assert empty.label_misses == empty.survival_steps == empty.action_counts[IDLE]
    assert run_episode(alone, RulesPolicy(cap), seeds[1]).label_misses is None
    assert run_episode(alone, REFERENCE_POLICIES["always-idle"](), seeds[1]).row()["label_misses"] is None
