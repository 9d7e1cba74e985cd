"""Typed configuration: OmegaConf structured configs loaded from YAML plus ``key=value`` overrides.

Every stage declares its config as a dataclass (defaults + one-line docs). ``load_config`` merges a
YAML file and command-line overrides onto that schema, so an unknown key or a wrong type fails at load
time, before any work starts, with the offending key in the message. No resolver that evaluates code is
ever registered.
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override does not match its schema (unknown key, wrong type, bad value)."""


@contextmanager
def config_section(prefix: str) -> Iterator[None]:
    """Validate a nested config so its errors name the full key (e.g. ``finetune.ppo.minibatch``)."""
    try:
        yield
    except ConfigError as error:
        raise ConfigError(str(error).replace("config key '", f"config key '{prefix}")) from None


def describe_config_error(error: OmegaConfBaseException) -> str:
    key = getattr(error, "full_key", None) or getattr(error, "key", None)
    message = str(error).splitlines()[0]
    return f"config key '{key}': {message}" if key else message


def load_config(schema: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Build a ``schema`` instance from defaults <- YAML file <- ``key=value`` overrides.

    Returns a real dataclass instance (not a DictConfig), so code downstream gets plain typed objects
    that pickle cleanly into Ray actors.
    """
    merged: DictConfig = OmegaConf.structured(schema)
    try:
        if path is not None:
            path = Path(path)
            if not path.is_file():
                raise ConfigError(f"config file not found: {path}")
            merged = OmegaConf.merge(merged, OmegaConf.load(path))
        bad = [item for item in overrides if "=" not in item]
        if bad:
            raise ConfigError(f"override {bad[0]!r} is not of the form key=value")
        if overrides:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist(list(overrides)))
        instance = OmegaConf.to_object(merged)
    except OmegaConfBaseException as error:
        raise ConfigError(describe_config_error(error)) from None
    validate = getattr(instance, "validate", None)
    if callable(validate):
        validate()
    return instance  # type: ignore[return-value]


def to_dict(config: Any) -> dict[str, Any]:
    """A plain nested dict of a config dataclass (for logging, hashing and pickling)."""
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)


def config_hash(config: Any) -> str:
    """Stable short hash of a config, used to tag runs and cache stages."""
    import hashlib
    import json

    payload = json.dumps(to_dict(config), sort_keys=True, default=str).encode()
    return hashlib.sha256(payload).hexdigest()[:16]


def parse_stage_args(schema: type[T], default_config: str | Path, description: str,
                     argv: Sequence[str] | None = None) -> T:
    """The command line every stage takes: ``[--config FILE.yaml] [key=value ...]``, validated."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", default=str(default_config), help="YAML config file")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = parser.parse_args(argv)
    try:
        return load_config(schema, args.config, args.overrides)
    except ConfigError as error:  # a user mistake: say what is wrong, no traceback
        parser.exit(2, f"{parser.prog}: config error: {error}\n")
