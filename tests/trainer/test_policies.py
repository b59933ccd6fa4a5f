"""Reference drivers and teachers followed through their labels (trainer/eval/policies.py)."""

import numpy as np
import pyarrow.parquet as pq

from labels.caption.scene import Captioner, CaptionerConfig
from labels.vocab import IDLE, SLOWER
from pipeline.records import Store
from trainer.envs.factory import make_env
from trainer.eval.metrics import run_episode
from trainer.eval.policies import REFERENCE_POLICIES, LabelPolicy, RandomPolicy, RulesPolicy


def test_rules_policy_is_the_stored_labels(tiny_home):
    """Following the rules on the caption = following the rules' stored expert label of each key."""
    meta = pq.read_schema(next((tiny_home / "trajectories").glob("run=*/part-*.parquet"))).metadata
    lanes = int(meta[b"captioner_version"].decode().strip('"').split("-")[-1].removesuffix("lanes"))
    cap = Captioner(CaptionerConfig(lanes))
    with Store(tiny_home / "labels.duckdb", read_only=True) as store:
        expert = store.load_expert("rules", store.prompt_versions("expert", "rules")[0])
    table = pq.read_table(tiny_home / "trajectories")
    rules, stored = RulesPolicy(cap), LabelPolicy(cap, expert)
    for o in table.column("obs").to_pylist():
        o = np.asarray(o, dtype=np.float32)
        assert rules.predict(o)[0] == stored.predict(o)[0]
    assert stored.misses == 0 and stored.hits == table.num_rows


def test_label_policy_counts_misses_and_idles():
    cap = Captioner(CaptionerConfig(3))
    policy = LabelPolicy(cap, {})
    assert policy.predict(np.zeros((5, 5), np.float32))[0] == IDLE and policy.misses == 1


def test_references_repeat_and_differ():
    env = make_env("highway-fast-v0", 8)
    slower = run_episode(env, REFERENCE_POLICIES["always-slower"](), seed=10_000)
    assert slower.action_counts[SLOWER] == slower.survival_steps and sum(slower.action_counts) == slower.survival_steps
    assert slower.distance > 0 and slower.total_reward > 0
    a = run_episode(env, RandomPolicy(), seed=10_001)
    b = run_episode(env, RandomPolicy(), seed=10_001)  # re-seeded per episode: the same actions again
    assert a == b
    c = run_episode(env, RandomPolicy(), seed=10_002)
    assert c.action_counts != a.action_counts or c.total_reward != a.total_reward
    env.close()
