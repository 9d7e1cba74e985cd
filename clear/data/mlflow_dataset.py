"""prep's dataset as an MLflow dataset: what the runs table's Dataset column shows (issue #26 item 3).

Metadata only (MLflow's ``MetaDataset``): the shards stay where prep wrote them. MLflow records the
dataset's name, its digest (``dataset_content_hash``, the hash pretrain's identity depends on, so one
digest is one dataset whatever node or day built it), its source (the folder, or the object-store URI
under a store ``runs_root``), the schema of a shard row, and the rows per split as its profile. prep logs
it on its own run with context ``output`` (MLflow has inputs only, so the context says which way the
data went); pretrain logs it as its ``training`` input.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import pyarrow as pa
from mlflow.data.dataset_source_registry import resolve_dataset_source
from mlflow.data.meta_dataset import MetaDataset
from mlflow.types import ColSpec, DataType, Schema, TensorSpec
from mlflow.types.schema import Array

from clear.data.shards import SCHEMA
from clear.il.dataset import dataset_content_hash

NAME = "clear-expert-drives"  # the expert's driving frames with their labels (prep)
_SCALARS = {
    pa.binary(): DataType.binary,
    pa.float32(): DataType.float,
    pa.int8(): DataType.integer,
    pa.int32(): DataType.integer,
    pa.string(): DataType.string,
}


def row_schema(schema: pa.Schema = SCHEMA) -> Schema:
    """One shard row as MLflow column specs (a list column is an array of its item type)."""
    specs: list[ColSpec | TensorSpec] = []
    for column in schema:
        kind = column.type
        if pa.types.is_list(kind):
            specs.append(ColSpec(Array(_SCALARS[kind.value_type]), column.name))
        elif kind in _SCALARS:
            specs.append(ColSpec(_SCALARS[kind], column.name))
        else:
            raise TypeError(f"shard column {column.name!r} has type {kind}, which has no MLflow column type here")
    return Schema(specs)


class PrepDataset(MetaDataset):
    """A ``MetaDataset`` with a profile: the rows of each split and in all."""

    def __init__(self, source: Any, digest: str, rows: dict[str, int]):
        self.rows = dict(rows)
        super().__init__(source=source, name=NAME, digest=digest, schema=row_schema())

    @property
    def profile(self) -> dict[str, int]:
        return {"num_rows": sum(self.rows.values()), **{f"{split}_rows": n for split, n in self.rows.items()}}

    def to_dict(self) -> dict[str, str]:
        config = super().to_dict()
        config["profile"] = json.dumps(self.profile)
        return config


def prep_dataset(manifest: dict[str, Any], location: str | Path) -> PrepDataset:
    """The dataset of ``manifest``, found at ``location`` (a local folder or an object-store URI)."""
    uri = Path(location).resolve().as_uri() if "://" not in str(location) else str(location)
    rows = {split: int(entry["samples"]) for split, entry in manifest["splits"].items()}
    with warnings.catch_warnings():
        # MLflow 3.18 registers its local artifact source twice and warns that a file:// URI "can be
        # interpreted in multiple ways", both the same class: nothing for a user to act on.
        warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted")
        source = resolve_dataset_source(uri)
    return PrepDataset(source, dataset_content_hash(manifest), rows)
