"""Stage identity: a short hash of what a stage computes, so a rerun never returns another config's result.

``stage_identity(stage, config, inputs)`` hashes the stage's name, its resolved config and its inputs'
content hashes (the dataset's shard checksums, the checkpoint file's SHA-256). Left out are the keys that
only say where or how a stage runs, not what it computes: ``runs_root``, ``tracking`` and ``cluster`` at
any depth, and each config class's ``IDENTITY_EXCLUDE`` (dotted paths; e.g. pretrain's ``max_failures``
and ``cpus_per_worker``, and ``data_dir``, whose content is an input instead of its path). A changed
config or a rebuilt input is a new identity: a new folder, a new Ray Train run and a new MLflow run,
never a resume of another identity's checkpoint (``clear.runs.stages``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

IDENTITY_LENGTH = 12  # hex digits: folder names stay short, collisions stay out of reach (48 bits)
IDENTITY_VERSION = 1  # bump when what goes into an identity changes, so old folders are not reused
SHARED_KEYS = frozenset({"runs_root", "tracking", "cluster"})  # where / how a stage runs, at any depth


def identity_config(config: Any, exclude: Iterable[str] = ()) -> Any:
    """``config`` as plain data without the keys that do not change what a stage computes.

    Dataclasses contribute their ``IDENTITY_EXCLUDE`` (dotted paths below them); ``SHARED_KEYS`` go at
    every depth.
    """
    exclude = set(exclude)
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        exclude |= set(getattr(type(config), "IDENTITY_EXCLUDE", ()))
        items: Iterable[tuple[str, Any]] = ((f.name, getattr(config, f.name)) for f in dataclasses.fields(config))
    elif isinstance(config, Mapping):
        items = config.items()
    elif isinstance(config, (list, tuple)):
        return [identity_config(item) for item in config]
    else:
        return config
    out = {}
    for key, value in items:
        key = str(key)
        if key in SHARED_KEYS or key in exclude:
            continue
        below = [name.split(".", 1)[1] for name in exclude if name.startswith(key + ".")]
        out[key] = identity_config(value, below)
    return out


def hash_payload(payload: Any, length: int = IDENTITY_LENGTH) -> str:
    text = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(text).hexdigest()[:length]


def stage_identity(stage: str, config: Any, inputs: Mapping[str, str]) -> str:
    """Short hex hash of the stage, its resolved config (see ``identity_config``) and its inputs' hashes."""
    return hash_payload(
        {"stage": stage, "version": IDENTITY_VERSION, "config": identity_config(config), "inputs": dict(inputs)}
    )
