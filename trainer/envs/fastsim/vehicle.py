"""``FastIDMVehicle`` and ``scalar_clip``: highway-env's IDM vehicle with numpy's clip rules in plain floats."""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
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



def _state_property(name: str, read=None, write=None) -> property:
    """An attribute kept in the instance's ``__dict__`` while the vehicle is detached, and
    in its road's arrays (``RoadState``, trainer/envs/fastsim/state.py) while attached:
    ``read(state, row)`` / ``write(state, row, value)``, or the array of the same name."""

    def get(self):
        state = self._soa
        if state is None:
            return self.__dict__[name]
        return read(state, self._row) if read else getattr(state, name)[self._row]

    def set(self, value) -> None:
        state = self._soa
        if state is None:
            self.__dict__[name] = value
        elif write:
            write(state, self._row, value)
        else:
            getattr(state, name)[self._row] = value

    return property(get, set, doc=f"``{name}``, from the road's arrays while attached.")


def _write_impact(state, row, value) -> None:
    if value is None:
        state.has_impact[row] = False
    else:
        state.impact[row] = value
        state.has_impact[row] = True


def _write_action(state, row, action: dict) -> None:
    state.steer[row] = action["steering"]
    state.acc[row] = action["acceleration"]


def _write_lane(state, row, lane) -> None:
    if lane is not state.lanes[state.lane[row]][1]:
        raise RuntimeError("an attached vehicle's lane follows its lane_index; set lane_index")


class FastIDMVehicle(IDMVehicle):
    """``IDMVehicle`` with ``scalar_clip`` for ``np.clip``; otherwise the stock methods verbatim.

    Only ``act``, ``acceleration`` and ``steering_control`` are copied (from highway-env
    1.12.1); every other line of behaviour is inherited. ``mobil`` answers from the
    frame's batch (trainer/envs/fastsim/frame.py) when its road computed one for this lane.

    Its changing state (position, speed, heading, lanes, timer, action, crash and impact)
    lives in its road's arrays while the road runs frames as batches (``RoadState``), so
    a frame updates every vehicle with one numpy call per quantity; stock code reads and
    writes the same values through these properties, and in the instance while detached.
    """

    _soa = None  # the RoadState holding this vehicle's state, or None (detached)
    _row = -1

    position = _state_property("position")
    speed = _state_property("speed", read=lambda s, row: float(s.speed[row]))
    heading = _state_property("heading")
    timer = _state_property("timer")
    crashed = _state_property("crashed", read=lambda s, row: bool(s.crashed[row]))
    impact = _state_property("impact", read=lambda s, row: s.impact[row] if s.has_impact[row] else None,
                             write=_write_impact)
    action = _state_property("action", write=_write_action,
                             read=lambda s, row: {"steering": float(s.steer[row]), "acceleration": float(s.acc[row])})
    lane_index = _state_property("lane_index", read=lambda s, row: s.lanes[s.lane[row]][0],
                                 write=lambda s, row, index: s.lane.__setitem__(row, s.column[index]))
    lane = _state_property("lane", read=lambda s, row: s.lanes[s.lane[row]][1], write=_write_lane)
    target_lane_index = _state_property("target_lane_index", read=lambda s, row: s.lanes[s.target[row]][0],
                                        write=lambda s, row, index: s.target.__setitem__(row, s.column[index]))

    def mobil(self, lane_index) -> bool:
        decided = getattr(self.road, "_mobil", None)
        if decided:
            answer = decided.get((id(self), lane_index))
            if answer is not None:
                return answer
        return super().mobil(lane_index)

    def change_lane_policy(self) -> None:
        """``IDMVehicle.change_lane_policy`` verbatim, except that the abort check of an
        attached vehicle visits only the vehicles that pass its cheap conditions, found in
        the road's arrays (ours: marked); the others are skipped by the stock loop's own
        ``if`` before anything is computed, so the first match is the stock one."""
        # If a lane change is already ongoing
        if self.lane_index != self.target_lane_index:
            # If we are on correct route but bad lane: abort it if someone else is already changing into the same lane
            if self.lane_index[:2] == self.target_lane_index[:2]:
                for v in self._abort_candidates():  # ours: the stock loop runs over self.road.vehicles
                    if (
                        v is not self
                        and v.lane_index != self.target_lane_index
                        and isinstance(v, ControlledVehicle)
                        and v.target_lane_index == self.target_lane_index
                    ):
                        d = self.lane_distance_to(v)
                        d_star = self.desired_gap(self, v)
                        if 0 < d < d_star:
                            self.target_lane_index = self.lane_index
                            break
            return

        # else, at a given frequency,
        if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0

        # decide to make a lane change
        for lane_index in self.road.network.side_lanes(self.lane_index):
            # Is the candidate lane close enough?
            if not self.road.network.get_lane(lane_index).is_reachable_from(
                self.position
            ):
                continue
            # Only change lane when the vehicle is moving
            if np.abs(self.speed) < 1:
                continue
            # Does the MOBIL model recommend a lane change?
            if self.mobil(lane_index):
                self.target_lane_index = lane_index

    def _abort_candidates(self) -> list:
        """The road's vehicles, in road order, that may pass the abort check's conditions:
        all of them while detached; while attached, those heading for this vehicle's target
        lane from another lane (their rows in the road's arrays), and every vehicle that
        keeps its own attributes (whose row may lag behind its act() this frame)."""
        state = self._soa
        if state is None or not state.matches(self.road.vehicles):
            return self.road.vehicles
        target = state.target[self._row]
        rows = np.flatnonzero(((state.target == target) & (state.lane != target)) | ~state.is_idm)
        return [state.vehicles[row] for row in rows.tolist()]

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
