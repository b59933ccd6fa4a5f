"""``FastKinematicObservation``: highway-env's Kinematics observation without pandas (part of
the fast simulator, trainer/envs/fastsim/road.py, which re-exports it)."""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.envs.common.observation import KinematicObservation
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.kinematics import Vehicle


class FastKinematicObservation(KinematicObservation):
    """``KinematicObservation`` without pandas: the same float64 arithmetic on a numpy array.

    Stock ``observe`` builds two DataFrames from full ``to_dict()`` records (13 features,
    lane offsets included) to keep 5 of them; on highway-fast-v0 that was 38% of a step.
    Here only the observed features are computed, with the same expressions in the same
    order (``x - origin_x``, ``utils.lmap``, ``np.clip``, then the float32 cast).
    """

    COLUMNS = ("presence", "x", "y", "vx", "vy")

    @classmethod
    def supports(cls, config: dict) -> bool:
        """Whether a Kinematics observation config is one this class reproduces exactly."""
        return (
            config.get("type") == "Kinematics"
            and tuple(config.get("features") or cls.FEATURES) == cls.COLUMNS
            and config.get("order", "sorted") == "sorted"
            and not config.get("absolute", False)
        )

    def _row(self, v: Vehicle, origin: Vehicle | None) -> list[float]:
        velocity = v.velocity
        row = [1, v.position[0], v.position[1], velocity[0], velocity[1]]
        if origin is not None:
            origin_velocity = origin.velocity
            row[1] -= origin.position[0]
            row[2] -= origin.position[1]
            row[3] -= origin_velocity[0]
            row[4] -= origin_velocity[1]
        return row

    def _ensure_features_range(self) -> None:
        if not self.features_range:  # the stock normalize_obs default, verbatim
            side_lanes = self.env.road.network.all_side_lanes(self.observer_vehicle.lane_index)
            self.features_range = {
                "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
                "y": [
                    -AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                    AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                ],
                "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
                "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
            }

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        ego = self.observer_vehicle
        rows = [self._row(ego, None)]
        close = self.env.road.close_objects_to(
            ego,
            self.env.PERCEPTION_DISTANCE,
            count=self.vehicles_count - 1,
            see_behind=self.see_behind,
            sort=True,
            vehicles_only=not self.include_obstacles,
        )
        rows += [self._row(v, ego) for v in close[-self.vehicles_count + 1 :]]
        obs = np.array(rows, dtype=np.float64)
        if self.normalize:
            self._ensure_features_range()
            for column, feature in enumerate(self.COLUMNS):
                if feature in self.features_range:
                    low, high = self.features_range[feature]
                    obs[:, column] = utils.lmap(obs[:, column], [low, high], [-1, 1])
                    if self.clip:
                        obs[:, column] = np.clip(obs[:, column], -1, 1)
        if obs.shape[0] < self.vehicles_count:
            obs = np.vstack([obs, np.zeros((self.vehicles_count - obs.shape[0], len(self.COLUMNS)))])
        return obs.astype(self.space().dtype)
