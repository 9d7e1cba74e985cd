"""Typed configuration: OmegaConf structured configs loaded from YAML plus ``key=value`` overrides.

``check(self, "key", ..., ge=/gt=/le=/lt=)`` is the one way a ``validate()`` bounds a number: it words
every bound alike (``config key 'num_actors': must be >= 1, got 0``), a ``why=`` note in brackets if the
bound needs one, so no hand-written ``if x < 1: raise`` remains to drift. Checks that are not bounds
(a choice, a path, a divisibility) are written out, in the same form ``config key 'k': ..., got <value>``.

Every stage declares its config as a dataclass (defaults + one-line docs). ``load_config`` merges a
YAML file and command-line overrides onto that schema, so an unknown key or a wrong type fails at load
time, before any work starts, with the offending key in the message. No resolver that evaluates code is
ever registered.

Errors have one style: ``config key 'section.key': what is wrong``, with the full dotted path from the
stage config. A nested config's ``validate()`` names its keys relative to itself; its holder calls it
through ``validate_section("section", ...)``, which puts the section's name in front. A stage's
``main`` is wrapped in ``stage_main``: a ``ConfigError`` or ``StageInputError`` (a missing, corrupt or
mismatched input file) ends the process with one line and exit status 2, never a traceback.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")
R = TypeVar("R")


class ConfigError(ValueError):
    """A config file or override does not match its schema (unknown key, wrong type, bad value)."""


class StageInputError(ValueError):
    """A stage's input file (checkpoint, dataset) is missing, corrupt, or was made for other settings.

    The message names the file and what to do about it; stage command lines print it as one line.
    """


KEY_MARK = "config key '"


def _with_prefix(message: str, prefix: str) -> str:
    """``message`` with every key it names moved under ``prefix`` (a message naming none gets ``prefix``)."""
    if KEY_MARK not in message:
        return f"{KEY_MARK}{prefix}': {message}"
    return message.replace(KEY_MARK, f"{KEY_MARK}{prefix}.")


def _key(config: Any, key: str) -> Any:
    """``config.key`` with dots walking into sub-configs (``ppo.minibatch``) and mappings.

    A mapping takes the rest of the key whole: its keys are names (Ray resource tags such as
    ``node:10.0.0.7``) that may hold dots themselves (``local_resources.node:10.0.0.7``).
    """
    value = config
    parts = key.split(".")
    for index, part in enumerate(parts):
        if isinstance(value, Mapping):
            return value[".".join(parts[index:])]
        value = getattr(value, part)
    return value


def check(
    config: Any,
    *keys: str,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    why: str | None = None,
) -> None:
    """Raise ``ConfigError`` for the first of ``keys`` (attributes of ``config``) outside the bounds.

    The one wording of a bound every ``validate()`` uses: ``config key 'a.b': must be >= 1, got 0``
    (``ge``: >=, ``gt``: >, ``le``: <=, ``lt``: <; several bounds read ``must be > 0 and <= 1``). ``why``
    says what a bound means where the number alone does not, in brackets after it: ``must be >= -1
    (-1 = unlimited), got -2``. Keys are relative to ``config``; the section that holds it adds its own
    name (``validate_section``). Any real number counts (a numpy integer too), but a bool does not:
    ``True`` for a count is an error, not 1.
    """
    bounds = [(op, bound) for op, bound in ((">=", ge), (">", gt), ("<=", le), ("<", lt)) if bound is not None]
    if not bounds:
        raise TypeError("check() needs at least one bound (ge, gt, le or lt)")
    for key in keys:
        value = _key(config, key)
        in_range = not isinstance(value, bool) and isinstance(value, numbers.Real)
        if in_range:
            in_range = all(_OPS[op](value, bound) for op, bound in bounds)
        if not in_range:
            wanted = " and ".join(f"{op} {_fmt(bound)}" for op, bound in bounds)
            note = f" ({why})" if why else ""
            shown = value if isinstance(value, numbers.Real) else repr(value)  # np.int64(3) reads 3
            raise ConfigError(f"{KEY_MARK}{key}': must be {wanted}{note}, got {shown}")


_OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": lambda a, b: a >= b,
    ">": lambda a, b: a > b,
    "<=": lambda a, b: a <= b,
    "<": lambda a, b: a < b,
}


def _fmt(bound: float) -> str:
    return str(int(bound)) if float(bound).is_integer() else str(bound)


@contextmanager
def config_section(prefix: str) -> Iterator[None]:
    """Errors raised inside name their keys under ``prefix`` (e.g. ``ppo`` -> ``finetune.ppo.minibatch``).

    Convention: a config's ``validate()`` names its keys relative to itself (``config key 'minibatch'``);
    whoever holds it as a section adds the section's name, so the message a user sees carries the
    full dotted path from the stage config, however deep the nesting.
    """
    prefix = prefix.rstrip(".")
    try:
        yield
    except ConfigError as error:
        raise ConfigError(_with_prefix(str(error), prefix)) from None


def validate_section(prefix: str, config: Any, *args: Any, **kwargs: Any) -> None:
    """``config.validate(*args, **kwargs)`` with its errors' keys under ``prefix`` (see ``config_section``)."""
    with config_section(prefix):
        config.validate(*args, **kwargs)


def describe_config_error(error: Exception, key: str | None = None) -> str:
    """``config key 'k': <the error's first line>``, ``k`` the key omegaconf names, else ``key``."""
    key = getattr(error, "full_key", None) or getattr(error, "key", None) or key
    lines = str(error).splitlines()
    message = lines[0] if lines else type(error).__name__
    return f"config key '{key}': {message}" if key else message


def _override_at_fault(merged: Any, overrides: Sequence[str]) -> str | None:
    """The key of the first override that fails merged onto ``merged`` in turn (None if none does)."""
    for item in overrides:
        try:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([item]))
        except (OmegaConfBaseException, TypeError, ValueError, yaml.YAMLError):
            return item.split("=", 1)[0]
    return None


def load_config(schema: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Build a ``schema`` instance from defaults <- YAML file <- ``key=value`` overrides.

    Returns a real dataclass instance (not a DictConfig), so code downstream gets plain typed objects
    that pickle cleanly into Ray actors.
    """
    merged: Any = OmegaConf.structured(schema)  # DictConfig (merge is typed as returning any container)
    try:
        if path is not None:
            path = Path(path)
            if not path.is_file():
                raise ConfigError(f"config file not found: {path}")
            merged = OmegaConf.merge(merged, OmegaConf.load(path))
        bad = [item for item in overrides if "=" not in item or not item.split("=", 1)[0]]
        if bad:
            raise ConfigError(f"override {bad[0]!r} is not of the form key=value")
        if overrides:
            try:
                merged = OmegaConf.merge(merged, OmegaConf.from_dotlist(list(overrides)))
            except (OmegaConfBaseException, TypeError, ValueError, yaml.YAMLError) as error:
                # omegaconf may not name the key: a dotted index into a list (suites.0=x) is a TypeError (or a
                # ValueError, below one set in the same list), a value YAML cannot parse a YAMLError, a value
                # for a whole section a merge error without a key.
                key = _override_at_fault(merged, overrides) or ", ".join(o.split("=", 1)[0] for o in overrides)
                if isinstance(error, (TypeError, ValueError)):
                    reason = f"config key '{key}': a list is set whole (key=[a, b]), not element by element"
                elif isinstance(error, yaml.YAMLError):
                    reason = f"config key '{key}': the value is not valid YAML ({str(error).splitlines()[0]})"
                else:
                    reason = describe_config_error(error, key)
                raise ConfigError(reason) from None
        instance = OmegaConf.to_object(merged)
    except OmegaConfBaseException as error:
        raise ConfigError(describe_config_error(error)) from None
    validate = getattr(instance, "validate", None)
    if callable(validate):
        validate()
    return instance  # type: ignore[return-value]


def to_dict(config: Any) -> dict[str, Any]:
    """A plain nested dict of a config dataclass (for logging, hashing and pickling)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return dict(config)


def config_hash(config: Any) -> str:
    """Stable short hash of a config, used to tag runs and cache stages."""
    import hashlib
    import json

    payload = json.dumps(to_dict(config), sort_keys=True, default=str).encode()
    return hashlib.sha256(payload).hexdigest()[:16]


def error_line(error: ConfigError | StageInputError, prog: str | None = None) -> str:
    """The one line a stage prints for a user mistake: ``PROG: config error: config key 'a.b': ...``."""
    prog = prog or Path(sys.argv[0]).name
    kind = "config error" if isinstance(error, ConfigError) else "input error"
    return f"{prog}: {kind}: {' '.join(str(error).split())}"


def parse_stage_command(
    schema: type[T],
    default_config: str | Path,
    description: str,
    argv: Sequence[str] | None = None,
    add_arguments: Callable[[Any], None] | None = None,
) -> tuple[T, Any]:
    """``parse_stage_args`` plus the stage's own flags (``add_arguments(parser)``): (config, argparse namespace)."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", default=str(default_config), help="YAML config file")
    if add_arguments is not None:
        add_arguments(parser)
    parser.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = parser.parse_args(argv)
    try:
        return load_config(schema, args.config, args.overrides), args
    except ConfigError as error:  # a user mistake: say what is wrong, no traceback
        parser.exit(2, error_line(error, parser.prog) + "\n")


def parse_stage_args(
    schema: type[T], default_config: str | Path, description: str, argv: Sequence[str] | None = None
) -> T:
    """The command line every stage takes: ``[--config FILE.yaml] [key=value ...]``, validated."""
    return parse_stage_command(schema, default_config, description, argv)[0]


def stage_main(main: Callable[..., R]) -> Callable[..., R]:
    """Decorate a stage's ``main(argv)``: a bad config value or a bad input file (``ConfigError``,
    ``StageInputError``), raised while parsing or later during setup, ends the process with one line
    on stderr and exit status 2 instead of a traceback. Every other exception propagates as usual.
    """

    @functools.wraps(main)
    def run(*args: Any, **kwargs: Any) -> R:
        try:
            return main(*args, **kwargs)
        except (ConfigError, StageInputError) as error:
            print(error_line(error), file=sys.stderr, flush=True)
            raise SystemExit(2) from None

    return run
