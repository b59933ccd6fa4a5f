"""``FastIDMVehicle`` and ``scalar_clip``: highway-env's IDM vehicle with numpy's clip rules in plain floats."""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

FAST_IDM_PATH = "trainer.envs.fastsim.vehicle.FastIDMVehicle"
STOCK_IDM_PATH = "highway_env.vehicle.behavior.IDMVehicle"


def scalar_clip(x, low, high):
    """``np.clip`` for one number, with numpy's own rules, as a Python float.

    ``np.clip`` on a Python float costs ~5 us through numpy's dispatch; IDM calls it ~7
    times per vehicle per frame. numpy 2.x keeps ``x`` when it equals a bound (so -0.0
    stays -0.0) and returns NaN if any input is NaN; tests/trainer/test_fast_sim.py
    compares the bits on the edge cases.
    """
    if x != x or low != low or high != high:
        return float(x if x != x else np.nan)
    if x < low:
        x = low
    if x > high:
        x = high
    return float(x)



class FastIDMVehicle(IDMVehicle):
    """``IDMVehicle`` with ``scalar_clip`` for ``np.clip``; otherwise the stock methods verbatim.

    Only ``act``, ``acceleration`` and ``steering_control`` are copied (from highway-env
    1.12.1); every other line of behaviour is inherited. ``mobil`` answers from the
    frame's batch (trainer/envs/fastsim/frame.py) when its road computed one for this lane.
    """

    def mobil(self, lane_index) -> bool:
        decided = getattr(self.road, "_mobil", None)
        if decided:
            answer = decided.get((id(self), lane_index))
            if answer is not None:
                return answer
        return super().mobil(lane_index)

    def act(self, action: dict | str = None):
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = self.steering_control(self.target_lane_index)
        action["steering"] = scalar_clip(action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(
            ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
        )
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
            )
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = scalar_clip(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = scalar_clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2
            )
        return acceleration

    def steering_control(self, target_lane_index) -> float:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(scalar_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + scalar_clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(
            scalar_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1)
        )
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = scalar_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)
