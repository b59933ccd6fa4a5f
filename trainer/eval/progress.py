"""A tqdm progress bar for SB3 training that also works in worker processes (one line each)."""

from __future__ import annotations

import sys

from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm


class TrainingProgress(BaseCallback):
    def __init__(self, total: int, desc: str, position: int = 0) -> None:
        super().__init__()
        self.total, self.desc, self.position = total, desc, position
        self.bar = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, desc=self.desc, unit="step", file=sys.stderr, position=self.position,
                        leave=True, disable=None, mininterval=2.0)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()
