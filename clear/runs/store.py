"""An object-store ``runs_root`` (``s3://``, ``gs://``, ``hdfs://``, ``abfs://``, through ``pyarrow.fs``): stage
folders published to the store and mirrored in a cache on each node.

Why a cache and not the store itself: a stage folder needs a POSIX file system while its stage runs (the
``flock`` and atomic renames of ``clear.runs.stages``, torch and parquet writing files), which object
stores do not offer. So every stage works in ``<cache>/<stage>/<identity>/`` on its node, exactly as under
a local ``runs_root``, and the store holds the published copy every node reaches:

- publish (``StageRun.complete``): every file ``complete.json`` lists is uploaded, then ``complete.json``
  itself, last. A reader that finds ``complete.json`` in the store finds every file it vouches for (an
  object appears whole, under its final name, once its upload finishes).
- reuse on any node (``StageRun.open``): a folder not complete in this node's cache is fetched:
  ``complete.json`` first, then each file it lists into a temporary name, checked against its size and
  SHA-256 and renamed into place; the local ``complete.json`` last. A file that does not match is not
  reused: the stage rebuilds.
- rebuild (``--force``, failed verification): the store's copy goes first, so no stale ``complete.json``
  or Ray Train checkpoint outlives it.
- Ray Train writes its checkpoints straight to the store (``train_storage``): learners on any node resume
  from them, and the driver exports the final one from there.
- inputs on another node: a Ray task that writes into the stage folder uploads its file (``upload``), and a
  learner or a stage handed a cache path its node lacks fetches that stage folder first (``ensure_local``).

The cache is ``$CLEAR_CACHE_DIR/runs/<name of the URI>`` (default ``/tmp/clear-cache``). Stages hand each
other cache paths, so it must be the same path on every node: leave it unset, or set it in every node's
environment (Ray workers inherit the raylet's environment, not the driver's).

Not provided: a lock across nodes. Two drivers on different nodes that run one identity at the same time
both build it; the store keeps the last publish (both are results of the same config), and a mix of the two
fails verification and is rebuilt. ``latest`` links exist in each node's cache only.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import posixpath
import re
import uuid
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from clear.atomic import atomic_output, write_json_atomic
from clear.config import ConfigError, StageInputError
from clear.data.shards import sha256_file

# The pyarrow.fs schemes of an object store or a distributed file system (file:// is a local path).
STORE_SCHEMES = ("s3", "gs", "gcs", "hdfs", "viewfs", "abfs", "abfss")
CACHE_ENV = "CLEAR_CACHE_DIR"
DEFAULT_CACHE = "/tmp/clear-cache"
FETCH_LOCK = ".fetch.lock"  # held while one process of a node mirrors a folder; the others wait for it
COMPLETE_FILE = "complete.json"  # a stage folder's marker: written last, so its presence means "complete"
TRAIN_STORAGE = "ray_train"  # Ray Train's storage inside a stage folder, as under a local runs_root


class StoreMismatchError(StageInputError):
    """A file in the store does not match the checksum its complete.json gives."""


def file_matches(path: Path, expected: Mapping[str, Any]) -> bool:
    """Whether ``path`` has the size and SHA-256 a complete.json lists for it (size first: it is free)."""
    return path.stat().st_size == expected.get("bytes") and sha256_file(path) == expected.get("sha256")


def verify_outputs(folder: Path, marker: Mapping[str, Any]) -> str | None:
    """None if every file complete.json lists is there with its size and checksum, else what is wrong."""
    try:
        files, outputs = dict(marker["files"]), dict(marker["outputs"])
    except (KeyError, TypeError, ValueError):
        return f"{folder / COMPLETE_FILE} is incomplete"
    for relative, expected in sorted(files.items()):
        path = folder / relative
        if not path.is_file():
            return f"{path} is missing"
        if not file_matches(path, expected):
            return f"{path} does not match its checksum (truncated or modified)"
    for relative in outputs.values():
        if not (folder / relative).exists():
            return f"{folder / relative} is missing"
    return None


def read_marker(folder: Path) -> dict[str, Any] | None:
    """The folder's complete.json (None if absent or unreadable: then the stage is not complete)."""
    try:
        marker = json.loads((folder / COMPLETE_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return marker if isinstance(marker, dict) else None


def uri_scheme(value: str) -> str | None:
    """``s3`` for ``s3://bucket/x``; None for a path (a Windows drive letter is not a scheme here)."""
    match = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://", value)
    return match.group(1).lower() if match else None


def is_store_uri(value: str | os.PathLike[str]) -> bool:
    return uri_scheme(str(value)) in STORE_SCHEMES


def redact(uri: str) -> str:
    """``uri`` without the secret a user may put in it (``s3://KEY:SECRET@bucket/...`` -> ``s3://KEY:***@...``).
    The user part stays: on ``abfs://`` and ``hdfs://`` it names the container or the user."""
    parts = urlsplit(uri)
    if parts.password is None:
        return uri
    userinfo, host = parts.netloc.rsplit("@", 1)
    return urlunsplit(parts._replace(netloc=f"{userinfo.split(':', 1)[0]}:***@{host}"))


def scrub(value: Any) -> Any:
    """``value`` (a config as plain data, a command line) with every store URI's secret redacted: what goes
    to MLflow params, manifests and lock files."""
    if isinstance(value, str):
        return re.sub(r"[A-Za-z][A-Za-z0-9+.-]*://[^\s'\"]+", lambda m: redact(m.group(0)), value)
    if isinstance(value, Mapping):
        return {key: scrub(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [scrub(item) for item in value]
    return value


def check_runs_root(key: str, value: str) -> None:
    """A runs folder is a path or a store URI of ``STORE_SCHEMES``; anything else is refused by name."""
    scheme = uri_scheme(value)
    if scheme is None or scheme in STORE_SCHEMES:
        return
    if scheme == "file":
        raise ConfigError(f"config key '{key}': {value!r} is a URI; pass the plain path {value[len('file://') :]!r}")
    raise ConfigError(
        f"config key '{key}': {redact(value)!r} has the scheme {scheme!r}; a runs folder is a path (on storage "
        f"every node mounts, on a cluster) or an object-store URI ({', '.join(s + '://' for s in STORE_SCHEMES)})"
    )


def cache_base() -> Path:
    # Not tempfile.gettempdir(): TMPDIR differs between a login shell and a Ray worker, and stages hand each
    # other cache paths, so the default must be the same on every node.
    return Path(os.environ.get(CACHE_ENV) or DEFAULT_CACHE).expanduser().resolve()


def _cache_name(uri: str) -> str:
    """A folder name for the store: readable, and distinct per URI (credentials left out)."""
    shown = redact(uri)
    readable = re.sub(r"[^A-Za-z0-9._-]+", "-", shown.split("?", 1)[0]).strip("-")[:80]
    return f"{readable}-{hashlib.sha256(shown.encode()).hexdigest()[:10]}"


def _cache_path(uri: str, base: Path) -> Path:
    return base / "runs" / _cache_name(uri)


@dataclass(frozen=True)
class RunsStore:
    """The store behind a runs_root URI and this node's cache of it."""

    uri: str  # as given: may hold credentials, so messages use ``shown``
    fs: Any  # pyarrow.fs.FileSystem
    root: str  # the runs folder's path inside ``fs``
    cache: Path  # this node's mirror: <cache>/<stage>/<identity>/ as under a local runs_root

    @property
    def shown(self) -> str:
        return redact(self.uri)

    def remote(self, local: str | os.PathLike[str]) -> str:
        """The store path of a file or folder in the cache."""
        try:
            relative = Path(local).resolve().relative_to(self.cache)
        except ValueError:
            raise StageInputError(f"{local} is not in the cache {self.cache} of the runs store {self.shown}") from None
        return posixpath.join(self.root, relative.as_posix()) if relative.parts else self.root

    def _info(self, path: str) -> Any:
        return self.fs.get_file_info(path)

    def upload(self, local: str | os.PathLike[str]) -> str:
        """Copy one cached file to its place in the store (it appears there whole, at the end)."""
        remote = self.remote(local)
        self.fs.create_dir(posixpath.dirname(remote), recursive=True)
        with open(local, "rb") as source, self.fs.open_output_stream(remote) as sink:
            while chunk := source.read(1 << 22):
                sink.write(chunk)
        return remote

    def download(self, local: str | os.PathLike[str]) -> Path:
        """Copy one file of the store into the cache, atomically (temp + rename)."""
        local = Path(local)
        local.parent.mkdir(parents=True, exist_ok=True)
        with self.fs.open_input_stream(self.remote(local)) as source, atomic_output(local) as tmp:
            with open(tmp, "wb") as sink:
                while chunk := source.read(1 << 22):
                    sink.write(chunk)
        return local

    def read_marker(self, folder: str | os.PathLike[str]) -> dict[str, Any] | None:
        """The store's complete.json of a stage folder (None: not published)."""
        return self.read_json(Path(folder) / COMPLETE_FILE)

    def publish(
        self, folder: str | os.PathLike[str], marker: Mapping[str, Any], skip: Collection[str] = frozenset()
    ) -> None:
        """Upload the files ``marker`` lists (but ``skip``: already there, uploaded by a task), then the marker
        itself: complete.json comes last."""
        folder = Path(folder)
        for relative in sorted(set(marker["files"]) - set(skip)):
            self.upload(folder / relative)
        self.put_json(folder / COMPLETE_FILE, marker)

    def put_json(self, local: str | os.PathLike[str], payload: Mapping[str, Any]) -> None:
        """Write a small JSON object to the store under a temporary name, then move it into place: on file
        systems that show a file while it is written (HDFS, ABFS) nobody reads half a marker."""
        remote = self.remote(local)
        staging = f"{remote}.{uuid.uuid4().hex}.tmp"
        self.fs.create_dir(posixpath.dirname(remote), recursive=True)
        with self.fs.open_output_stream(staging) as sink:
            sink.write(json.dumps(payload, indent=2, sort_keys=True).encode())
        self.fs.move(staging, remote)

    def read_json(self, local: str | os.PathLike[str]) -> dict[str, Any] | None:
        """A JSON object of the store (None if absent or unreadable)."""
        from pyarrow.fs import FileType

        remote = self.remote(local)
        if self._info(remote).type != FileType.File:
            return None
        with self.fs.open_input_stream(remote) as source:
            try:
                payload = json.loads(source.read().decode())
            except (UnicodeDecodeError, json.JSONDecodeError):
                return None
        return payload if isinstance(payload, dict) else None

    def fetch(self, folder: str | os.PathLike[str]) -> dict[str, Any] | None:
        """Mirror a published stage folder into the cache, each file checked; complete.json written last.

        None when the store has no complete.json for it; ``StoreMismatchError`` naming the file when one does
        not match its checksum (nothing is marked complete then)."""
        folder = Path(folder)
        marker = self.read_marker(folder)
        if marker is None:
            return None
        if (marker.get("stage"), marker.get("identity")) != (folder.parent.name, folder.name):
            raise StoreMismatchError(
                f"{self.shown}: {self.remote(folder)}/{COMPLETE_FILE} is stage {marker.get('stage')!r} identity "
                f"{marker.get('identity')!r}, not the folder's"
            )
        (folder / COMPLETE_FILE).unlink(missing_ok=True)  # a half-fetched folder is never "complete"
        for relative, expected in sorted(dict(marker.get("files", {})).items()):
            try:
                path = self.download(folder / relative)
            except FileNotFoundError:  # expired or deleted in the store since complete.json was written
                raise StoreMismatchError(
                    f"{self.shown}: {self.remote(folder / relative)} is listed in its complete.json but missing"
                ) from None
            if not file_matches(path, expected):
                path.unlink()
                raise StoreMismatchError(
                    f"{self.shown}: {self.remote(path)} does not match the checksum in its complete.json "
                    "(overwritten or truncated in the store)"
                )
        write_json_atomic(folder / COMPLETE_FILE, marker)
        return marker

    def clear(self, folder: str | os.PathLike[str]) -> None:
        """Delete a stage folder's published copy: complete.json first, so it is never complete meanwhile."""
        from pyarrow.fs import FileType

        remote = self.remote(folder)
        marker = posixpath.join(remote, COMPLETE_FILE)
        if self._info(marker).type == FileType.File:
            self.fs.delete_file(marker)
        if self._info(remote).type == FileType.Directory:
            self.fs.delete_dir_contents(remote, missing_dir_ok=True)

    def train_storage(self, folder: str | os.PathLike[str]) -> tuple[str, Any]:
        """Ray Train's (storage_path, storage_filesystem) for a stage folder: in the store."""
        return posixpath.join(self.remote(folder), TRAIN_STORAGE), self.fs


@lru_cache(maxsize=8)
def _open(uri: str, base: str) -> RunsStore:
    from pyarrow import ArrowInvalid
    from pyarrow.fs import FileSystem

    try:
        fs, root = FileSystem.from_uri(uri)
    except (ArrowInvalid, OSError, ValueError) as error:
        raise ConfigError(f"config key 'runs_root': cannot open the store {redact(uri)!r}: {error}") from None
    return RunsStore(uri, fs, root.rstrip("/"), _cache_path(uri, Path(base)))


def cache_folder(runs_root: str | os.PathLike[str]) -> Path | None:
    """This node's cache of a store runs_root (None for a path), without opening the store: opening an
    S3 URI without ``region`` asks AWS for the bucket's region."""
    runs_root = str(runs_root)
    return _cache_path(runs_root, cache_base()) if is_store_uri(runs_root) else None


def open_store(runs_root: str | os.PathLike[str]) -> RunsStore | None:
    """The store of a runs_root URI (None for a path): opened once per process and cache folder."""
    runs_root = str(runs_root)
    return _open(runs_root, str(cache_base())) if is_store_uri(runs_root) else None


def ensure_local(path: str | os.PathLike[str], runs_root: str | os.PathLike[str]) -> str:
    """``path`` once its stage folder is complete on this node: under a store runs_root, a cache folder
    without its ``complete.json`` (never here, or half-written by a task of this node) is fetched from the
    store first, by one process of the node at a time (learners starting together wait for the first)."""
    path = str(path)
    cache = cache_folder(runs_root)
    if cache is None:
        return path
    try:
        relative = Path(path).resolve().relative_to(cache)
    except ValueError:
        return path  # not a cache path: the caller's own "not found" names it
    if len(relative.parts) < 2:
        return path
    folder = cache / relative.parts[0] / relative.parts[1]
    if (folder / COMPLETE_FILE).is_file():
        return path
    store = open_store(runs_root)
    assert store is not None
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / FETCH_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # released with the descriptor
        if not (folder / COMPLETE_FILE).is_file() and store.fetch(folder) is None:
            raise StageInputError(
                f"{path} is not on this node, and {store.remote(folder)} is not published in {store.shown}"
            )
    finally:
        os.close(fd)
    return path
