"""Callbacks that make the guidance visible: named terms and hit rates in SB3's logger."""

from __future__ import annotations

from collections import defaultdict

from stable_baselines3.common.callbacks import BaseCallback


class GuidanceLogger(BaseCallback):
    """Sums each named guidance term and counts label hits/misses from the step infos.

    Logged per rollout as ``guidance/<term>`` (mean per step) and ``guidance/hit_rate``;
    the totals stay on the callback for the retrain summary.
    """

    def __init__(self) -> None:
        super().__init__()
        self.term_sums: dict[str, float] = defaultdict(float)
        self.hits: dict[str, int] = defaultdict(int)
        self.misses: dict[str, int] = defaultdict(int)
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
            for name, hit in info.get("label_hit", {}).items():
                if hit:
                    self.hits[name] += 1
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
        return sum(self.hits.values()) + sum(self.misses.values())

    @property
    def hit_rate(self) -> float:
        return sum(self.hits.values()) / self.lookups if self.lookups else float("nan")

    def summary(self) -> dict:
        return {
            "steps": self.steps,
            "lookups": self.lookups,
            "hits": dict(self.hits),
            "misses": dict(self.misses),
            "hit_rate": self.hit_rate if self.lookups else None,
            "distinct_keys_seen": len(self.keys_seen),
            "term_means": {k: v / max(self.steps, 1) for k, v in self.term_sums.items()},
        }
