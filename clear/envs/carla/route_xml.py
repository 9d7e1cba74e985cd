"""CARLA Leaderboard route files (1.0 and 2.0 formats) as frozen route records.

Why: the CARLA backend drives the leaderboard's own routes (LB2.0 ``routes_*.xml``, Bench2Drive's
``bench2drive220.xml``, LB1.0 ``routes_devtest.xml`` / longest6), so the files must load exactly as the
leaderboard reads them (``leaderboard/utils/route_parser.py``), and a broken file must fail at load time
with a message that says where, not deep inside an episode.

Formats (per ``<route id=".." town="..">`` of a ``<routes>`` root):

* 2.0: ``<waypoints><position x y z/>...</waypoints>``, optional ``<weathers><weather
  route_percentage=".." cloudiness=".." .../></weathers>`` and ``<scenarios><scenario name type>
  <trigger_point x y z yaw/>...</scenario></scenarios>``, exactly one ``<trigger_point>`` per scenario
  (the leaderboard reads one). A route without ``<weathers>`` gets the leaderboard's default weather as
  data, ``LB20_DEFAULT_WEATHER`` (sun_altitude_angle 70, cloudiness 50, from route percentage 0).
* 1.0: ``<waypoint x y z .../>`` children directly under ``<route>`` (only x, y, z are read, as the
  leaderboard reads them; pitch / roll / yaw may be there or not) and at most one ``<weather .../>``; a
  1.0 route without one has no weather here (the caller keeps or sets the server's). Its scenarios live
  in a separate JSON file, so a 1.0 route has none here.

Waypoints are the leaderboard's *keypoints* in CARLA world coordinates (metres, left-handed, see
``transforms``): the leaderboard densifies them along the lanes with the map's route planner, which
needs a live server. ``keypoint_length`` is therefore the straight-line length through the keypoints,
a lower bound of the leaderboard's route length, not that length.

Errors are ``RouteFileError`` (a ``StageInputError``: a bad input file, so a stage prints one line),
naming the file, the route id and the element / attribute at fault. ``xml.etree.ElementTree`` parses
(defusedxml is not installed): it never fetches external entities, and Python's expat limits entity
expansion; route files are trusted config, not user uploads.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clear.config import StageInputError


class RouteFileError(StageInputError):
    """A route file is missing, not XML, or has a route that does not follow either leaderboard format."""

    def __init__(self, path: str | Path, message: str, route_id: str | None = None):
        where = f"{path}" if route_id is None else f"{path}: route {route_id!r}"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.route_id = route_id


@dataclass(frozen=True)
class Weather:
    """One weather key of a route: CARLA ``WeatherParameters`` fields from ``route_percentage`` on."""

    route_percentage: float  # where along the route (percent) this weather applies; 0 for LB1.0
    parameters: tuple[tuple[str, float], ...]  # (WeatherParameters attribute, value), file order

    def as_dict(self) -> dict[str, float]:
        return dict(self.parameters)


def weather_at(weathers: tuple[Weather, ...], route_percentage: float) -> dict[str, float]:
    """The weather at ``route_percentage`` of a route, as LB2.0's ``RouteWeatherBehavior`` changes it:
    linear per attribute between the keys around it, the first key's before it, the last key's after.

    An attribute only one of the two keys sets is not interpolated (the other value would be CARLA's
    default, which only the server knows): one set by the earlier key holds until the later key, one set
    by the later key applies from it on (each key's weather applies from its ``route_percentage``).
    """
    if not weathers:
        return {}
    before = [w for w in weathers if w.route_percentage <= route_percentage]
    after = [w for w in weathers if w.route_percentage > route_percentage]
    if not before or not after:
        return (before[-1] if before else after[0]).as_dict()
    low, high = before[-1], after[0]
    share = (route_percentage - low.route_percentage) / (high.route_percentage - low.route_percentage)
    a, b = low.as_dict(), high.as_dict()
    return {name: a[name] + share * (b[name] - a[name]) if name in b else a[name] for name in a}


# The weather of an LB2.0 route without <weathers> (leaderboard 2.0 ``route_parser.parse_weather``).
LB20_DEFAULT_WEATHER = Weather(0.0, (("sun_altitude_angle", 70.0), ("cloudiness", 50.0)))


@dataclass(frozen=True, eq=False)  # eq=False: holds an array (see CarlaRoute)
class Scenario:
    """One LB2.0 scenario of a route: its name, its type (the scenario class) and its trigger point."""

    name: str
    type: str
    trigger_point: np.ndarray  # (4,) float: x, y, z [m], yaw [deg]; read-only
    parameters: tuple[tuple[str, tuple[tuple[str, str], ...]], ...]  # other children: (tag, attributes)


@dataclass(frozen=True, eq=False)  # eq=False: arrays have no single truth value; compare fields yourself
class CarlaRoute:
    """One leaderboard route: id, town, keypoints in CARLA world coordinates, scenarios and weather."""

    route_id: str  # as written in the file ("0", "17", ...): LB ids are strings
    town: str
    format: str  # "1.0" | "2.0"
    waypoints: np.ndarray  # (N, 3) float x, y, z [m], N >= 2; read-only
    scenarios: tuple[Scenario, ...]
    # Sorted by route_percentage (as the leaderboard sorts them); LB2.0 without <weathers>: the default.
    weathers: tuple[Weather, ...]

    @property
    def scenario_types(self) -> tuple[str, ...]:
        return tuple(s.type for s in self.scenarios)

    @property
    def keypoint_length(self) -> float:
        """Straight-line length [m] through the keypoints (a lower bound of the lane-following length)."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())


def load_routes(path: str | Path) -> tuple[CarlaRoute, ...]:
    """Every route of a leaderboard route file, in file order (format detected per route)."""
    path = Path(path)
    if not path.is_file():
        raise RouteFileError(path, "route file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise RouteFileError(path, f"not well-formed XML ({error})") from None
    except OSError as error:  # unreadable (permissions, a folder in a race): still an input error
        raise RouteFileError(path, f"cannot read it ({error.strerror or error})") from None
    if root.tag != "routes":
        raise RouteFileError(path, f"root element is <{root.tag}>, expected <routes>")
    elements = root.findall("route")
    if not elements:
        raise RouteFileError(path, "no <route> element under <routes>")
    routes: list[CarlaRoute] = []
    seen: set[str] = set()
    for index, element in enumerate(elements):
        route = _parse_route(path, element, index)
        if route.route_id in seen:  # the leaderboard selects routes by id: a duplicate is ambiguous
            raise RouteFileError(path, "duplicate route id", route.route_id)
        seen.add(route.route_id)
        routes.append(route)
    return tuple(routes)


def route_by_id(routes: tuple[CarlaRoute, ...], route_id: str | int) -> CarlaRoute:
    """The route whose id is ``route_id`` (an int matches its decimal string, as env options pass ints)."""
    wanted = str(route_id)
    for route in routes:
        if route.route_id == wanted:
            return route
    known = ", ".join(r.route_id for r in routes[:10]) + (", ..." if len(routes) > 10 else "")
    raise KeyError(f"no route with id {wanted!r} (ids: {known})")


def _parse_route(path: Path, element: ET.Element, index: int) -> CarlaRoute:
    route_id = element.get("id")
    if route_id is None or not route_id.strip():
        raise RouteFileError(path, f"<route> number {index + 1} has no 'id' attribute")
    town = element.get("town")
    if town is None or not town.strip():
        raise RouteFileError(path, "<route> has no 'town' attribute", route_id)
    container = element.find("waypoints")
    direct = element.findall("waypoint")
    if container is not None and direct:
        raise RouteFileError(path, "mixes <waypoints> (LB2.0) with <waypoint> children (LB1.0)", route_id)
    if container is not None:
        points = [_floats(path, route_id, p, ("x", "y", "z")) for p in container.findall("position")]
        fmt = "2.0"
        where = "<waypoints>"
    elif direct:
        points = [_floats(path, route_id, w, ("x", "y", "z")) for w in direct]
        fmt = "1.0"
        where = "<route>"
    else:
        raise RouteFileError(path, "has neither <waypoints><position/> (LB2.0) nor <waypoint/> (LB1.0)", route_id)
    if len(points) < 2:  # one point is no route: the planner needs a start and an end
        raise RouteFileError(path, f"{where} needs at least 2 points, found {len(points)}", route_id)
    return CarlaRoute(
        route_id=route_id,
        town=town,
        format=fmt,
        waypoints=_read_only(points),
        scenarios=_scenarios(path, route_id, element) if fmt == "2.0" else (),
        weathers=_weathers(path, route_id, element, fmt),
    )


def _scenarios(path: Path, route_id: str, element: ET.Element) -> tuple[Scenario, ...]:
    container = element.find("scenarios")
    if container is None:  # the LB2.0 parser requires it; a route without scenarios is still a route
        return ()
    scenarios = []
    for number, node in enumerate(container.findall("scenario"), start=1):
        name = node.get("name")
        kind = node.get("type")
        label = f"<scenario> number {number}" + (f" ({name!r})" if name else "")
        if not name:
            raise RouteFileError(path, f"{label} has no 'name' attribute", route_id)
        if not kind:
            raise RouteFileError(path, f"{label} has no 'type' attribute", route_id)
        triggers = node.findall("trigger_point")
        if len(triggers) != 1:
            raise RouteFileError(path, f"{label} has {len(triggers)} <trigger_point> elements, expected 1", route_id)
        trigger = _read_only(_floats(path, route_id, triggers[0], ("x", "y", "z", "yaw")))
        others = tuple((child.tag, tuple(child.attrib.items())) for child in node if child.tag != "trigger_point")
        scenarios.append(Scenario(name=name, type=kind, trigger_point=trigger, parameters=others))
    return tuple(scenarios)


def _weathers(path: Path, route_id: str, element: ET.Element, fmt: str) -> tuple[Weather, ...]:
    if fmt == "1.0":
        nodes = element.findall("weather")
        if len(nodes) > 1:
            raise RouteFileError(path, f"has {len(nodes)} <weather> elements, LB1.0 allows one", route_id)
        return tuple(Weather(0.0, _weather_parameters(path, route_id, node, ())) for node in nodes)
    container = element.find("weathers")
    if container is None:
        return (LB20_DEFAULT_WEATHER,)
    weathers = []
    for node in container.findall("weather"):
        (percentage,) = _floats(path, route_id, node, ("route_percentage",))
        if not 0.0 <= percentage <= 100.0:
            raise RouteFileError(
                path, f"<weather> attribute 'route_percentage'={percentage} is outside [0, 100]", route_id
            )
        weathers.append(Weather(percentage, _weather_parameters(path, route_id, node, ("route_percentage",))))
    return tuple(sorted(weathers, key=lambda w: w.route_percentage))


def _weather_parameters(
    path: Path, route_id: str, node: ET.Element, skip: tuple[str, ...]
) -> tuple[tuple[str, float], ...]:
    names = tuple(name for name in node.attrib if name not in skip)
    return tuple(zip(names, _floats(path, route_id, node, names), strict=True))


def _floats(path: Path, route_id: str, node: ET.Element, names: tuple[str, ...]) -> list[float]:
    """The attributes ``names`` of ``node`` as finite floats; a missing or bad one names itself."""
    values = []
    for name in names:
        raw = node.get(name)
        if raw is None:
            raise RouteFileError(path, f"<{node.tag}> has no {name!r} attribute ({_describe(node.attrib)})", route_id)
        try:
            value = float(raw)
        except ValueError:
            raise RouteFileError(path, f"<{node.tag}> attribute {name!r}={raw!r} is not a number", route_id) from None
        if not math.isfinite(value):
            raise RouteFileError(path, f"<{node.tag}> attribute {name!r}={raw!r} is not finite", route_id)
        values.append(value)
    return values


def _describe(attrib: Mapping[str, str]) -> str:
    return " ".join(f'{k}="{v}"' for k, v in attrib.items()) or "no attributes"


def _read_only(rows: list[float] | list[list[float]] | np.ndarray) -> np.ndarray:
    array = np.array(rows, dtype=float)
    array.flags.writeable = False  # the records are frozen: their arrays must not change underneath
    return array
