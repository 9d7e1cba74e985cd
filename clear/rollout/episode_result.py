"""One closed-loop evaluation episode: which route, ability, seed and policy it was, and its metrics.

``EpisodeResult.metrics`` is the env's ``info["episode_metrics"]`` (``clear.envs.metrics.EpisodeMetrics.
summary``), Bench2Drive's ``ability_success`` included where the env computes it (``DriveEnv.ability_success``).
A route is identified by ``(suite, route_id)``; seeds are evaluation seeds of that route.

Two serialised forms: ``to_dict`` / ``from_dict`` keep ``metrics`` nested (a JSON record), ``to_row`` /
``from_row`` flatten it to one CSV row of scalars (``infractions.collision_vehicle``, lists as JSON).
``write_csv`` / ``read_csv`` hold a list of results in one file with the union of their columns.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clear.atomic import atomic_output

RouteKey = tuple[str, int]  # (suite, route_id): the unit that aggregation averages seeds over
IDENTITY_KEYS = ("suite", "route_id", "ability", "seed", "policy")
NESTED_SEPARATOR = "."  # CSV column of a nested metric: "infractions.collision_vehicle"


@dataclass(frozen=True)
class EpisodeResult:
    """One episode driven to its end on one route with one evaluation seed."""

    suite: str  # "" where the driver did not say (rows of a single suite)
    route_id: int
    ability: str | None  # the route's Bench2Drive ability; None for suites without abilities
    seed: int | None  # the evaluation seed of the reset; None where the driver did not choose it (autoreset)
    policy: str  # the policy's name in tables ("expert", "il", "clear", ...); "" where not said
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def route_key(self) -> RouteKey:
        return (self.suite, self.route_id)

    @classmethod
    def from_metrics(
        cls,
        row: Mapping[str, Any],
        *,
        suite: str | None = None,
        seed: int | None = None,
        policy: str | None = None,
    ) -> EpisodeResult:
        """A flat row (episode metrics with ``route_id``, ``ability`` and perhaps ``suite``,
        ``seed``, ``policy`` mixed in); the keyword arguments fill or override the row's identity."""
        if row.get("route_id") is None:
            raise ValueError(f"an episode result needs its route_id; the row has keys {sorted(row)}")
        return cls(
            suite=str(suite if suite is not None else row.get("suite", "")),
            route_id=int(row["route_id"]),
            ability=row.get("ability"),
            seed=seed if seed is not None else _optional_int(row.get("seed")),
            policy=str(policy if policy is not None else row.get("policy", "")),
            metrics={k: v for k, v in row.items() if k not in IDENTITY_KEYS},
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON record: the identity fields and ``metrics`` nested as it is."""
        return {
            "suite": self.suite,
            "route_id": self.route_id,
            "ability": self.ability,
            "seed": self.seed,
            "policy": self.policy,
            # A deep copy through JSON: a value JSON cannot hold fails here, not later in a writer.
            "metrics": json.loads(json.dumps(self.metrics)),
        }

    @classmethod
    def from_dict(cls, record: Mapping[str, Any]) -> EpisodeResult:
        missing = [k for k in (*IDENTITY_KEYS, "metrics") if k not in record]
        if missing:
            raise ValueError(f"an episode result record lacks {missing}; it has {sorted(record)}")
        return cls(
            suite=str(record["suite"]),
            route_id=int(record["route_id"]),
            ability=record["ability"],
            seed=_optional_int(record["seed"]),
            policy=str(record["policy"]),
            metrics=dict(record["metrics"]),
        )

    def to_row(self) -> dict[str, str]:
        """One CSV row: identity columns as text, each metric as a cell (nested dicts one column per key)."""
        row = {
            "suite": self.suite,
            "route_id": str(self.route_id),
            "ability": "" if self.ability is None else self.ability,
            "seed": "" if self.seed is None else str(self.seed),
            "policy": self.policy,
        }
        for name, value in self.metrics.items():
            if isinstance(value, Mapping):
                for key, inner in value.items():
                    row[f"{name}{NESTED_SEPARATOR}{key}"] = _encode_cell(inner)
            else:
                row[name] = _encode_cell(value)
        return row

    @classmethod
    def from_row(cls, row: Mapping[str, str]) -> EpisodeResult:
        """Inverse of ``to_row``; empty cells (columns another result had) are left out of ``metrics``."""
        metrics: dict[str, Any] = {}
        for column, cell in row.items():
            if column in IDENTITY_KEYS or cell == "":
                continue
            name, _, key = column.partition(NESTED_SEPARATOR)
            if key:
                metrics.setdefault(name, {})[key] = _decode_cell(cell)
            else:
                metrics[name] = _decode_cell(cell)
        return cls(
            suite=row["suite"],
            route_id=int(row["route_id"]),
            ability=row["ability"] or None,
            seed=int(row["seed"]) if row["seed"] else None,
            policy=row["policy"],
            metrics=metrics,
        )


def write_csv(path: str | Path, results: Iterable[EpisodeResult]) -> Path:
    """All ``results`` as one CSV: identity columns first, then every metric column any of them has."""
    rows = [result.to_row() for result in results]
    metric_columns = sorted({column for row in rows for column in row} - set(IDENTITY_KEYS))
    path = Path(path)
    with atomic_output(path, suffix=".csv") as tmp, tmp.open("w", newline="") as handle:  # no partial file
        writer = csv.DictWriter(handle, fieldnames=[*IDENTITY_KEYS, *metric_columns], restval="")
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_csv(path: str | Path) -> list[EpisodeResult]:
    with Path(path).open(newline="") as handle:
        return [EpisodeResult.from_row(row) for row in csv.DictReader(handle)]


def _optional_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _encode_cell(value: Any) -> str:
    # Numbers, booleans and lists as JSON so they read back typed. A string is written raw unless it would
    # itself read as JSON ("true", "3") or is empty (an empty cell means "no such metric"): then it is
    # quoted, so every cell round-trips exactly.
    if isinstance(value, str) and value:
        try:
            json.loads(value)
        except ValueError:
            return value
    return json.dumps(value)


def _decode_cell(cell: str) -> Any:
    try:
        return json.loads(cell)
    except ValueError:
        return cell  # a raw string (see _encode_cell)
