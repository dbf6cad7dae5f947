"""A dataset split's columns on local disk, read a batch of rows at a time: a Train worker samples
batches from tables that need not fit in its memory.

Each column of one (table, split) is converted once, a few hundred rows at a time, from the Parquet
files into an uncompressed ``.npy`` file whose rows are in the split's canonical order (task, then
context index: the order the in-memory loaders sorted to). A :class:`Column` reads the rows a batch
asks for with ``os.preadv`` into a fresh tensor. Nothing is memory-mapped, so the process holds only
the batches it asked for; the page cache keeps whatever of the files the machine has room for.

The files live under this node's cache (``$ICPRL_CACHE/columns/<dataset>-<files>/<table>-<split>/``), built
in a staging folder and renamed into place, so concurrent fits on one node build them once between
them and a killed build leaves only its staging folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from icprl.store import io, schema, storage

FORMAT = 1
"""Bumped when the files' layout changes (old caches are then ignored)."""
READ_ROWS = 256
"""Rows decoded at a time while converting (bounds the conversion's memory)."""
KEYS = ("task_id", "context_idx")


class Column:
    """One column of a split: ``shape`` ``(rows, ...)``, indexed like a tensor (an int, a slice, or
    an index tensor / array) into a new CPU tensor holding just those rows."""

    def __init__(self, file: Path):
        with open(file, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(f)
            self.offset = f.tell()
        if fortran:
            raise io.DatasetError(f"{file}: Fortran-ordered array; rebuild the column cache")
        self.file, self.shape, self.np_dtype = str(file), tuple(shape), np.dtype(dtype)
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.np_dtype.itemsize
        self._fd: int | None = None
        self._pid = -1

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fd": None, "_pid": -1}

    def _handle(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(self.file, os.O_RDONLY), os.getpid()
        return self._fd

    def __del__(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)

    def _read(self, first: int, out: np.ndarray) -> None:
        want = out.nbytes
        got = os.preadv(self._handle(), [memoryview(out).cast("B")], self.offset + first * self.row_bytes)
        if got != want:
            raise io.DatasetError(f"{self.file}: {got} of {want} bytes at row {first}; the column file is truncated")

    def __getitem__(self, idx: Any) -> torch.Tensor:
        n = len(self)
        if isinstance(idx, slice):
            lo, hi, step = idx.indices(n)
            if step == 1:
                out = np.empty((max(0, hi - lo), *self.shape[1:]), self.np_dtype)
                if len(out):
                    self._read(lo, out)
                return torch.from_numpy(out)
            idx = np.arange(lo, hi, step)
        if isinstance(idx, int | np.integer):
            return self[int(idx) : int(idx) + 1][0]
        rows = np.asarray(idx.cpu() if isinstance(idx, torch.Tensor) else idx, dtype=np.int64).reshape(-1)
        rows = np.where(rows < 0, rows + n, rows)
        if len(rows) and (rows.min() < 0 or rows.max() >= n):
            raise IndexError(f"{self.file}: row index out of range for {n} rows")
        out = np.empty((len(rows), *self.shape[1:]), self.np_dtype)
        # runs of consecutive rows are read in one call
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        for start, stop in zip(np.r_[0, breaks], np.r_[breaks, len(rows)], strict=True):
            self._read(int(rows[start]), out[start:stop])
        return torch.from_numpy(out)

    def chunks(self, rows: int = 4096) -> Iterator[torch.Tensor]:
        """The whole column in order, ``rows`` rows at a time."""
        for lo in range(0, len(self), rows):
            yield self[lo : lo + rows]

    def read_all(self) -> torch.Tensor:
        """Every row in one tensor (for the small per-row columns: ids, labels, returns)."""
        return self[:]


def _cache_dir(dataset: Path, table: str, split: str) -> Path:
    """Keyed by the dataset's folder name (its config hash) *and* its Parquet files' names, sizes and
    modification times: a dataset deleted and generated again by changed code gets new columns."""
    stamp = [(f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in sorted((dataset / table).glob("*.parquet"))]
    key = hashlib.sha256(json.dumps(stamp).encode()).hexdigest()[:12]
    return storage.cache_dir() / "columns" / f"{dataset.name}-{key}" / f"{table}-{split}-v{FORMAT}"


def _file(folder: Path, name: str, dtype: np.dtype) -> Path:
    return folder / f"{name}.{np.dtype(dtype).name}.npy"


def open_split(
    path: str | Path, table: str, split: str, expected: pa.Schema, fields: Mapping[str, Any]
) -> dict[str, Column]:
    """Columns ``fields`` (name -> numpy dtype) of ``split`` of ``table`` in the dataset at ``path``,
    in (task_id, context_idx) order; converted from Parquet on first use on this node."""
    local = storage.local(path, last=io.MANIFEST)
    folder = _cache_dir(local, table, split)
    want = {n: _file(folder, n, np.dtype(d)) for n, d in fields.items()}
    if not all(f.is_file() for f in want.values()):
        _convert(local, table, split, expected, {n: np.dtype(d) for n, d in fields.items()}, folder)
    return {n: Column(f) for n, f in want.items()}


def _files(local: Path, table: str, expected: pa.Schema) -> list[Path]:
    files = sorted((local / table).glob("*.parquet"))
    if not files:
        raise io.DatasetError(f"{local / table}: no Parquet files for table {table!r}")
    for f in files:
        io.check_file(f, expected)
    return files


def _batches(file: Path, names: list[str], split: str) -> Iterator[pa.Table]:
    """``file``'s rows of ``split`` (columns ``names``), ``READ_ROWS`` at a time, in file order."""
    for rb in pq.ParquetFile(file).iter_batches(batch_size=READ_ROWS, columns=[*names, "split"]):
        tab = pa.Table.from_batches([rb])
        mask = np.asarray(tab.column("split").to_numpy(zero_copy_only=False) == split)
        if mask.any():
            yield tab.filter(pa.array(mask)).select(names)


def _convert(
    local: Path, table: str, split: str, expected: pa.Schema, fields: Mapping[str, np.dtype], folder: Path
) -> None:
    """The fields of the split not yet in ``folder``, each written to a staging file beside its final
    name and renamed into place when complete (a concurrent fit may do the same: the last rename wins,
    with the same bytes)."""
    names = [n for n in fields if not _file(folder, n, fields[n]).is_file()]
    if not names:
        return
    files = _files(local, table, expected)
    task, ctx = [], []
    for f in files:
        for tab in _batches(f, list(KEYS), split):
            task.append(schema.column_numpy(tab, "task_id").astype(np.int64))
            ctx.append(schema.column_numpy(tab, "context_idx").astype(np.int64))
    if not task:
        raise io.DatasetError(f"{local}/{table}: no rows for split {split!r}")
    task_a, ctx_a = np.concatenate(task), np.concatenate(ctx)
    order = np.lexsort((ctx_a, task_a))
    dest = np.empty(len(order), np.int64)
    dest[order] = np.arange(len(order))
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    staged = {n: folder / f".tmp-{n}-{tag}.npy" for n in names}
    fds: dict[str, int] = {}
    offsets, row_bytes = {}, {}
    try:
        for name in names:
            inner = _inner_shape(expected.field(name).type)
            arr = np.lib.format.open_memmap(staged[name], "w+", fields[name], (len(order), *inner))
            offsets[name] = arr.offset  # the file is sized (sparse) and its header written; rows follow
            row_bytes[name] = int(np.prod(inner, dtype=np.int64)) * fields[name].itemsize
            del arr
            fds[name] = os.open(staged[name], os.O_WRONLY)
        at = 0
        for f in files:
            for tab in _batches(f, names, split):
                rows = dest[at : at + tab.num_rows]
                at += tab.num_rows
                for name in names:
                    values = np.ascontiguousarray(schema.column_numpy(tab, name).astype(fields[name]))
                    _write_rows(fds[name], offsets[name], row_bytes[name], rows, values)
        for name in names:
            os.close(fds.pop(name))
            os.replace(staged[name], _file(folder, name, fields[name]))
    finally:
        for fd in fds.values():
            os.close(fd)
        for f in staged.values():
            f.unlink(missing_ok=True)


def _inner_shape(typ: pa.DataType) -> tuple[int, ...]:
    shape = []
    while pa.types.is_fixed_size_list(typ):
        shape.append(typ.list_size)
        typ = typ.value_type
    return tuple(shape)


def _write_rows(fd: int, offset: int, row_bytes: int, rows: np.ndarray, values: np.ndarray) -> None:
    """Write ``values[i]`` at row ``rows[i]``; consecutive destination rows go in one call."""
    order = np.argsort(rows, kind="stable")
    rows, values = rows[order], values[order]
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    for start, stop in zip(np.r_[0, breaks], np.r_[breaks, len(rows)], strict=True):
        buf = memoryview(np.ascontiguousarray(values[start:stop])).cast("B")
        done = os.pwritev(fd, [buf], offset + int(rows[start]) * row_bytes)
        if done != len(buf):
            raise OSError(f"short write: {done} of {len(buf)} bytes")


def read_rows(path: str | Path, table: str, split: str, expected: pa.Schema, names: tuple[str, ...]) -> dict[str, Any]:
    """Small per-row columns of a split (ids, qualities, returns), whole and in memory, in the same
    (task_id, context_idx) order as :func:`open_split`'s."""
    local = storage.local(path, last=io.MANIFEST)
    wanted = list(dict.fromkeys((*KEYS, *names)))
    parts: dict[str, list[np.ndarray]] = {n: [] for n in wanted}
    for f in _files(local, table, expected):
        for tab in _batches(f, wanted, split):
            for n in wanted:
                parts[n].append(schema.column_numpy(tab, n))
    if not parts["task_id"]:
        raise io.DatasetError(f"{local}/{table}: no rows for split {split!r}")
    cat = {n: np.concatenate(v) for n, v in parts.items()}
    order = np.lexsort((cat["context_idx"].astype(np.int64), cat["task_id"].astype(np.int64)))
    return {n: cat[n][order] for n in names}
