"""Traffic: background IDM/MOBIL vehicles around the ego and the route's scripted scenario actors.

Background traffic lives only in a window around the ego (spawned ahead and behind, removed when it
falls out of the window), so a 2 km route costs the same per step as a 200 m one: highway-env's
collision and neighbour searches are O(N^2) in vehicles. Scripted actors implement the scenario
events of ``RouteSpec``: a cut-in into the ego's lane, a lead vehicle braking hard, a slow lead to
overtake, traffic merging from on-ramps and a stream of priority traffic on a crossing road. The
vehicle classes themselves are in clear.envs.traffic_vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.kinematics import Vehicle

from clear.envs.roads import LANE_WIDTH, RouteGeometry
from clear.envs.routes import RAMP_LENGTH, ScenarioEvent
from clear.envs.traffic_vehicles import CutInVehicle, HardBrakeVehicle, NpcVehicle


@dataclass
class TrafficConfigView:
    """The traffic settings the manager needs (a slice of HighwayBackendConfig, ``env.highway``)."""

    window_behind: float
    window_ahead: float
    density_scale: float
    max_vehicles: int


class TrafficManager:
    """Spawns and recycles traffic around the ego and places the route's scripted actors."""

    def __init__(
        self, road: Road, geometry: RouteGeometry, ego: Vehicle, rng: np.random.Generator, settings: TrafficConfigView
    ):
        self.road, self.geometry, self.ego, self.rng, self.settings = road, geometry, ego, rng, settings
        self.spec = geometry.spec
        self.x_offset = RAMP_LENGTH if self.spec.start_on_ramp else 0.0  # route progress of x = 0
        self.pending_events: list[ScenarioEvent] = list(self.spec.events)
        self.next_crossing_time = 0.0
        self.next_ramp_time: dict[int, float] = {k: 0.0 for k in self.spec.on_ramps}
        self.time = 0.0
        self.density = self.spec.traffic_density * settings.density_scale  # vehicles / km / lane

    # -- helpers ----------------------------------------------------------------------------------
    def _main_lane_at(self, x: float) -> tuple[str, str] | None:
        for _from, tos in self.road.network.graph.items():
            for _to, lanes in tos.items():
                if _from.startswith(("r", "c")) or _to == "exit":
                    continue
                lane = lanes[0]
                if lane.start[0] <= x < lane.end[0]:
                    return (_from, _to)
        return None

    def _lane_is_clear(self, position: np.ndarray, lane_index: LaneIndex, gap: float) -> bool:
        lane = self.road.network.get_lane(lane_index)
        s0, _ = lane.local_coordinates(position)
        for v in self.road.vehicles:
            s, lat = lane.local_coordinates(v.position)
            if abs(lat) < LANE_WIDTH and abs(s - s0) < gap:
                return False
        return True

    def _spawn(
        self, cls, lane_index: LaneIndex, s: float, speed: float, target_speed: float | None = None, **kwargs
    ) -> Vehicle:
        lane = self.road.network.get_lane(lane_index)
        vehicle = cls(
            self.road,
            lane.position(s, 0.0),
            self.geometry,
            heading=lane.heading_at(s),
            speed=speed,
            target_speed=target_speed if target_speed is not None else speed,
            **kwargs,
        )
        vehicle.lane_index = lane_index
        vehicle.lane = lane
        vehicle.target_lane_index = lane_index
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        return vehicle

    def _background_speed(self, lane_index: LaneIndex) -> float:
        limit = self.road.network.get_lane(lane_index).speed_limit or 25.0
        lo, hi = self.spec.traffic_speed_ratio
        return float(self.rng.uniform(lo, hi) * limit)

    # -- populate -----------------------------------------------------------------------------------
    def populate(self) -> None:
        """Initial traffic in the whole window; keeps a clear zone around the ego's start."""
        ego_x = self.ego.position[0]
        spacing = 1000.0 / max(self.density, 1e-6)
        x = ego_x - self.settings.window_behind
        while self.density > 0 and x < ego_x + self.settings.window_ahead:
            edge = self._main_lane_at(x)
            for lane_id in range(len(self.road.network.graph[edge[0]][edge[1]]) if edge else 0):
                jitter = float(self.rng.uniform(-0.3, 0.3)) * spacing
                self._spawn_background_at(x + jitter, clear_of_ego=True, lane_id=lane_id)
            x += spacing
        self.update(0.0)

    def _spawn_background_at(self, x: float, clear_of_ego: bool, lane_id: int | None = None) -> None:
        if self.density <= 0 or len(self.road.vehicles) > self.settings.max_vehicles:
            return
        edge = self._main_lane_at(x)
        if edge is None:
            return
        lanes = self.road.network.graph[edge[0]][edge[1]]
        lane_id = int(self.rng.integers(0, len(lanes))) if lane_id is None else min(lane_id, len(lanes) - 1)
        lane_index = (edge[0], edge[1], lane_id)
        lane = lanes[lane_id]
        s = x - lane.start[0] + float(self.rng.uniform(-5, 5))
        if not 0 <= s < lane.length:
            return
        position = lane.position(s, 0.0)
        if clear_of_ego and np.linalg.norm(position - self.ego.position) < 30:
            return
        speed = self._background_speed(lane_index)
        if self._lane_is_clear(position, lane_index, gap=12 + 0.8 * speed):
            self._spawn(NpcVehicle, lane_index, s, speed)

    # -- per step -------------------------------------------------------------------------------------
    def update(self, dt: float) -> None:
        """Recycle traffic out of the window, refill it, and trigger events near the ego."""
        self.time += dt
        ego_x = self.ego.position[0]
        lo, hi = ego_x - self.settings.window_behind, ego_x + self.settings.window_ahead
        kept = []
        for v in self.road.vehicles:
            if v is self.ego:
                kept.append(v)
                continue
            lane = v.lane
            s, _ = lane.local_coordinates(v.position)
            finished = (
                v.lane_index[0] in ("c0",) and s > lane.length - 1 or v.lane_index[1] == "exit" and s > lane.length - 5
            )
            # Traffic that crashed among itself is removed at once: a wreck no scenario asked for
            # would block lanes and turn every route into a blocked-lane scenario.
            if lo - 20 <= v.position[0] <= hi + 20 and not finished and not v.crashed:
                kept.append(v)
        self.road.vehicles[:] = kept
        # Refill: one spawn attempt per step at each window edge keeps the density steady.
        if dt > 0:
            edge = self._main_lane_at(ego_x)
            lanes = len(self.road.network.graph[edge[0]][edge[1]]) if edge else 1
            rate = self.density * lanes / 1000.0  # vehicles per metre of road
            ego_speed = max(self.ego.speed, 1.0)
            if self.rng.random() < min(1.0, rate * ego_speed * dt * 4):
                self._spawn_background_at(hi - float(self.rng.uniform(0, 30)), clear_of_ego=True)
            if self.rng.random() < min(1.0, rate * 5.0 * dt * 4):
                self._spawn_background_at(lo + float(self.rng.uniform(0, 20)), clear_of_ego=True)
        self._trigger_events()
        self._feed_on_ramps()
        self._feed_crossing()

    def _ego_progress(self) -> float:
        return self.ego.position[0] + self.x_offset

    def _trigger_events(self) -> None:
        progress = self._ego_progress()
        while self.pending_events and self.pending_events[0].at - progress < 120:
            event = self.pending_events.pop(0)
            self._place_event(event, progress)

    def _place_event(self, event: ScenarioEvent, progress: float) -> None:
        ego_lane = self.ego.lane_index
        x = max(event.at, progress + 40.0) - self.x_offset
        edge = self._main_lane_at(x)
        if edge is None:
            return
        lanes = self.road.network.graph[edge[0]][edge[1]]
        valid = self.geometry.valid_lanes(edge) or tuple(range(len(lanes)))
        if event.kind in ("hard_brake", "slow_lead"):
            lane_id = ego_lane[2] if ego_lane[:2] == edge and ego_lane[2] in valid else valid[0]
        else:  # cut_in: from the lane beside the ego's
            ego_id = ego_lane[2] if ego_lane[:2] == edge else valid[0]
            options = [i for i in (ego_id - 1, ego_id + 1) if 0 <= i < len(lanes)]
            if not options:
                return
            lane_id = int(self.rng.choice(options))
        lane_index = (edge[0], edge[1], lane_id)
        lane = lanes[lane_id]
        s = x - lane.start[0]
        position = lane.position(s, 0.0)
        limit = lane.speed_limit or 20.0
        # Make room: scripted actors replace background traffic right around them.
        self.road.vehicles[:] = [
            v for v in self.road.vehicles if v is self.ego or np.linalg.norm(v.position - position) > 15
        ]
        if event.kind == "slow_lead":
            speed = event.speed if event.speed > 0 else 0.3 * limit
            actor = self._spawn(NpcVehicle, lane_index, s, speed, target_speed=speed, enable_lane_change=False)
        elif event.kind == "hard_brake":
            speed = 0.8 * limit
            actor = self._spawn(HardBrakeVehicle, lane_index, s, speed, ego=self.ego)
        elif event.kind == "cut_in":
            speed = max(0.85 * max(self.ego.speed, 8.0), 6.0)  # the ego slowly catches up, then it cuts in
            actor = self._spawn(CutInVehicle, lane_index, s, speed, target_speed=speed, ego=self.ego)
        else:
            raise ValueError(f"unknown scenario event kind {event.kind!r}")
        actor.role = "scenario"

    def _feed_on_ramps(self) -> None:
        ego_x = self.ego.position[0]
        for k in self.spec.on_ramps:
            ramp = ("r" + str(k), "m" + str(k), 0)
            lane = self.road.network.get_lane(ramp)
            join_x = lane.end[0]
            if not (-100 < join_x - ego_x < 250) or self.time < self.next_ramp_time[k]:
                continue
            speed = 0.7 * (lane.speed_limit or 20.0)
            if self._lane_is_clear(lane.position(0.0, 0.0), ramp, gap=25):
                self._spawn(NpcVehicle, ramp, 0.0, speed)
            self.next_ramp_time[k] = self.time + float(self.rng.uniform(4, 8))

    def _feed_crossing(self) -> None:
        crossing = self.geometry.crossing
        if crossing is None or self.time < self.next_crossing_time:
            return
        if not -30 < crossing.x - self.ego.position[0] < 160:
            return
        lane = self.road.network.get_lane(crossing.lane_index)
        speed = float(lane.speed_limit * self.rng.uniform(0.8, 1.0))
        if self._lane_is_clear(lane.position(0.0, 0.0), crossing.lane_index, gap=15):
            self._spawn(NpcVehicle, crossing.lane_index, 0.0, speed, enable_lane_change=False).role = "scenario"
        # Gaps between priority vehicles: sometimes too short to cross, sometimes long enough.
        self.next_crossing_time = self.time + float(self.rng.uniform(2.0, 7.0))
