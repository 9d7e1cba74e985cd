"""The CARLA backend's parts that need no server: route files, frames, infractions, the connection.

Everything runs against XML written here and fake CARLA clients; no carla package, no server.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
import pickle
import socket
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from clear.config import ConfigError, StageInputError
from clear.envs import controller
from clear.envs.carla import connection, infractions, route_xml, transforms
from clear.envs.carla.connection import CarlaConnection, CarlaConnectionConfig
from clear.envs.carla.infractions import CarlaInfractions, carla_summary, new_episode_metrics
from clear.envs.carla.route_xml import (
    LB20_DEFAULT_WEATHER,
    RouteFileError,
    Weather,
    load_routes,
    route_by_id,
    weather_at,
)
from clear.envs.metrics import LB20_COEFFICIENTS, PENALTY_COEFFICIENTS, EpisodeMetrics
from clear.sim_link import SimulatorLost, server_alive

# --- route files ----------------------------------------------------------------------------------

LB20_FILE = """<?xml version="1.0" encoding="UTF-8"?>
<routes>
   <route id="3" town="Town12">
      <weathers>
         <weather route_percentage="100" cloudiness="80.0" precipitation="30.0"/>
         <weather route_percentage="0" cloudiness="5.0" sun_altitude_angle="45.0"/>
      </weathers>
      <waypoints>
         <position x="0.0" y="0.0" z="0.0"/>
         <position x="3.0" y="4.0" z="0.0"/>
         <position x="3.0" y="4.0" z="12.0"/>
      </waypoints>
      <scenarios>
         <scenario name="Accident_1" type="Accident">
            <trigger_point x="1.0" y="2.0" z="0.0" yaw="90.0"/>
            <distance value="120"/>
         </scenario>
         <scenario name="SignalizedJunctionLeftTurn_2" type="SignalizedJunctionLeftTurn">
            <trigger_point x="2.0" y="3.0" z="0.5" yaw="-90.0"/>
         </scenario>
      </scenarios>
   </route>
   <route id="7" town="Town13">
      <waypoints>
         <position x="10.0" y="0.0" z="0.0"/>
         <position x="10.0" y="-20.0" z="0.0"/>
      </waypoints>
   </route>
</routes>
"""

LB10_FILE = """<routes>
   <route id="0" town="Town02">
      <weather cloudiness="10" precipitation="0" wind_intensity="5"/>
      <waypoint pitch="0.0" roll="0.0" x="100.0" y="200.0" yaw="-90.0" z="0.5"/>
      <waypoint pitch="1.0" roll="2.0" x="100.0" y="180.0" yaw="-90.0" z="0.5"/>
      <waypoint x="85.0" y="180.0" z="0.5"/>
   </route>
</routes>
"""


def _write(tmp_path: Path, text: str, name: str = "routes.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_lb20_routes_load_with_waypoints_scenarios_and_sorted_weather(tmp_path):
    routes = load_routes(_write(tmp_path, LB20_FILE))
    assert [r.route_id for r in routes] == ["3", "7"]
    first, second = routes
    assert (first.town, first.format) == ("Town12", "2.0")
    np.testing.assert_array_equal(first.waypoints, [[0, 0, 0], [3, 4, 0], [3, 4, 12]])
    assert first.waypoints.dtype == np.float64
    assert first.keypoint_length == pytest.approx(5.0 + 12.0)  # 3-4-5 in the plane, then 12 m up
    assert first.scenario_types == ("Accident", "SignalizedJunctionLeftTurn")
    accident = first.scenarios[0]
    assert accident.name == "Accident_1"
    np.testing.assert_array_equal(accident.trigger_point, [1.0, 2.0, 0.0, 90.0])
    assert accident.parameters == (("distance", (("value", "120"),)),)
    # Sorted by route percentage, as the leaderboard sorts them; values are floats.
    assert [w.route_percentage for w in first.weathers] == [0.0, 100.0]
    assert first.weathers[0].as_dict() == {"cloudiness": 5.0, "sun_altitude_angle": 45.0}
    # No <weathers>: the leaderboard's default weather, as data.
    assert second.scenarios == () and second.weathers == (LB20_DEFAULT_WEATHER,)
    assert second.weathers[0].route_percentage == 0.0
    assert second.weathers[0].as_dict() == {"sun_altitude_angle": 70.0, "cloudiness": 50.0}
    assert second.keypoint_length == pytest.approx(20.0)


def test_weather_between_keys_is_interpolated_as_lb20_changes_it_along_the_route(tmp_path):
    weathers = load_routes(_write(tmp_path, LB20_FILE))[0].weathers  # 0 %: cloud 5, sun 45; 100 %: cloud 80, rain 30
    assert weather_at(weathers, 0.0) == {"cloudiness": 5.0, "sun_altitude_angle": 45.0}
    middle = weather_at(weathers, 40.0)
    assert middle["cloudiness"] == pytest.approx(5.0 + 0.4 * 75.0)
    assert middle["sun_altitude_angle"] == 45.0  # set by the earlier key only: held
    assert "precipitation" not in middle  # set by the later key only: from 100 % on
    assert weather_at(weathers, 100.0) == {"cloudiness": 80.0, "precipitation": 30.0}
    late = (Weather(50.0, (("fog_density", 10.0),)), Weather(80.0, (("fog_density", 40.0),)))
    assert weather_at(late, 10.0) == {"fog_density": 10.0} and weather_at(late, 95.0) == {"fog_density": 40.0}
    assert weather_at((), 50.0) == {}


def test_lb10_route_loads_x_y_z_only_and_its_single_weather(tmp_path):
    (route,) = load_routes(_write(tmp_path, LB10_FILE))
    assert (route.route_id, route.town, route.format) == ("0", "Town02", "1.0")
    # pitch / roll / yaw are optional (the leaderboard reads only x, y, z): the last waypoint has none.
    np.testing.assert_array_equal(route.waypoints, [[100, 200, 0.5], [100, 180, 0.5], [85, 180, 0.5]])
    assert route.scenarios == ()  # LB1.0 keeps its scenarios in a separate JSON file
    assert route.weathers[0].as_dict() == {"cloudiness": 10.0, "precipitation": 0.0, "wind_intensity": 5.0}
    assert route.keypoint_length == pytest.approx(35.0)


def test_route_records_are_frozen_and_their_arrays_read_only(tmp_path):
    (route, _) = load_routes(_write(tmp_path, LB20_FILE))
    with pytest.raises(dataclasses.FrozenInstanceError):
        route.town = "Town01"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        route.waypoints[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        route.scenarios[0].trigger_point[0] = 1.0


def test_route_by_id_matches_ints_and_strings(tmp_path):
    routes = load_routes(_write(tmp_path, LB20_FILE))
    assert route_by_id(routes, 7).town == "Town13"
    assert route_by_id(routes, "3").town == "Town12"
    with pytest.raises(KeyError, match="'4'.*3, 7"):
        route_by_id(routes, 4)


def _route_element(body: str, attrs: str = 'id="5" town="Town01"') -> str:
    return f"<route {attrs}>{body}</route>"


def _route(body: str, attrs: str = 'id="5" town="Town01"') -> str:
    return f"<routes>{_route_element(body, attrs)}</routes>"


TWO_POSITIONS = '<waypoints><position x="0" y="0" z="0"/><position x="1" y="0" z="0"/></waypoints>'


@pytest.mark.parametrize(
    ("text", "route_id", "fragments"),
    [
        ("<routes><route", None, ["not well-formed XML", "line 1"]),
        ("<scenarios/>", None, ["root element is <scenarios>", "<routes>"]),
        ("<routes/>", None, ["no <route> element"]),
        (_route(TWO_POSITIONS, 'town="Town01"'), None, ["<route> number 1", "'id'"]),
        (_route(TWO_POSITIONS, 'id="5"'), "5", ["'town'"]),
        (
            _route('<waypoints><position x="0" z="0"/><position x="1" y="0" z="0"/></waypoints>'),
            "5",
            ["<position>", "'y'", 'x="0" z="0"'],
        ),
        (
            _route('<waypoints><position x="zero" y="0" z="0"/><position x="1" y="0" z="0"/></waypoints>'),
            "5",
            ["<position>", "'x'='zero'", "not a number"],
        ),
        (
            _route('<waypoints><position x="nan" y="0" z="0"/><position x="1" y="0" z="0"/></waypoints>'),
            "5",
            ["'x'='nan'", "not finite"],
        ),
        (_route('<waypoints><position x="0" y="0" z="0"/></waypoints>'), "5", ["<waypoints>", "at least 2", "found 1"]),
        (_route("<waypoints/>"), "5", ["<waypoints>", "found 0"]),
        (_route(""), "5", ["neither <waypoints>"]),
        (
            _route(TWO_POSITIONS + '<waypoint x="0" y="0" z="0" pitch="0" roll="0" yaw="0"/>'),
            "5",
            ["mixes <waypoints>"],
        ),
        (
            _route('<waypoint x="0" y="0" z="0" pitch="0" roll="0"/><waypoint x="1" z="0"/>'),
            "5",
            ["<waypoint>", "'y'"],
        ),
        (
            _route(TWO_POSITIONS + '<scenarios><scenario name="Accident_1"/></scenarios>'),
            "5",
            ["<scenario> number 1 ('Accident_1')", "'type'"],
        ),
        (
            _route(TWO_POSITIONS + '<scenarios><scenario type="Accident"/></scenarios>'),
            "5",
            ["<scenario> number 1", "'name'"],
        ),
        (
            _route(
                TWO_POSITIONS
                + '<scenarios><scenario name="A_1" type="Accident"><trigger_point x="0" y="0" z="0"/></scenario>'
                "</scenarios>"
            ),
            "5",
            ["<trigger_point>", "'yaw'"],
        ),
        (
            _route(TWO_POSITIONS + '<scenarios><scenario name="A_1" type="Accident"/></scenarios>'),
            "5",
            ["<scenario> number 1 ('A_1')", "0 <trigger_point> elements, expected 1"],
        ),
        (
            _route(
                TWO_POSITIONS + '<scenarios><scenario name="A_1" type="Accident">'
                '<trigger_point x="0" y="0" z="0" yaw="0"/><trigger_point x="1" y="0" z="0" yaw="0"/>'
                "</scenario></scenarios>"
            ),
            "5",
            ["2 <trigger_point> elements"],
        ),
        (
            _route(TWO_POSITIONS + '<weathers><weather cloudiness="5"/></weathers>'),
            "5",
            ["<weather>", "'route_percentage'"],
        ),
        (
            _route(TWO_POSITIONS + '<weathers><weather route_percentage="120"/></weathers>'),
            "5",
            ["'route_percentage'=120.0", "outside [0, 100]"],
        ),
        (
            _route(TWO_POSITIONS + '<weathers><weather route_percentage="0" cloudiness="lots"/></weathers>'),
            "5",
            ["'cloudiness'='lots'"],
        ),
        (
            _route(
                '<weather cloudiness="1"/><weather cloudiness="2"/>'
                '<waypoint x="0" y="0" z="0" pitch="0" roll="0" yaw="0"/>'
                '<waypoint x="1" y="0" z="0" pitch="0" roll="0" yaw="0"/>'
            ),
            "5",
            ["2 <weather> elements"],
        ),
        (
            f"<routes>{_route_element(TWO_POSITIONS)}{_route_element(TWO_POSITIONS)}</routes>",
            "5",
            ["duplicate route id"],
        ),
    ],
)
def test_bad_route_files_name_the_file_route_and_element(tmp_path, text, route_id, fragments):
    path = _write(tmp_path, text, name="bad_routes.xml")
    with pytest.raises(RouteFileError) as caught:
        load_routes(path)
    message = str(caught.value)
    assert message.startswith(str(path))
    assert isinstance(caught.value, StageInputError) and isinstance(caught.value, ValueError)
    assert caught.value.route_id == route_id
    if route_id is not None:
        assert f"route '{route_id}'" in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_missing_route_file_is_an_input_error(tmp_path):
    with pytest.raises(RouteFileError, match="route file not found"):
        load_routes(tmp_path / "nope.xml")


# --- frames ---------------------------------------------------------------------------------------


def test_ego_at_yaw_90_sees_a_point_ahead_and_one_on_its_left():
    ego, yaw = np.array([10.0, 20.0]), 90.0  # facing CARLA +y
    ahead = transforms.world_to_ego(np.array([10.0, 30.0]), ego, yaw)
    np.testing.assert_allclose(ahead, [10.0, 0.0], atol=1e-12)
    # Facing +y in a left-handed world, the ego's right is -x, so +x is on its left (ego y > 0).
    left = transforms.world_to_ego(np.array([11.0, 20.0]), ego, yaw)
    np.testing.assert_allclose(left, [0.0, 1.0], atol=1e-12)


def test_carla_plus_y_is_the_ego_right_so_ego_y_is_negative():
    right = transforms.world_to_ego(np.array([[0.0, 5.0]]), np.zeros(2), 0.0)
    np.testing.assert_allclose(right, [[0.0, -5.0]], atol=1e-12)
    behind_right = transforms.world_to_ego(np.array([[-3.0, 4.0]]), np.zeros(2), 0.0)
    np.testing.assert_allclose(behind_right, [[-3.0, -4.0]], atol=1e-12)


@pytest.mark.parametrize("yaw", [-170.0, -45.0, 0.0, 33.0, 90.0, 179.0])
def test_the_ego_frame_is_mirrored_against_carlas_world(yaw):
    origin = np.array([3.0, -2.0])
    ex = transforms.ego_to_world(np.array([1.0, 0.0]), origin, yaw) - origin
    ey = transforms.ego_to_world(np.array([0.0, 1.0]), origin, yaw) - origin
    np.testing.assert_allclose(ex, [math.cos(math.radians(yaw)), math.sin(math.radians(yaw))], atol=1e-12)
    # x cross y in CARLA's coordinates: -1, because CARLA's y is to the right and the ego's is to the left.
    assert ex[0] * ey[1] - ex[1] * ey[0] == pytest.approx(-1.0)


def test_round_trip_and_agreement_with_the_controller_frames():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=50.0, size=(5, 7, 3))
    ego, yaw = np.array([12.0, -7.0, 1.5]), 57.0
    local = transforms.world_to_ego(points, ego, yaw)
    assert local.shape == points.shape
    np.testing.assert_allclose(transforms.ego_to_world(local, ego, yaw), points, atol=1e-9)
    np.testing.assert_allclose(local[..., 2], points[..., 2] - 1.5)  # z stays up
    # The same convention the planner and controller use (highway-env and CARLA share handedness).
    np.testing.assert_allclose(
        local[..., :2], controller.world_to_ego(points[..., :2], ego[:2], math.radians(yaw)), atol=1e-12
    )


def test_frame_shapes_are_checked():
    with pytest.raises(ValueError, match="2 or 3 coordinates"):
        transforms.world_to_ego(np.zeros((3, 4)), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="3-D ego location"):
        transforms.world_to_ego(np.zeros((3, 3)), np.zeros(2), 0.0)


def test_yaws_become_left_positive_wrapped_headings():
    headings = transforms.yaw_to_ego(np.array([0.0, 90.0, -90.0, 190.0, 180.0]), 0.0)
    np.testing.assert_allclose(headings, [0.0, -math.pi / 2, math.pi / 2, math.radians(170.0), math.pi])
    assert float(transforms.yaw_to_ego(45.0, 45.0 + 360.0)) == pytest.approx(0.0, abs=1e-12)


def test_carla_steer_is_right_positive_and_scaled_by_the_vehicle():
    assert transforms.steer_angle_to_carla(math.radians(35.0), 70.0) == pytest.approx(-0.5)  # left -> negative
    assert transforms.steer_angle_to_carla(-math.radians(14.0), 70.0) == pytest.approx(0.2)
    assert transforms.steer_angle_to_carla(math.radians(90.0), 70.0) == -1.0
    with pytest.raises(ValueError, match="max_steer_deg"):
        transforms.steer_angle_to_carla(0.1, 0.0)


def test_eta_splits_into_throttle_or_brake():
    assert transforms.eta_to_pedals(0.4) == (0.4, 0.0)
    assert transforms.eta_to_pedals(-0.25) == (0.0, 0.25)
    assert transforms.eta_to_pedals(-3.0) == (0.0, 1.0)


# --- infractions ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("type_id", "expected"),
    [
        ("vehicle.tesla.model3", "collision_vehicle"),
        ("vehicle.bh.crossbike", "collision_vehicle"),
        ("walker.pedestrian.0012", "collision_pedestrian"),
        ("static.prop.streetbarrier", "collision_layout"),
        ("static.building", "collision_layout"),
        ("traffic.traffic_light", "collision_layout"),
        ("static.sidewalk", None),  # LB2.0 does not penalise curbs and sidewalks
        ("", None),
        ("sensor.other.collision", None),
        ("spectator", None),
    ],
)
def test_collisions_are_classified_by_type_id_as_lb20(type_id, expected):
    assert infractions.collision_infraction(type_id) == expected


def test_coefficients_come_from_metrics_and_lb20_adds_the_carla_only_ones():
    for name, value in PENALTY_COEFFICIENTS.items():
        assert infractions.CARLA_PENALTY_COEFFICIENTS[name] == value
    assert {k: infractions.CARLA_LB20_COEFFICIENTS[k] for k in LB20_COEFFICIENTS} == LB20_COEFFICIENTS
    assert "speeding" not in infractions.CARLA_LB20_COEFFICIENTS  # not an LB2.0 infraction
    # metrics' speeding borrows LB2.0's stop-sign coefficient: the two must not drift apart.
    assert infractions.LB20_EXTRA_COEFFICIENTS["stop_sign"] == PENALTY_COEFFICIENTS["speeding"]


def _recorder(protocol: str = "leaderboard") -> CarlaInfractions:
    return CarlaInfractions(new_episode_metrics(route_length=100.0, dt=0.2, protocol=protocol))


def test_collision_events_are_deduplicated_as_lb20():
    rec = _recorder()
    at = np.array([0.0, 0.0, 0.0])
    assert rec.collision(11, "vehicle.audi.a2", 0.0, at, ego_speed=5.0) == "collision_vehicle"
    rec.tick(1.0, at + [6.0, 0, 0])  # 6 m on: the place is forgotten, the actor is not (< 5 s)
    assert rec.collision(11, "vehicle.audi.a2", 1.0, at + [6.0, 0, 0], ego_speed=5.0) is None
    assert rec.collision(12, "walker.pedestrian.0001", 1.0, at + [6.0, 0, 0], 5.0) == "collision_pedestrian"
    assert rec.collision(13, "vehicle.audi.a2", 1.1, at + [7.0, 0, 0], 5.0) is None  # pile-up: within 5 m
    rec.tick(8.0, at + [20.0, 0, 0])  # 7 s after the walker, far away: all forgotten
    assert rec.collision(11, "vehicle.audi.a2", 8.0, at + [20.0, 0, 0], 5.0) == "collision_vehicle"
    rec.tick(9.0, at + [40.0, 0, 0])
    assert rec.collision(14, "vehicle.audi.a2", 9.0, at + [40.0, 0, 0], ego_speed=0.05) is None  # ego standing
    counts = rec.metrics.infractions
    assert (counts["collision_vehicle"], counts["collision_pedestrian"], counts["collision_layout"]) == (2, 1, 0)


def test_static_hits_count_per_place_and_keep_the_last_actor():
    rec = _recorder()
    at = np.zeros(3)
    assert rec.collision(21, "vehicle.audi.a2", 0.0, at, 5.0) == "collision_vehicle"
    rec.tick(1.0, at + [10.0, 0, 0])
    assert rec.collision(0, "static.pole", 1.0, at + [10.0, 0, 0], 5.0) == "collision_layout"
    rec.tick(2.0, at + [20.0, 0, 0])
    assert rec.collision(0, "static.pole", 2.0, at + [20.0, 0, 0], 5.0) == "collision_layout"  # id 0: no memory
    # LB2.0 keeps the last actor id across a hit on map geometry: the same vehicle is still a repeat.
    assert rec.collision(21, "vehicle.audi.a2", 2.0, at + [20.0, 0, 0] + [0, 6.0, 0], 5.0) is None
    assert rec.metrics.infractions["collision_layout"] == 2


def test_unknown_type_ids_are_counted_contacts_without_a_penalty():
    rec = _recorder()
    at = np.zeros(3)
    assert rec.collision(31, "static.sidewalk", 0.0, at, 5.0) is None
    assert rec.collision(32, "something.new", 0.5, at + [10.0, 0, 0], 5.0) is None
    # ... but, as in LB2.0, the contact blocks a second count at the same place.
    assert rec.collision(33, "vehicle.audi.a2", 0.6, at + [11.0, 0, 0], 5.0) is None
    assert all(rec.metrics.infractions[name] == 0 for name in infractions.COLLISIONS)


def test_criterion_events_are_counted_and_unknown_ones_refused():
    rec = _recorder()
    for name in ("red_light", "stop_sign", "red_light", "scenario_timeout", "yield_emergency_vehicle", "blocked"):
        rec.event(name)
    counts = rec.metrics.infractions
    assert (counts["red_light"], counts["stop_sign"], counts["blocked"]) == (2, 1, 1)
    with pytest.raises(ValueError, match="unknown CARLA criterion event 'lane_invasion'"):
        rec.event("lane_invasion")
    with pytest.raises(ValueError, match="unknown CARLA criterion event"):
        rec.event("collision_vehicle")  # collisions go through collision(), which de-duplicates


@pytest.mark.parametrize(
    ("name", "protocol", "ends"),
    [
        ("route_deviation", "leaderboard", True),
        ("blocked", "leaderboard", True),
        ("timeout", "train", True),
        ("collision_vehicle", "leaderboard", False),
        ("collision_pedestrian", "train", True),
        ("collision_layout", "train", True),
        ("red_light", "train", True),  # CaRL's hard penalty on red lights and stop signs ends the episode
        ("stop_sign", "train", True),
        ("red_light", "leaderboard", False),
        ("stop_sign", "leaderboard", False),
        ("scenario_timeout", "train", False),
    ],
)
def test_which_infractions_end_the_episode(name, protocol, ends):
    assert infractions.ends_episode(name, protocol) is ends


def test_lane_flags_follow_lb20_off_road_rule_and_carl_in_training():
    assert infractions.lane_flags(True, True, "leaderboard") == (True, False)
    assert infractions.lane_flags(False, True, "leaderboard") == (False, False)
    assert infractions.lane_flags(True, False, "leaderboard") == (False, False)  # counts outside route lanes
    assert infractions.lane_flags(True, False, "train") == (False, True)  # CaRL: off-road ends it
    with pytest.raises(ValueError, match="protocol 'eval'"):
        infractions.lane_flags(True, True, "eval")


def test_crossed_road_edge_reads_lane_marking_type_names():
    marking = types.SimpleNamespace
    solid = marking(type=marking(name="Solid"))
    curb = marking(type=marking(name="Curb"))
    assert infractions.crossed_road_edge([solid, curb])
    assert not infractions.crossed_road_edge([solid, marking(type=marking(name="Broken"))])
    assert infractions.crossed_road_edge(["Grass"])  # a bare enum name works too
    assert not infractions.crossed_road_edge([])


def test_carla_summary_needs_the_carla_counters():
    with pytest.raises(ValueError, match="new_episode_metrics"):
        carla_summary(EpisodeMetrics(route_length=100.0, dt=0.2, protocol="leaderboard"), "route_completed")


def test_a_synthetic_carla_episode_scores_the_hand_computed_lb20_value():
    rec = _recorder()
    metrics = rec.metrics
    dt, speed = 0.2, 10.0
    # 50 steps of 2 m over the 100 m route. Background traffic is at 10 m/s except in the third
    # quarter (50..75 m), where it drives 20 m/s: that segment's min-speed pct is 50 -> 0.7 + 0.3 * 0.5.
    # Steps 10..14 (10 m) are on a lane that is not a route lane: outside-route factor 1 - 10/100.
    # Steps 20..25 run 10 m/s under an 8 m/s limit for 1.2 s: one speeding infraction (our DS only).
    contacts = {5: (5, "vehicle.lincoln.mkz"), 15: (6, "walker.pedestrian.0001"), 25: (0, "static.fence")}
    events = {30: "red_light", 35: "stop_sign"}
    for step in range(50):
        time_s = dt * step
        metrics.progress = 2.0 * (step + 1)
        location = np.array([metrics.progress, 0.0, 0.0])
        rec.tick(time_s, location)
        if step in contacts:
            other_id, type_id = contacts[step]
            assert rec.collision(other_id, type_id, time_s, location, speed) is not None
        if step in events:
            rec.event(events[step])
        background = 20.0 if 50.0 <= metrics.progress < 75.0 else 10.0
        limit = 8.0 if 20 <= step <= 25 else 30.0
        on_route, off_road = infractions.lane_flags(not 10 <= step <= 14, True, "leaderboard")
        metrics.record_step(speed, 0.0, 2.0, on_route, limit, None, background, off_road=off_road)

    summary = carla_summary(metrics, "route_completed")
    # LB2.0 by hand: RC 100 x vehicle 0.6 x pedestrian 0.5 x red light 0.7 x stop 0.8 x static 0.65
    # x min speed 0.85 x outside route lanes 0.9.
    lb20 = 100.0 * 0.6 * 0.5 * 0.7 * 0.8 * 0.65 * 0.85 * 0.9
    assert lb20 == pytest.approx(8.3538)
    assert summary["route_completion"] == pytest.approx(100.0)
    assert summary["min_speed_segments"] == [100.0, 100.0, 50.0, 100.0]
    assert summary["outside_route_factor"] == pytest.approx(0.9)
    assert summary["driving_score"] == pytest.approx(lb20)  # the headline DS is LB2.0's
    assert summary["driving_score_extended"] == pytest.approx(lb20 * 0.8)  # plus our speeding penalty
    expected_counts = {"collision_vehicle": 1, "collision_pedestrian": 1, "collision_layout": 1, "speeding": 1}
    expected_counts |= {"red_light": 1, "stop_sign": 1, "min_speed": 1, "timeout": 0, "scenario_timeout": 0}
    assert {k: summary["infractions"][k] for k in expected_counts} == expected_counts
    assert summary["success"] is False and summary["termination"] == "route_completed"
    # metrics' own summary knows no pedestrian / red light / stop coefficient: why carla_summary exists.
    assert metrics.summary("route_completed")["driving_score"] == pytest.approx(100 * 0.6 * 0.65 * 0.85 * 0.9)


def test_a_clean_carla_route_succeeds_with_full_score():
    metrics = new_episode_metrics(route_length=20.0, dt=0.2, protocol="leaderboard")
    for step in range(10):
        metrics.progress = 2.0 * (step + 1)
        metrics.record_step(10.0, 0.0, 2.0, True, 30.0, None, None)
    summary = carla_summary(metrics, "route_completed")
    assert summary["driving_score"] == pytest.approx(100.0)
    assert summary["driving_score_extended"] == pytest.approx(100.0)
    assert summary["success"] is True


# --- connection -----------------------------------------------------------------------------------

TIMEOUT = "time-out of 10000ms while waiting for the simulator, make sure the simulator is ready and connected to"


@dataclasses.dataclass
class FakeSettings:
    synchronous_mode: bool = False
    fixed_delta_seconds: float | None = None
    no_rendering_mode: bool = False


class FakeServer:
    """A CARLA server that times out ``timeouts`` times before answering (a fresh client each time)."""

    def __init__(self, timeouts: int = 0, error: str = TIMEOUT):
        self.timeouts = timeouts
        self.error = error
        self.settings = FakeSettings()
        self.applied: list[FakeSettings] = []
        self.frame = 100
        self.tick_timeouts = 0
        self.clients: list[tuple[str, int, float]] = []
        self.loads: list[tuple[str, bool]] = []
        self.apply_error: Exception | None = None  # (town, reset_settings) of every load_world
        self.load_resets_settings = False  # emulate a server whose map load drops the settings anyway

    def factory(self, host: str, port: int, timeout_s: float) -> FakeClient:
        self.clients.append((host, port, timeout_s))
        return FakeClient(self)


class FakeClient:
    def __init__(self, server: FakeServer):
        self.server = server

    def get_world(self) -> FakeWorld:
        if self.server.timeouts > 0:
            self.server.timeouts -= 1
            raise RuntimeError(self.server.error)
        return FakeWorld(self.server)

    def load_world(self, town: str, reset_settings: bool = True) -> FakeWorld:
        assert reset_settings is False, "reset_settings=True would switch synchronous mode off"
        if self.server.timeouts > 0:
            self.server.timeouts -= 1
            raise RuntimeError(self.server.error)
        self.server.loads.append((town, reset_settings))
        if self.server.load_resets_settings:
            self.server.settings = FakeSettings()
        return FakeWorld(self.server)


class FakeWorld:
    def __init__(self, server: FakeServer):
        self.server = server

    def get_settings(self) -> FakeSettings:
        return dataclasses.replace(self.server.settings)  # CARLA hands out copies

    def apply_settings(self, settings: FakeSettings) -> int:
        if self.server.apply_error is not None:
            raise self.server.apply_error
        if self.server.timeouts > 0:
            self.server.timeouts -= 1
            raise RuntimeError(self.server.error)
        self.server.settings = dataclasses.replace(settings)
        self.server.applied.append(dataclasses.replace(settings))
        return self.server.frame

    def tick(self, seconds: float = 10.0) -> int:
        if self.server.tick_timeouts > 0:
            self.server.tick_timeouts -= 1
            raise RuntimeError(self.server.error)
        self.server.frame += 1
        return self.server.frame


def _connection(server: FakeServer, **overrides) -> tuple[CarlaConnection, list[float]]:
    sleeps: list[float] = []
    config = CarlaConnectionConfig(host="sim-3", port=2004, **overrides)
    return CarlaConnection(config, client_factory=server.factory, sleep=sleeps.append), sleeps


def test_connect_retries_timeouts_with_backoff_then_goes_synchronous(caplog):
    server = FakeServer(timeouts=3)
    conn, sleeps = _connection(server, retries=5, timeout_s=7.0)
    with caplog.at_level(logging.WARNING, logger=connection.__name__):
        world = conn.connect()
    assert isinstance(world, FakeWorld) and conn.connected
    assert sleeps == [1.0, 2.0, 4.0]
    assert server.clients == [("sim-3", 2004, 7.0)] * 4  # a fresh client per attempt
    retries = [r.getMessage() for r in caplog.records if "timed out" in r.getMessage()]
    assert len(retries) == 3 and "sim-3:2004: connect timed out" in retries[0] and "retry 3/5 in 4.0 s" in retries[2]
    assert server.settings == FakeSettings(synchronous_mode=True, fixed_delta_seconds=0.05)
    assert conn.connect() is world and len(server.clients) == 4  # already connected: no new client


def test_backoff_is_capped():
    server = FakeServer(timeouts=4)
    conn, sleeps = _connection(server, backoff_s=1.0, backoff_factor=3.0, backoff_max_s=5.0)
    conn.connect()
    assert sleeps == [1.0, 3.0, 5.0, 5.0]
    assert conn.config.backoff(5000) == 5.0  # no float overflow for a long retry budget
    assert connection.backoff_delay(3, 1.0, 100.0, factor=3.0) == 9.0
    assert connection.backoff_delay(1, 1.0, 100.0, factor=1.0) == connection.backoff_delay(9, 1.0, 100.0, 1.0) == 1.0
    with pytest.raises(ValueError, match="counts from 1"):
        connection.backoff_delay(0, 1.0, 5.0)


def test_connect_gives_up_after_n_retries_with_simulator_lost():
    server = FakeServer(timeouts=100)
    conn, sleeps = _connection(server, retries=2)
    with pytest.raises(SimulatorLost, match="sim-3:2004 lost after 3 attempt") as caught:
        conn.connect()
    assert sleeps == [1.0, 2.0] and len(server.clients) == 3 and not conn.connected
    assert isinstance(caught.value.__cause__, RuntimeError)
    # It crosses Ray intact (the pool would see its attributes).
    copy = pickle.loads(pickle.dumps(caught.value))
    assert (type(copy), copy.address, copy.attempts, str(copy)) == (
        SimulatorLost,
        "sim-3:2004",
        3,
        str(caught.value),
    )


def test_errors_other_than_timeouts_are_not_retried():
    server = FakeServer(timeouts=1, error="map 'Town99' not found")
    conn, sleeps = _connection(server)
    with pytest.raises(RuntimeError, match="Town99"):
        conn.connect()
    assert sleeps == [] and len(server.clients) == 1


def test_close_restores_the_previous_settings_once():
    server = FakeServer()
    server.settings = FakeSettings(synchronous_mode=False, fixed_delta_seconds=None, no_rendering_mode=True)
    conn, _ = _connection(server, fixed_delta_seconds=0.1)
    with conn:
        assert server.settings == FakeSettings(True, 0.1, True)  # only the two keys change
    assert server.settings == FakeSettings(False, None, True) and not conn.connected
    conn.close()  # idempotent: nothing more is applied
    assert len(server.applied) == 2
    with pytest.raises(RuntimeError, match="call connect"):
        conn.tick()


def test_a_reconnect_keeps_the_settings_from_before_the_first_connect():
    server = FakeServer()
    conn, sleeps = _connection(server)
    conn.connect()
    server.timeouts = 1  # the next call on the world times out once
    frame = conn.call(lambda world: world.apply_settings(world.get_settings()), what="reload")
    assert frame == server.frame and sleeps == [1.0] and len(server.clients) == 2
    conn.close()
    assert server.settings == FakeSettings(False, None)  # not the synchronous settings found on reconnect


def test_tick_advances_and_a_tick_timeout_loses_the_episode_at_once():
    server = FakeServer()
    conn, sleeps = _connection(server)
    conn.connect()
    assert [conn.tick(), conn.tick()] == [101, 102]
    server.tick_timeouts = 1
    with pytest.raises(SimulatorLost, match="world.tick\\(\\) timed out"):
        conn.tick()
    assert not conn.connected and sleeps == []  # never retried: the episode's world state is unknown
    conn.connect()  # the next episode connects again
    assert conn.tick() == 103 and len(server.clients) == 2
    conn.close()
    assert server.settings == FakeSettings(False, None)


def test_load_world_keeps_the_settings_and_replaces_the_world():
    server = FakeServer()
    conn, sleeps = _connection(server)
    old = conn.connect()
    applied = len(server.applied)
    world = conn.load_world("Town05")
    assert isinstance(world, FakeWorld) and world is not old and conn.world is world
    assert server.loads == [("Town05", False)]
    assert server.settings == FakeSettings(True, 0.05) and len(server.applied) == applied  # nothing to re-apply
    # A load that times out once is retried through a fresh client, with back-off.
    server.timeouts = 1
    conn.load_world("Town06")
    assert server.loads[-1] == ("Town06", False) and sleeps == [1.0] and len(server.clients) == 2
    # A world that comes back without synchronous mode gets it again.
    server.load_resets_settings = True
    conn.load_world("Town07")
    assert server.settings == FakeSettings(True, 0.05)
    conn.close()
    assert server.settings == FakeSettings(False, None)


def test_close_drops_the_connection_even_when_restoring_fails():
    server = FakeServer()
    conn, _ = _connection(server)
    conn.connect()
    server.apply_error = ValueError("bad settings")
    with pytest.raises(ValueError, match="bad settings"):
        conn.close()
    assert not conn.connected
    server.apply_error = None
    conn.close()  # nothing left to restore
    assert server.settings == FakeSettings(True, 0.05)


def test_call_returns_the_operation_result_and_gives_up_like_connect():
    server = FakeServer()
    conn, sleeps = _connection(server, retries=1)
    assert conn.call(lambda world: world.get_settings().synchronous_mode) is True
    server.timeouts = 10
    with pytest.raises(SimulatorLost, match="lost after 2 attempt.*map load timed out"):
        conn.call(lambda world: world.apply_settings(FakeSettings()), what="map load")
    assert sleeps == [1.0]


@pytest.mark.parametrize(
    ("error", "expected"),
    [
        (RuntimeError(TIMEOUT), True),
        (TimeoutError("timed out"), True),
        (ConnectionRefusedError(111, "refused"), True),
        (RuntimeError("trying to create rpc server for traffic manager"), False),
        (ValueError("time-out"), False),
        (SimulatorLost("sim-3:2004", 1, f"world.tick() timed out: {TIMEOUT}"), False),  # never retried
    ],
)
def test_is_timeout(error, expected):
    assert connection.is_timeout(error) is expected


def test_ticks_per_step_and_config_validation():
    assert CarlaConnectionConfig().ticks_per_step(5) == 4  # 20 Hz physics, 5 Hz policy
    assert CarlaConnectionConfig(fixed_delta_seconds=0.1).ticks_per_step(10) == 1
    with pytest.raises(ConfigError, match="config key 'fixed_delta_seconds'.*whole ticks"):
        CarlaConnectionConfig(fixed_delta_seconds=0.03).ticks_per_step(5)
    for overrides, key in [
        ({"fixed_delta_seconds": 0.2}, "fixed_delta_seconds"),
        ({"fixed_delta_seconds": 0.0}, "fixed_delta_seconds"),
        ({"port": 0}, "port"),
        ({"retries": -1}, "retries"),
        ({"timeout_s": 0.0}, "timeout_s"),
        ({"backoff_factor": 0.5}, "backoff_factor"),
        ({"traffic_manager_port": 70000}, "traffic_manager_port"),
        ({"traffic_manager_port": 2001}, "traffic_manager_port"),  # the server's streaming port
    ]:
        with pytest.raises(ConfigError, match=f"config key '{key}'"):
            CarlaConnection(CarlaConnectionConfig(**overrides), client_factory=FakeServer().factory)


def test_the_real_client_factory_imports_carla_lazily(monkeypatch):
    assert "carla" not in connection.__dict__  # the module itself never imported it
    made = []

    class Client:
        def __init__(self, host, port):
            made.append((host, port))

        def set_timeout(self, seconds):
            made.append(seconds)

    monkeypatch.setitem(sys.modules, "carla", types.SimpleNamespace(Client=Client))
    client = connection.carla_client("10.0.0.2", 2000, 12.5)
    assert isinstance(client, Client) and made == [("10.0.0.2", 2000), 12.5]


def test_server_alive_true_for_a_listener_false_for_a_refused_port():
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        assert server_alive("127.0.0.1", listener.getsockname()[1], timeout_s=1.0)
    with socket.socket() as bound:  # bound but not listening: the kernel refuses the connection
        bound.bind(("127.0.0.1", 0))
        started = time.monotonic()
        assert not server_alive("127.0.0.1", bound.getsockname()[1], timeout_s=5.0)
        assert time.monotonic() - started < 2.5  # refused at once, not after the timeout


def test_server_alive_false_within_the_timeout_when_no_handshake_comes():
    # A listener that never accepts, with its accept queue full: new handshakes get no answer.
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(0)
        port = listener.getsockname()[1]
        queued: list[socket.socket] = []
        try:
            for _ in range(16):
                probe = socket.socket()
                probe.settimeout(0.2)
                try:
                    probe.connect(("127.0.0.1", port))
                except OSError:
                    probe.close()
                    break
                queued.append(probe)
            else:
                pytest.skip("this kernel never filled the accept queue")
            started = time.monotonic()
            assert not server_alive("127.0.0.1", port, timeout_s=0.3)
            assert 0.25 < time.monotonic() - started < 10  # waited for the timeout, not forever
        finally:
            for probe in queued:
                probe.close()


def test_the_package_loads_without_carla(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)  # any "import carla" now raises ImportError
    for module in (route_xml, transforms, infractions, connection):
        name = "_no_carla_" + module.__name__.rsplit(".", 1)[1]
        spec = importlib.util.spec_from_file_location(name, module.__file__)
        assert spec is not None and spec.loader is not None
        fresh = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, fresh)
        spec.loader.exec_module(fresh)  # would raise here if the module imported carla at load time
    with pytest.raises(ImportError):
        connection.carla_client("127.0.0.1", 2000, 1.0)  # only building a real client needs it
