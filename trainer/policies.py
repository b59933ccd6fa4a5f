"""Policies other than PPO models, with SB3's ``predict`` signature so evaluation treats all alike."""

from __future__ import annotations

import numpy as np

from labels.captioner import Captioner
from labels.rules import RulesTeacher


class RulesPolicy:
    """The rules teacher followed directly: caption the observation, take its expert action.

    This is the "rules teacher as a policy" row of the table: an upper reference for what
    imitation of the teacher can reach.
    """

    def __init__(self, captioner: Captioner) -> None:
        self.captioner = captioner
        self.teacher = RulesTeacher()

    def predict(self, obs: np.ndarray, deterministic: bool = True):
        return np.int64(self.teacher.act(self.captioner.caption(obs))), None
