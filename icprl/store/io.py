"""Dataset directories: atomic Parquet commit, manifest, schema checks, content hash.

Layout: ``<root>/<hash>/manifest.json`` and ``<root>/<hash>/<table>/*.parquet``. A dataset is written
under ``<root>/.tmp-<hash>-<uuid>/`` and renamed into place after its manifest is written, so a
directory at its final path with a manifest is complete; a killed run leaves only a ``.tmp-`` folder,
which is never read and is cleaned up by the next build of the same hash.

``root`` may be an object-store URI (:mod:`icprl.store.storage`): there is no atomic rename, so the files
are copied from the staging prefix to the final one and the manifest is written last, after them;
readers take a folder without a manifest for incomplete, and the next build replaces it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from icprl.store import schema, storage

MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset on disk that does not match what this code expects (names the file and field)."""


def final_dir(root: str | Path, digest: str) -> Path | str:
    """``<root>/<digest>``: a Path for local storage, a URI string for an object store."""
    return storage.join(root, digest) if storage.is_uri(root) else Path(root) / digest


def is_complete(path: str | Path) -> bool:
    if storage.is_uri(path):
        return storage.exists(storage.join(path, MANIFEST))
    return (Path(path) / MANIFEST).is_file()


def new_tmp_dir(root: str | Path, digest: str) -> Path:
    """A fresh staging folder; removes this host's staging folders whose writer process has died."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    host = socket.gethostname()
    for stale in root.glob(f".tmp-{digest}-{host}-*"):
        pid = stale.name.split("-")[-2]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = root / f".tmp-{digest}-{host}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def commit(tmp: Path, final: Path, manifest: dict[str, Any]) -> Path:
    """Write the manifest last, then rename the folder into place (atomic on one filesystem)."""
    part = tmp / (MANIFEST + ".part")
    part.write_text(json.dumps(manifest, indent=2, sort_keys=True))
    os.replace(part, tmp / MANIFEST)
    try:
        os.rename(tmp, final)
    except OSError:
        if not is_complete(final):
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another run committed the same hash first
    return final


def write_atomically(
    root: str | Path,
    digest: str,
    write: Callable[[Any], dict[str, int]],
    manifest: Callable[[dict[str, int], float], dict[str, Any]],
    remote_staging: bool = False,
) -> Path | str:
    """The dataset ``<root>/<digest>``: reused when complete, else ``write(staging)`` fills a staging
    folder (returning row counts per table) and it is committed with its manifest.

    For an object-store ``root``, ``write`` gets a local staging Path, uploaded afterwards; with
    ``remote_staging`` it gets a staging URI on the store instead (Ray Data tasks on any node write
    there) and the files are copied server-side."""
    final = final_dir(root, digest)
    if is_complete(final):
        return final
    t0 = time.perf_counter()
    if not storage.is_uri(root):
        tmp = new_tmp_dir(root, digest)
        counts = write(tmp)
        return commit(tmp, Path(final), manifest(counts, time.perf_counter() - t0))
    if remote_staging:
        for stale in storage.subdirs(root):
            if stale.startswith(f".tmp-{digest}-"):
                storage.delete(storage.join(root, stale))
        tmp_ref = storage.join(root, f".tmp-{digest}-{uuid.uuid4().hex[:8]}")
        counts = write(tmp_ref)
        storage.delete(final)  # the partial copy of a killed commit
        storage.copy_tree(tmp_ref, str(final))
        m = manifest(counts, time.perf_counter() - t0)
        storage.write_bytes(storage.join(final, MANIFEST), json.dumps(m, indent=2, sort_keys=True).encode())
        storage.delete(tmp_ref)
        return final
    tmp = new_tmp_dir(storage.cache_dir() / "staging", digest)
    try:
        counts = write(tmp)
        part = tmp / MANIFEST
        part.write_text(json.dumps(manifest(counts, time.perf_counter() - t0), indent=2, sort_keys=True))
        storage.delete(final)
        storage.publish(tmp, str(final), last=MANIFEST)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a complete dataset (or expert) folder; a URI is read from this node's copy."""
    path = storage.local(path, last=MANIFEST)
    file = path / MANIFEST
    if not file.is_file():
        raise DatasetError(f"{file}: no manifest; the dataset is incomplete or not an icprl dataset")
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{file}: not valid JSON ({e})") from e
    version = manifest.get("schema_version")
    if version != schema.SCHEMA_VERSION:
        raise DatasetError(
            f"{file}: field 'schema_version' is {version!r}, this code reads version {schema.SCHEMA_VERSION}"
        )
    return manifest


def dims_of(manifest: dict[str, Any]) -> schema.Dims:
    return schema.Dims(**manifest["dims"])


def check_file(file: Path, expected: pa.Schema) -> None:
    """Raise :class:`DatasetError` naming the file and the first column that does not match."""
    try:
        got = pq.read_schema(file)
    except Exception as e:  # noqa: BLE001 - a corrupt file of any kind
        raise DatasetError(f"{file}: not a readable Parquet file ({e})") from e
    for f in expected:
        idx = got.get_field_index(f.name)
        if idx < 0:
            raise DatasetError(f"{file}: missing column {f.name!r} (schema version {schema.SCHEMA_VERSION})")
        if not got.field(idx).type.equals(f.type):
            raise DatasetError(
                f"{file}: column {f.name!r} has type {got.field(idx).type}, expected {f.type} "
                f"(schema version {schema.SCHEMA_VERSION})"
            )


def read_table(path: str | Path, table: str, split: str | None = None, expected: pa.Schema | None = None) -> pa.Table:
    """Read one table of a complete dataset, checking every file against the schema first
    (``expected`` defaults to the DarkRoom table of the manifest's dims). A URI is read from this
    node's copy (downloaded once)."""
    path = storage.local(path, last=MANIFEST)
    manifest = read_manifest(path)
    expected = expected if expected is not None else schema.schema(table, dims_of(manifest))
    files = sorted((path / table).glob("*.parquet"))
    if not files:
        raise DatasetError(f"{path / table}: no Parquet files for table {table!r}")
    for f in files:
        check_file(f, expected)
    ds = pads.dataset([str(f) for f in files], format="parquet", schema=expected)
    filt = pads.field("split") == split if split is not None else None
    out = ds.to_table(filter=filt).select(expected.names)
    return out.sort_by([("split", "ascending"), ("task_id", "ascending"), ("context_idx", "ascending")])


def content_hash(path: str | Path, tables: tuple[str, ...] = schema.TABLES, expected: pa.Schema | None = None) -> str:
    """sha256 of every table's rows in canonical order, independent of file layout and writer."""
    h = hashlib.sha256()
    for t in tables:
        tab = read_table(path, t, expected=expected).combine_chunks().replace_schema_metadata(None)
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, tab.schema) as w:
            w.write_table(tab, max_chunksize=max(1, tab.num_rows))
        h.update(t.encode())
        h.update(sink.getvalue().to_pybytes())
    return h.hexdigest()
