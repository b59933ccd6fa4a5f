"""``RoadState``: the vehicles of one ``FastRoad`` as arrays, one row per vehicle in road order.

While a road runs its frames as batches (trainer/envs/fastsim/frame.py) the changing state of
its ``FastIDMVehicle``s lives here and nowhere else: the vehicles read and write it through
their properties (trainer/envs/fastsim/vehicle.py), so a frame updates all of them with one
numpy call per quantity instead of a Python loop. Other vehicles (the ego's ``MDPVehicle``)
keep their own attributes; their rows are copied in before a frame acts (``pull_plain``)
and written back after it steps. Values are stored as float64, the type stock arithmetic
gives them, so every number is the one the stock objects would hold.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.objects import RoadObject

from trainer.envs.fastsim.vehicle import FastIDMVehicle


def lane_bounds(lanes: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``lane.on_lane(..., margin=1)``'s bounds per lane: half width plus the margin, back and end."""
    return (np.array([lane.width_at(0) / 2 + 1 for lane in lanes]),
            np.array([-lane.VEHICLE_LENGTH for lane in lanes]),
            np.array([lane.length + lane.VEHICLE_LENGTH for lane in lanes]))


class RoadState:
    """Arrays of the road's vehicles; ``attach`` moves the IDM vehicles' state into them."""

    def __init__(self, vehicles: list, lanes: list) -> None:
        n = len(vehicles)
        self.vehicles = list(vehicles)
        self.lanes = lanes  # FastRoadNetwork.axis_lanes(): (index, lane, sx, sy, length, heading)
        self.column = {index: k for k, (index, *_) in enumerate(lanes)}
        self.geometry = tuple(np.array([entry[k] for entry in lanes], dtype=float) for k in range(2, 6))
        """(start x, start y, length, heading) arrays, one entry per lane (``closest_axis_lanes``)."""
        self.bounds = lane_bounds([lane for _, lane, *_ in lanes])
        """``frame.on_lanes``' bounds of the lanes."""
        self.row_of = {id(v): k for k, v in enumerate(vehicles)}
        self.is_idm = np.array([type(v) is FastIDMVehicle for v in vehicles], dtype=bool)
        self.is_controlled = np.array([isinstance(v, ControlledVehicle) for v in vehicles], dtype=bool)
        """Who ``change_lane_policy``'s abort check looks at (``isinstance(v, ControlledVehicle)``)."""
        self.controlled = np.array([_acts_as_controlled(v) for v in vehicles], dtype=bool)
        """Vehicles whose act() without a meta-action is ``ControlledVehicle.act``'s control alone (the ego)."""
        self.idm_rows = np.flatnonzero(self.is_idm)
        self.plain_rows = np.flatnonzero(~self.is_idm).tolist()
        self.position = np.array([v.position for v in vehicles], dtype=float).reshape(n, 2)
        self.speed = np.array([v.speed for v in vehicles], dtype=float)
        self.heading = np.array([v.heading for v in vehicles], dtype=float)
        self.timer = np.array([getattr(v, "timer", 0.0) for v in vehicles], dtype=float)
        self.crashed = np.array([v.crashed for v in vehicles], dtype=bool)
        self.lane = np.array([self.column[v.lane_index] for v in vehicles], dtype=np.intp)
        self.target = np.array([self.column[getattr(v, "target_lane_index", v.lane_index)] for v in vehicles],
                               dtype=np.intp)
        self.steer = np.array([v.action["steering"] for v in vehicles], dtype=float)
        self.acc = np.array([v.action["acceleration"] for v in vehicles], dtype=float)
        self.has_impact = np.array([v.impact is not None for v in vehicles], dtype=bool)
        self.impact = np.array([v.impact if v.impact is not None else (0.0, 0.0) for v in vehicles],
                               dtype=float).reshape(n, 2)
        self.refresh_constants()

    def refresh_constants(self) -> None:
        """What no frame changes, read again from the objects (once a policy step)."""
        vehicles = self.vehicles
        self.delta = np.array([getattr(v, "DELTA", 0.0) for v in vehicles], dtype=float)
        self.target_speed = np.array([getattr(v, "target_speed", 0) for v in vehicles], dtype=float)
        self.lane_change = np.array([bool(getattr(v, "enable_lane_change", False)) for v in vehicles], dtype=bool)
        self.has_route = np.array([bool(getattr(v, "route", None)) for v in vehicles], dtype=bool)
        self.half_length = np.array([v.LENGTH / 2 for v in vehicles], dtype=float)
        self.max_speed = np.array([v.MAX_SPEED for v in vehicles], dtype=float)
        self.min_speed = np.array([v.MIN_SPEED for v in vehicles], dtype=float)
        self.diagonal = np.array([v.diagonal for v in vehicles], dtype=float)
        self.half_width = np.array([v.WIDTH / 2 for v in vehicles], dtype=float)
        self.collidable = np.array([bool(v.collidable) for v in vehicles], dtype=bool)
        self.checks = np.array([bool(v.check_collisions) for v in vehicles], dtype=bool)
        self.stock_collisions = all(type(v)._is_colliding is RoadObject._is_colliding
                                    and type(v).polygon is RoadObject.polygon for v in vehicles)
        """Whether every vehicle collides by highway-env's own rectangles (collisions.close_pairs_of)."""
        limits = {lane.speed_limit for _, lane, *_ in self.lanes}
        self.shared_speed_limit = next(iter(limits)) if len(limits) == 1 else None
        """The speed limit every lane has (None if they differ or have none): ``BatchFrame``'s free-road ratios."""
        self.side_columns = np.array([self._sides(index, vehicles) for index, *_ in self.lanes], dtype=np.intp)
        """Per lane, the columns of ``network.side_lanes`` in its order (left, right), -1 for none."""
        self.reach = np.array([(2 * lane.width_at(0), lane.length + lane.VEHICLE_LENGTH, bool(lane.forbidden))
                               for _, lane, *_ in self.lanes], dtype=float)
        """Per lane, ``is_reachable_from``'s bounds: lateral width, longitudinal end, forbidden."""
        self.lane_end = np.array([lane.length - lane.VEHICLE_LENGTH / 2 for _, lane, *_ in self.lanes])

    def _sides(self, lane_index, vehicles) -> list[int]:
        network = vehicles[0].road.network if vehicles else None
        sides = [self.column[side] for side in network.side_lanes(lane_index)] if network else []
        return (sides + [-1, -1])[:2]

    def matches(self, vehicles: list) -> bool:
        """Whether the road still holds exactly these vehicles, in this order."""
        return vehicles == self.vehicles

    def attach(self) -> None:
        for row in self.idm_rows.tolist():
            v = self.vehicles[row]
            for name in _ATTRIBUTES:
                v.__dict__.pop(name, None)
            v._soa, v._row = self, row

    def detach(self) -> None:
        """Hand each IDM vehicle its state back as plain attributes (the stock code's own)."""
        for row in self.idm_rows.tolist():
            v = self.vehicles[row]
            values = {name: getattr(v, name) for name in _ATTRIBUTES}
            values["position"] = values["position"].copy()
            if values["impact"] is not None:
                values["impact"] = values["impact"].copy()
            del v._soa, v._row
            v.__dict__.update(values)

    def pull_plain(self) -> None:
        """Copy the other vehicles' state into their rows (they may have changed since the last frame)."""
        for row in self.plain_rows:
            v = self.vehicles[row]
            self.position[row] = v.position
            self.speed[row] = v.speed
            self.heading[row] = v.heading
            self.crashed[row] = v.crashed
            self.lane[row] = self.column[v.lane_index]
            self.target[row] = self.column[getattr(v, "target_lane_index", v.lane_index)]
            self.target_speed[row] = getattr(v, "target_speed", 0)


STEERING_CONSTANTS = ("KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE", "KP_A")


def _acts_as_controlled(v) -> bool:
    """Whether ``frame.decide`` may leave ``v``'s act() to the batch (``idm.act``): a stock
    ``MDPVehicle`` or ``ControlledVehicle`` whose control constants are the IDM vehicles'."""
    return (type(v) in (MDPVehicle, ControlledVehicle)
            and all(getattr(v, name) == getattr(FastIDMVehicle, name) for name in STEERING_CONSTANTS))


_ATTRIBUTES = ("position", "speed", "heading", "timer", "crashed", "impact", "action", "lane_index", "lane",
               "target_lane_index")
"""The FastIDMVehicle properties backed by the arrays."""
