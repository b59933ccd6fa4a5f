"""The fast core's road: highway-env's ``Road``, ``RoadNetwork`` and envs, bit for bit, faster.

``FastRoad`` answers neighbour queries from per-frame lane tables (built once a frame,
bisected after), keeps only collision pairs that can pass highway-env's own pre-check, and
runs each frame as whole-frame batches (``frame.py``) when every vehicle and lane allows it.
``FastRoadNetwork`` skips lanes that cannot be the closest, ``AxisAlignedLane`` projects onto
+x lanes in plain floats. Each shortcut is exact for the reason its docstring gives; anything
this module cannot do exactly falls back to the stock code, and ``check_highway_version``
refuses a highway-env or numpy it was not verified against. How and why: docs/simulator.md.
"""

from __future__ import annotations

import functools
from bisect import bisect_left, bisect_right

import highway_env
import numpy as np
from highway_env.envs.common.observation import KinematicObservation
from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Landmark, RoadObject

from trainer.envs.fastsim import batch, collisions, kernels
from trainer.envs.fastsim.collisions import COLLISION_MARGIN
from trainer.envs.fastsim.frame import IDM_CONSTANTS, PLAIN_KINDS, on_lane_sorted
from trainer.envs.fastsim.frame import step as step_frame
from trainer.envs.fastsim.observation import FastKinematicObservation
from trainer.envs.fastsim.state import RoadState, lane_bounds
from trainer.envs.fastsim.vehicle import FAST_IDM_PATH, STOCK_IDM_PATH, FastIDMVehicle, scalar_clip

VERIFIED_HIGHWAY_ENV = "1.12.1"
# Lane-pruning slack [m]: a lane is skipped only if its lateral offset, computed in plain
# floats, exceeds the best exact distance by more than this.
LANE_MARGIN = 1e-6


class HighwayVersionError(RuntimeError):
    """The fast core cannot vouch for exactness here (another highway-env, or numpy disagrees)."""


def check_highway_version(installed: str | None = None) -> None:
    """Refuse to run the fast core where it was not verified: another highway-env version,
    or a numpy whose ``np.clip`` / ``np.dot`` round differently from our scalar versions."""
    installed = installed or highway_env.__version__
    if installed != VERIFIED_HIGHWAY_ENV:
        raise HighwayVersionError(
            f"the fast simulator was verified against highway-env {VERIFIED_HIGHWAY_ENV}, "
            f"but {installed} is installed; install highway-env=={VERIFIED_HIGHWAY_ENV} "
            "or run with --sim stock"
        )
    problem = _primitives_problem()
    if problem:
        raise HighwayVersionError(f"the fast simulator's scalar arithmetic differs from numpy {np.__version__} "
                                  f"here ({problem}); run with --sim stock")


@functools.lru_cache(maxsize=1)
def _primitives_problem() -> str | None:
    """Compare, bit for bit, the two scalar replacements with what they replace (once a process)."""
    edge = [-2.0, -1.0, -0.5, -0.0, 0.0, 1e-300, 0.5, 1.0, 2.0, np.inf, -np.inf]
    for x in edge:
        for low, high in ((-1, 1), (0, 30.0), (-np.pi / 4, np.pi / 4)):
            if np.float64(np.clip(x, low, high)).tobytes() != np.float64(scalar_clip(x, low, high)).tobytes():
                return f"clip({x}, {low}, {high})"
    stock = StraightLane([0.0, 4.0], [10000.0, 4.0])
    fast = AxisAlignedLane.from_lane(stock)
    for p in [(x, y) for x in edge[:-2] for y in (-0.0, 0.0, 4.0, 3.999999, -7.5)]:
        position = np.array(p)
        if np.array(stock.local_coordinates(position)).tobytes() != np.array(fast.local_coordinates(position)).tobytes():
            return f"local_coordinates({p})"
    return None


class AxisAlignedLane(StraightLane):
    """A ``StraightLane`` along +x (every lane of highway-v0), projected in plain floats.

    ``local_coordinates`` is the most called function of the simulation (~400 times a
    frame). Stock computes ``np.dot(position - start, direction)`` on 2-vectors. With
    direction exactly (1, 0) and lateral direction exactly (-0, 1) every product is exact
    (x * 1 = x, x * 0 = +-0), so ``0.0 + dx * d0 + dy * d1`` is the same number whatever
    the summation order or FMA use; the leading ``0.0 +`` reproduces np.dot's +0.0
    accumulator, so even the sign of a zero matches (only a NaN's sign bit may differ, for
    non-finite positions). ~0.5 us instead of ~2.2 us.
    """

    @classmethod
    def applies_to(cls, lane) -> bool:
        return (
            type(lane) is StraightLane
            and np.asarray(lane.direction).tobytes() == np.array([1.0, 0.0]).tobytes()
            and np.asarray(lane.direction_lateral).tobytes() == np.array([-0.0, 1.0]).tobytes()
        )

    @classmethod
    def from_lane(cls, lane: StraightLane) -> "AxisAlignedLane":
        fast = cls.__new__(cls)
        fast.__dict__.update(lane.__dict__)
        fast._sx, fast._sy = float(lane.start[0]), float(lane.start[1])
        return fast

    def local_coordinates(self, position) -> tuple[float, float]:
        dx = float(position[0]) - self._sx
        dy = float(position[1]) - self._sy
        return 0.0 + dx * 1.0 + dy * 0.0, 0.0 + dx * -0.0 + dy * 1.0


class FastRoadNetwork(RoadNetwork):
    """``RoadNetwork`` whose closest-lane search skips lanes that cannot be the closest.

    Every vehicle asks for its closest lane after every frame (``on_state_update``), and
    the stock search computes ``distance_with_heading`` to every lane. That distance is at
    least the absolute lateral offset, so a straight lane whose offset exceeds the best
    exact distance found (plus ``LANE_MARGIN``) cannot win; the others are compared with
    the stock function, in the stock order, and the first minimum wins as in ``np.argmin``.
    """

    @classmethod
    def from_network(cls, network: RoadNetwork) -> "FastRoadNetwork":
        """The same graph, with every +x straight lane as an ``AxisAlignedLane``."""
        fast = cls()
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for lane in lanes:
                    fast.add_lane(_from, _to, AxisAlignedLane.from_lane(lane) if AxisAlignedLane.applies_to(lane) else lane)
        return fast

    def add_lane(self, _from, _to, lane) -> None:
        super().add_lane(_from, _to, lane)
        self.__dict__.pop("_lanes", None)
        self.__dict__.pop("_axis", None)
        self.__dict__.pop("_column", None)

    def axis_lanes(self) -> list | None:
        """[(index, lane, start_x, start_y, length, heading)] in the stock search order, or
        None unless every lane is an ``AxisAlignedLane`` (what the whole-frame batch needs)."""
        if "_axis" not in self.__dict__:
            lanes = self._lane_list() or []
            self._axis = None
            if lanes and all(type(lane) is AxisAlignedLane for _, lane, *_ in lanes):
                self._axis = [(index, lane, lane._sx, lane._sy, lane.length, lane.heading) for index, lane, *_ in lanes]
        return self._axis

    def axis_column(self) -> dict:
        """{lane index: its position in ``axis_lanes()``} ({} unless all lanes are axis-aligned)."""
        if "_column" not in self.__dict__:
            self._column = {index: k for k, (index, *_) in enumerate(self.axis_lanes() or [])}
        return self._column

    def _lane_list(self) -> list | None:
        """[(index, lane, start_x, start_y, lateral_x, lateral_y)], or None if not all straight."""
        if "_lanes" not in self.__dict__:
            lanes = []
            for _from, to_dict in self.graph.items():
                for _to, lane_list in to_dict.items():
                    for _id, lane in enumerate(lane_list):
                        if not isinstance(lane, StraightLane):
                            self._lanes = None
                            return None
                        sx, sy = (float(c) for c in lane.start)
                        lx, ly = (float(c) for c in lane.direction_lateral)
                        lanes.append(((_from, _to, _id), lane, sx, sy, lx, ly))
            self._lanes = lanes
        return self._lanes

    def get_closest_lane_index(self, position, heading=None):
        lanes = self._lane_list()
        if not lanes:
            return super().get_closest_lane_index(position, heading)
        px, py = float(position[0]), float(position[1])
        bounds = [abs((px - sx) * lx + (py - sy) * ly) for _, _, sx, sy, lx, ly in lanes]
        nearest = min(range(len(lanes)), key=bounds.__getitem__)
        best = lanes[nearest][1].distance_with_heading(position, heading)
        distances = {}
        for k, bound in enumerate(bounds):
            if not (bound - LANE_MARGIN > best):  # NaN stays a candidate
                distances[k] = best if k == nearest else lanes[k][1].distance_with_heading(position, heading)
        if any(d != d for d in distances.values()):
            return super().get_closest_lane_index(position, heading)
        winner = min(distances, key=lambda k: (distances[k], k))  # first minimum, as argmin
        return lanes[winner][0]


class FastRoad(Road):
    """``Road`` with cached lane projections and a vectorised collision broad phase."""

    _state = None  # RoadState: the vehicles as arrays while frames run as batches
    _batchable = None  # _frame_batchable(), asked again each policy step

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._lane_cache: dict[tuple, tuple[list[float], list]] = {}
        self._cache_token: tuple[int, int] | None = None
        self._positions: np.ndarray | None = None
        self._mobil: dict | None = None  # MOBIL answers of the frame being acted (trainer/envs/fastsim/idm.py ``mobil_decisions``)
        self._frame = None  # that frame's shared arrays (trainer/envs/fastsim/frame.py ``Frame``), while it acts

    # -- neighbours ------------------------------------------------------------------

    def _lane_table(self, lane_index: tuple) -> tuple[list[float], list]:
        """On-lane entities of ``lane_index`` sorted by (s, road order), built once a frame.

        On a straight lane a numpy pass over all positions first drops the entities whose
        lateral offset is clearly beyond ``on_lane``'s width (by more than ``LANE_MARGIN``);
        the rest go through the stock ``local_coordinates`` and ``on_lane``.
        """
        token = (len(self.vehicles), len(self.objects))
        if token != self._cache_token:  # a new frame, or entities were added or removed
            self._lane_cache.clear()
            self._positions = None
            self._cache_token = token
        table = self._lane_cache.get(lane_index)
        if table is None:
            lane = self.network.get_lane(lane_index)
            entities = self.vehicles + self.objects
            candidates = range(len(entities))
            if isinstance(lane, StraightLane) and entities:
                if self._positions is None:
                    self._positions = np.array([e.position for e in entities], dtype=float)
                lateral = (self._positions - lane.start) @ lane.direction_lateral
                reach = lane.width / 2 + 1 + LANE_MARGIN  # on_lane(margin=1)
                candidates = np.flatnonzero(~(np.abs(lateral) > reach)).tolist()
            if type(lane) is AxisAlignedLane and not self.objects and entities:
                table = self._axis_lane_table(lane_index, lane, entities)
                self._lane_cache[lane_index] = table
                return table
            entries = []
            for order in candidates:
                v = entities[order]
                if isinstance(v, Landmark):
                    continue
                s_v, lat_v = lane.local_coordinates(v.position)
                if lane.on_lane(v.position, s_v, lat_v, margin=1):
                    entries.append((s_v, order, v))
            entries.sort(key=lambda e: (e[0], e[1]))
            table = ([e[0] for e in entries], [e[2] for e in entries])
            self._lane_cache[lane_index] = table
        return table

    def _axis_lane_table(self, lane_index, lane: "AxisAlignedLane", vehicles: list) -> tuple[list[float], list]:
        """``_lane_table`` for an axis-aligned lane and vehicles only, in numpy: the same
        coordinates (``kernels.axis_lane_coordinates``), ``on_lane``'s comparisons
        (margin 1) and the (s, road order) sort (``lexsort`` is stable; -0.0 ties 0.0 as in
        Python)."""
        frame = self._frame
        column = frame.column.get(lane_index) if frame is not None else None
        if column is not None and frame.lanes[column][1] is lane:
            s_sorted, rows = frame.table(column)
            return s_sorted.tolist(), [vehicles[k] for k in rows.tolist()]
        if self._positions is None:
            self._positions = np.array([v.position for v in vehicles], dtype=float)
        s, lateral = kernels.axis_lane_coordinates(self._positions[:, 0], self._positions[:, 1], lane._sx, lane._sy)
        rows = on_lane_sorted(lane_bounds([lane]), s, lateral)
        return s[rows].tolist(), [vehicles[k] for k in rows.tolist()]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        if self.neighbour_vehicles_connected_lanes or not isinstance(lane_index, tuple):
            return super().neighbour_vehicles(vehicle, lane_index)
        s_list, v_list = self._lane_table(lane_index)
        frame = self._frame
        row = frame.row_of.get(id(vehicle)) if frame is not None else None
        if row is not None and lane_index in frame.column:
            s = frame.s_rows[row][frame.column[lane_index]]  # the same expression, batched
        else:
            s = self.network.get_lane(lane_index).local_coordinates(vehicle.position)[0]
        start = bisect_left(s_list, s)  # entries before it have s_v < s
        # Front: the smallest s_v >= s, the *last* of equal ones (as the stock loop keeps).
        # The vehicle itself has s_v == s exactly, so it can only sit in the first group.
        v_front = None
        j = start
        while j < len(s_list) and v_list[j] is vehicle:
            j += 1
        if j < len(s_list):
            last = bisect_right(s_list, s_list[j]) - 1
            v_front = v_list[last] if v_list[last] is not vehicle else v_list[last - 1]
        # Rear: the largest s_v < s, the *first* of equal ones.
        v_rear = v_list[bisect_left(s_list, s_list[start - 1])] if start > 0 else None
        return v_front, v_rear

    # -- dynamics and collisions -----------------------------------------------------

    def act(self) -> None:
        """IDM/MOBIL in two passes (trainer/envs/fastsim/batch.py ``act_roads``). The decisions
        (follow_road, MOBIL) stay sequential in road order: a vehicle's abort check reads the
        target lanes chosen before it this frame. Steering and IDM acceleration read only
        positions, speeds, headings and the vehicle's own target lane, none of which any
        act() changes, so they wait for the whole frame and run as one batch."""
        self._cache_token = None  # build lane tables from the positions this frame acts on
        if self._batch_state() is None:
            super().act()
            return
        batch.act_roads([self])

    def _batch_state(self) -> RoadState | None:
        """The attached ``RoadState`` if this frame runs as batches, else None (every vehicle
        detached, the per-vehicle path). Built again when the road's vehicles change."""
        state = self._state
        if state is not None and not state.matches(self.vehicles):
            self._release_state()
            state = None
        if self._batchable is None:
            self._batchable = self._frame_batchable()
        if not self._batchable:
            self._release_state()
            return None
        if state is None:
            state = self._state = RoadState(self.vehicles, self.network.axis_lanes())
            state.attach()
        return state

    def _release_state(self) -> None:
        if self._state is not None:
            self._state.detach()
        self._state = None
        self._batchable = None

    def new_policy_step(self) -> None:
        """Ask ``_frame_batchable`` again and re-read what frames do not change (the env
        calls this before each policy step)."""
        self._batchable = None
        if self._state is not None:
            self._state.refresh_constants()

    def _begin_frame(self, frame) -> None:
        """Lane tables and neighbour queries read ``frame``'s coordinates until act() ends."""
        self._lane_cache.clear()
        self._cache_token = (len(self.vehicles), len(self.objects))
        self._positions = frame.position
        self._frame = frame

    def step(self, dt: float) -> None:
        self._cache_token = None  # positions move: every lane table is stale
        if self.objects:  # obstacles interleave with vehicle pairs: keep the stock loop
            super().step(dt)
            return
        state = self._batch_state()
        if state is not None:
            step_frame(self, dt)
            self._handle_batched_collisions(dt, state)
            return
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self._handle_vehicle_collisions(dt)

    def _frame_batchable(self) -> bool:
        """Whether this frame can run as whole-frame batches (trainer/envs/fastsim/frame.py): only
        vehicle kinds whose act/step it reproduces, axis-aligned lanes, no history, and
        kernels that pass ``kernels.batch_problem`` on this machine."""
        if self.objects or self.record_history or self.neighbour_vehicles_connected_lanes:
            return False
        if not isinstance(self.network, FastRoadNetwork) or self.network.axis_lanes() is None:
            return False
        if kernels.batch_problem() is not None:
            return False
        columns = self.network.axis_column()
        for v in self.vehicles:
            kind = type(v)
            if v.road is not self:
                return False
            if kind is FastIDMVehicle:
                if not IDM_CONSTANTS.isdisjoint(v.__dict__):
                    return False
            elif kind not in PLAIN_KINDS:
                return False
            if v.lane_index not in columns or getattr(v, "target_lane_index", v.lane_index) not in columns:
                return False
        return True

    def _handle_batched_collisions(self, dt: float, state: RoadState, pairs: np.ndarray | None = None) -> None:
        """The collisions of a batched frame: highway-env's own ``handle_collisions`` for each
        candidate pair of the state's arrays (``pairs``, or computed here), in the stock order."""
        if len(state.vehicles) < 2:
            return
        if pairs is None:
            if not self._collides_in_batch(state):
                self._handle_vehicle_collisions(dt, state.position, state.speed)
                return
            pairs = collisions.close_pairs_of([state], dt, COLLISION_MARGIN)[0]
        vehicles = state.vehicles
        for i, j in pairs.tolist():
            vehicles[i].handle_collisions(vehicles[j], dt)

    @staticmethod
    def _collides_in_batch(state: RoadState) -> bool:
        """Whether the state's broad phase may run in numpy with other roads' (``close_pairs_of``)."""
        return len(state.vehicles) >= 2 and state.stock_collisions and bool(np.isfinite(state.position).all())

    def _handle_vehicle_collisions(self, dt: float, position=None, speed=None) -> None:
        vehicles = self.vehicles
        if len(vehicles) < 2:
            return
        if position is None:
            position = np.array([v.position for v in vehicles])
            speed = np.array([v.speed for v in vehicles], dtype=float)
        if np.isfinite(position).all() and all(type(v)._is_colliding is RoadObject._is_colliding
                                               and type(v).polygon is RoadObject.polygon for v in vehicles):
            arrays = collisions.vehicle_arrays(vehicles, position, speed)
            pairs = collisions.close_pairs_of([arrays], dt, COLLISION_MARGIN)[0].tolist()
        else:
            pairs = collisions.all_candidate_pairs(vehicles, dt, position, speed, COLLISION_MARGIN)
        for i, j in pairs:  # (i, j > i) row-major: the stock order
            vehicles[i].handle_collisions(vehicles[j], dt)


class _FastSimulation:
    """What both fast envs change: the road, network, IDM vehicle and observation classes."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        if config["other_vehicles_type"] == STOCK_IDM_PATH:
            config["other_vehicles_type"] = FAST_IDM_PATH
        return config

    def _create_road(self) -> None:
        super()._create_road()
        self.road = _as_fast_road(self.road)

    def define_spaces(self) -> None:
        super().define_spaces()
        config = self.config["observation"]
        if type(self.observation_type) is KinematicObservation and FastKinematicObservation.supports(config):
            self.observation_type = FastKinematicObservation(self, **config)
            self.observation_space = self.observation_type.space()

    _presimulated = None  # (steps, action) after a batch (trainer/envs/fastsim/batch.py) ran this step's frames

    def step(self, action):
        if self._presimulated is None and isinstance(self.road, FastRoad):
            self.road.new_policy_step()
        return super().step(action)

    def _simulate(self, action=None) -> None:
        done = self._presimulated
        if done is None:
            super()._simulate(action)
            return
        self._presimulated = None
        if done[0] != self.steps or not np.array_equal(done[1], action):
            raise RuntimeError("the batch simulated frames for another step or action than this step's")


class FastHighwayEnv(_FastSimulation, HighwayEnv):
    """highway-v0 on ``FastRoad`` with ``FastKinematicObservation``."""


class FastHighwayEnvFast(_FastSimulation, HighwayEnvFast):
    """highway-fast-v0 on ``FastRoad`` with ``FastKinematicObservation``."""



def _as_fast_road(road: Road) -> FastRoad:
    """A ``FastRoad`` holding the stock road's network, entities and random generator."""
    return FastRoad(
        network=FastRoadNetwork.from_network(road.network),
        vehicles=road.vehicles,
        road_objects=road.objects,
        np_random=road.np_random,
        record_history=road.record_history,
        neighbour_vehicles_connected_lanes=road.neighbour_vehicles_connected_lanes,
    )
