"""Callbacks that make the guidance visible: named terms and hit rates in SB3's logger."""

from __future__ import annotations

from collections import defaultdict

from stable_baselines3.common.callbacks import BaseCallback

from labels.vocab import CURVE, SeedRange
from trainer.eval.metrics import batch_size, run_episodes


class GuidanceLogger(BaseCallback):
    """Sums each named guidance term and counts label hits/misses from the step infos.

    Logged per rollout as ``guidance/<term>`` (mean per step) and ``guidance/hit_rate``;
    the totals stay on the callback for the retrain summary.
    """

    def __init__(self) -> None:
        super().__init__()
        self.term_sums: dict[str, float] = defaultdict(float)
        self.hits: dict[str, int] = defaultdict(int)
        self.nearest: dict[str, int] = defaultdict(int)
        """Lookups that took the nearest labelled state's label (``--on-miss nearest``)."""
        self.misses: dict[str, int] = defaultdict(int)
        self.gated: dict[str, int] = defaultdict(int)
        """PRLL's lookups outside its critical-step gate: no label by design, not in the hit rate."""
        self.keys_seen: set[str] = set()
        self.steps = 0
        self._rollout_sums: dict[str, float] = defaultdict(float)
        self._rollout_steps = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            self._rollout_steps += 1
            key = info.get("state_key")
            if key is not None:
                self.keys_seen.add(key)
            for name, value in info.get("guidance", {}).items():
                self.term_sums[name] += value
                self._rollout_sums[name] += value
            nearest, gated = info.get("label_nearest", {}), info.get("label_gated", {})
            for name, hit in info.get("label_hit", {}).items():
                if hit:
                    self.hits[name] += 1
                elif nearest.get(name):
                    self.nearest[name] += 1
                elif gated.get(name):
                    self.gated[name] += 1
                else:
                    self.misses[name] += 1
        return True

    def _on_rollout_end(self) -> None:
        if not self._rollout_steps:
            return
        for name, total in self._rollout_sums.items():
            self.logger.record(f"guidance/{name}", total / self._rollout_steps)
        if self.lookups:
            self.logger.record("guidance/hit_rate", self.hit_rate)
        self._rollout_sums.clear()
        self._rollout_steps = 0

    @property
    def lookups(self) -> int:
        return sum(self.hits.values()) + sum(self.nearest.values()) + sum(self.misses.values())

    @property
    def hit_rate(self) -> float:
        """Exact hits per lookup; nearest hits are not hits (they are counted apart)."""
        return sum(self.hits.values()) / self.lookups if self.lookups else float("nan")

    def summary(self) -> dict:
        return {
            "steps": self.steps,
            "lookups": self.lookups,
            "hits": dict(self.hits),
            "nearest": dict(self.nearest),
            "misses": dict(self.misses),
            "gated": dict(self.gated),
            "hit_rate": self.hit_rate if self.lookups else None,
            "distinct_keys_seen": len(self.keys_seen),
            "term_means": {k: v / max(self.steps, 1) for k, v in self.term_sums.items()},
        }




class LearningCurve(BaseCallback):
    """Evaluates the policy every ``every`` env steps (at the next rollout end) on ``episodes`` fixed seeds.

    Each point (SR%, SS_mean, SS_min at an env step count) goes to SB3's logger under
    ``curve/*`` (so to CSV and TensorBoard when those formats are configured) and stays on
    ``self.points`` for the ``learning_curves`` table. It uses its own envs (one batch) and greedy
    actions, which draw no random numbers, so training is the same with or without it.
    """

    def __init__(self, make_eval_env, every: int, episodes: int, seeds: SeedRange = CURVE) -> None:
        super().__init__()
        if every <= 0 or episodes <= 0:
            raise ValueError("learning curve: every and episodes must be > 0")
        self.make_eval_env, self.every, self.episodes, self.seeds = make_eval_env, every, episodes, seeds
        self.points: list[dict] = []
        self._envs = None
        self._next = 0

    def _evaluate(self) -> None:

        if self._envs is None:
            self._envs = [self.make_eval_env() for _ in range(batch_size(self.episodes))]
        results = run_episodes(self._envs, self.model, self.seeds.seeds(self.episodes))
        steps = [r.survival_steps for r in results]
        point = {
            "timesteps": int(self.num_timesteps),
            "episodes": self.episodes,
            "sr": 100.0 * sum(not r.crashed for r in results) / self.episodes,
            "ss_mean": sum(steps) / self.episodes,
            "ss_min": min(steps),
            "mean_speed": sum(r.mean_speed for r in results) / self.episodes,
            "mean_return": sum(r.total_reward for r in results) / self.episodes,
        }
        self.points.append(point)
        for name in ("sr", "ss_mean", "ss_min", "mean_speed", "mean_return"):
            self.logger.record(f"curve/{name}", point[name])
        self.logger.record("curve/timesteps", point["timesteps"])
        self.logger.dump(self.num_timesteps)
        self._next = self.num_timesteps + self.every

    def _on_training_start(self) -> None:
        self._evaluate()  # the untrained policy: every curve starts at step 0

    def _on_rollout_start(self) -> None:
        # between two rollouts the policy has learnt from exactly num_timesteps steps, so a
        # point at step t measures the policy trained on t steps (points fall on rollout ends)
        if self.num_timesteps >= self._next:
            self._evaluate()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if not self.points or self.points[-1]["timesteps"] != self.num_timesteps:
            self._evaluate()
        for env in self._envs or []:
            env.close()
