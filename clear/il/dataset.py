"""The IL training set: the prep dataset checked before any learner starts, and hashed by its content."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from clear.config import StageInputError
from clear.data.shards import DatasetError, load_tokenizer_json, read_manifest, verify_shards
from clear.runs.identity import hash_payload


def open_training_set(
    data_dir: str | Path, num_workers: int, expected_config_hash: str | None = None
) -> dict[str, Any]:
    """The prep dataset's manifest once everything training reads is checked, or one StageInputError.

    Checked before any work starts (the driver's ``setup``): the manifest, every shard's checksum and row
    count, the tokenizer, and that each split has a sample for every learner (a learner with no
    validation sample would join the metric all-reduce with a tensor of another size and hang the group).
    """
    root = Path(data_dir)
    try:
        manifest = read_manifest(root, expected_config_hash)
        verify_shards(root, manifest)
        load_tokenizer_json(root, manifest)
        counts = {split: int(manifest["splits"][split]["samples"]) for split in ("train", "val")}
    except DatasetError as error:
        raise StageInputError(
            f"pretrain input: {error}. Re-run prep (it rebuilds a dataset whose files fail their "
            f"checksums) and point data_dir at its folder (default runs/prep/latest)"
        ) from None
    except (KeyError, TypeError, ValueError) as error:  # a manifest that parses but lacks what prep writes
        raise StageInputError(
            f"pretrain input: dataset manifest {root / 'manifest.json'} is incomplete "
            f"({type(error).__name__}: {error}). Re-run prep with --force and point data_dir at "
            f"its folder (default runs/prep/latest)"
        ) from None
    for split, count in counts.items():
        if count < num_workers:
            raise StageInputError(
                f"pretrain input: the {split} split of {root / 'manifest.json'} has {count} "
                f"sample(s), fewer than num_workers={num_workers} learners. Prep more routes "
                f"(num_routes, val_fraction) or lower num_workers"
            )
    return manifest


def dataset_content_hash(manifest: dict[str, Any]) -> str:
    """What the dataset holds, as one hash: its config hash and every shard's and the tokenizer's checksum.

    Why not the manifest file's hash: it also records when and on which node prep ran, so a rebuild
    of the very same data would look like new data.
    """
    shards = sorted((e["file"], e["split"], e["rows"], e["sha256"]) for e in manifest["shards"])
    return hash_payload(
        {"config_hash": manifest["config_hash"], "shards": shards, "tokenizer": manifest["tokenizer"]["sha256"]}
    )
