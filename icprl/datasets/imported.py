"""Bring-your-own preference datasets (``--dataset FOLDER``): a folder of Parquet files in a study's
documented schema (docs/datasets.md) is checked row by row and becomes a dataset of the store, which
the study then pretrains on and deploys from like one it generated.

Files are read with ``pyarrow.parquet``; the types a pandas or pyarrow writer produces (variable-size
lists, int64, float64, large strings) are accepted and converted to the schema's exact types
(fixed-size lists of float32 / int16 / int8), so the first list of the wrong length, the first missing
value and the first value out of range are reported by file, column and row. Nothing is written until
every file has passed.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import icprl
from icprl.store import schema
from icprl.store.io import MANIFEST, DatasetError, read_manifest
from icprl.tasks import darkroom

SPLITS = ("train", "val", "test")
SOURCE = "imported"
"""``manifest["source"]["kind"]`` of a dataset brought with ``--dataset``."""

Where = Callable[[int], str]


@dataclass(frozen=True)
class Check:
    """A value rule on one column, applied to every element of every row."""

    column: str
    rule: str
    """``range`` (integers in [lo, hi)), ``binary`` (0 or 1), ``preference`` (0, 1, 0.5 or NaN) or ``finite``."""
    lo: float = 0
    hi: float = 0
    why: str = ""
    """What the bound is, in the user's words (``env.size = 3``)."""


@dataclass(frozen=True)
class Layout:
    """What one study reads from a brought dataset: its tables' exact schemas and their value rules."""

    study: str
    tables: Mapping[str, pa.Schema]
    checks: Mapping[str, tuple[Check, ...]]
    optional: frozenset[str] = frozenset()
    """Tables the study can do without (DarkRoom I-PRL's ``dpt``: then DPT cannot be trained)."""
    task_columns: tuple[str, ...] = ("task",)
    """Columns that describe the task: equal on every row of one ``task_id``."""
    extra_files: tuple[str, ...] = ()
    """Other files the folder must hold (``arms.json`` for bandits)."""
    hints: Mapping[str, str] = field(default_factory=dict)
    """Per column: the setting its list sizes come from (``env.horizon = 10: --set env.horizon=N``)."""
    doc: str = "docs/datasets.md"


def table_files(folder: Path, table: str) -> list[Path]:
    """``<folder>/<table>.parquet`` or every ``<folder>/<table>/*.parquet``."""
    one = folder / f"{table}.parquet"
    many = sorted((folder / table).glob("*.parquet")) if (folder / table).is_dir() else []
    if one.is_file() and many:
        raise DatasetError(f"{folder}: both {one.name} and {table}/ hold table {table!r}; keep one")
    return [one] if one.is_file() else many


def conform_file(file: Path, expected: pa.Schema, hints: Mapping[str, str] | None = None) -> pa.Table:
    """The file's table with exactly ``expected``'s columns and types, or :class:`DatasetError` naming
    the file, the column and the first row that does not fit."""
    try:
        got = pq.read_table(file)
    except Exception as e:  # noqa: BLE001 - a corrupt file of any kind
        raise DatasetError(f"{file}: not a readable Parquet file ({e})") from e
    arrays = []
    for f in expected:
        if f.name not in got.column_names:
            raise DatasetError(f"{file}: missing column {f.name!r} (expected {f.type})")
        col = got.column(f.name).combine_chunks()

        def where(i: int, name: str = f.name) -> str:
            return f"{file}: column {name!r}, row {i}"

        hint = (hints or {}).get(f.name, "")
        arrays.append(_conform(col, f.type, where, f"{file}: column {f.name!r}", f"; {hint}" if hint else ""))
    return pa.Table.from_arrays(arrays, schema=expected)


def _conform(arr: pa.Array, typ: pa.DataType, where: Where, column: str, hint: str = "") -> pa.Array:
    if pa.types.is_dictionary(arr.type):  # pandas categoricals
        arr = arr.dictionary_decode()
    numeric = pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_null(arr.type)
    if arr.null_count and pa.types.is_floating(typ) and numeric:
        # a missing number is NaN (pandas writes a NaN inside a list as null): the value rules say
        # where NaN is not allowed (a cell, a probability); elsewhere (true rewards you do not know) it is
        arr = pc.fill_null(arr.cast(pa.float64()), float("nan"))
    if arr.null_count:
        i = int(np.flatnonzero(arr.is_null().to_numpy(zero_copy_only=False))[0])
        raise DatasetError(f"{where(i)}: missing value")
    if pa.types.is_fixed_size_list(typ):
        if not (
            pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type)
        ):
            raise DatasetError(f"{column}: type {arr.type}, expected a list of {typ.list_size} ({typ})")
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        bad = np.flatnonzero(lengths != typ.list_size)
        if bad.size:
            i = int(bad[0])
            raise DatasetError(f"{where(i)}: a list of {lengths[i]} items, expected {typ.list_size} ({typ}){hint}")
        parent = pc.list_parent_indices(arr).to_numpy(zero_copy_only=False)
        inner = _conform(pc.list_flatten(arr), typ.value_type, lambda j: where(int(parent[j])), column, hint)
        return pa.FixedSizeListArray.from_arrays(inner, typ.list_size)
    if pa.types.is_string(typ):
        if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
            raise DatasetError(f"{column}: type {arr.type}, expected strings")
        return arr.cast(typ)
    if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_boolean(arr.type)):
        raise DatasetError(f"{column}: type {arr.type}, expected numbers ({typ})")
    values = arr.to_numpy(zero_copy_only=False)
    if pa.types.is_integer(typ):
        info = np.iinfo(typ.to_pandas_dtype())
        as_float = values.astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(as_float) | (as_float != np.round(as_float)))
        if bad.size:
            raise DatasetError(f"{where(int(bad[0]))}: {values[bad[0]]!r} is not an integer ({typ})")
        bad = np.flatnonzero((as_float < info.min) | (as_float > info.max))
        if bad.size:
            raise DatasetError(f"{where(int(bad[0]))}: {values[bad[0]]!r} does not fit {typ}")
    return pa.array(values.astype(typ.to_pandas_dtype()), type=typ)


def _rows_where(table: pa.Table, name: str, ok: Callable[[np.ndarray], np.ndarray]) -> int | None:
    """The first row of ``table`` whose ``name`` column has an element failing ``ok``, or None."""
    x = schema.column_numpy(table, name)
    good = ok(x.reshape(len(x), -1) if x.ndim > 1 else x.reshape(len(x), 1))
    bad = np.flatnonzero(~good.all(axis=1))
    return int(bad[0]) if bad.size else None


def check_values(file: Path, table: pa.Table, checks: Sequence[Check]) -> None:
    """Every :class:`Check` of ``checks`` on a conformed table, first failure first."""
    for c in checks:
        if c.rule == "range":
            ok = lambda x, c=c: (x >= c.lo) & (x < c.hi) & (x == np.round(x))  # noqa: E731
            text = f"integers in [{c.lo:g}, {c.hi:g})"
        elif c.rule == "binary":
            ok, text = (lambda x: (x == 0) | (x == 1)), "0 or 1"
        elif c.rule == "preference":
            ok = lambda x: (x == 0) | (x == 1) | (x == 0.5) | np.isnan(x)  # noqa: E731
            text = "0, 1, 0.5 (a tie) or NaN (not labelled)"
        elif c.rule == "finite":
            ok, text = (lambda x: np.isfinite(x)), "finite numbers"
        else:
            raise ValueError(f"unknown check rule {c.rule!r}")
        i = _rows_where(table, c.column, ok)
        if i is not None:
            v = schema.column_numpy(table, c.column)[i]
            shown = (
                np.array2string(np.asarray(v), threshold=12)
                if np.ndim(v)
                else repr(v.item() if hasattr(v, "item") else v)
            )
            why = f"; {c.why}" if c.why else ""
            raise DatasetError(f"{file}: column {c.column!r}, row {i}: {shown}; expected {text}{why}")


@dataclass
class Brought:
    """A checked folder: its tables (conformed, all files of a table concatenated), where each came
    from, the task of every task id, the task ids of each split and a digest of the content."""

    folder: Path
    layout: Layout
    tables: dict[str, pa.Table]
    files: dict[str, list[str]]
    tasks: dict[int, list[float]]
    splits: dict[str, list[int]]
    digest: str
    starts: dict[str, list[int]] = field(default_factory=dict)
    """Per table: the first row of each of its files in the concatenated table."""

    def where(self, table: str, row: int) -> str:
        """``<file>, row <r>``: the file and the row in it of a row of the concatenated table."""
        k = int(np.searchsorted(self.starts[table], row, side="right")) - 1
        return f"{self.files[table][k]}, row {row - self.starts[table][k]}"


MAX_TASK_ID = 1_000_000
"""Task ids index the manifest's list of tasks: number them 0..N-1 (not hashes)."""


def read_folder(folder: str | Path, layout: Layout) -> Brought:
    """Check every file of the folder against ``layout`` (types, list lengths, values, one split and
    one task per task id, unique contexts, every split present); the checked tables."""
    root = Path(folder).expanduser().resolve()
    if not root.is_dir():
        raise DatasetError(f"--dataset {folder}: not a folder (expected <table>.parquet files, see {layout.doc})")
    tables: dict[str, pa.Table] = {}
    files: dict[str, list[str]] = {}
    starts: dict[str, list[int]] = {}
    h = hashlib.sha256(f"{layout.study}/{schema.SCHEMA_VERSION}".encode())
    for name, expected in layout.tables.items():
        found = table_files(root, name)
        if not found:
            if name in layout.optional:
                continue
            raise DatasetError(
                f"{root}: no {name}.parquet (or {name}/*.parquet): {layout.study} reads table {name!r} ({layout.doc})"
            )
        parts, begin = [], [0]
        for f in found:
            t = conform_file(f, expected, layout.hints)
            check_values(f, t, layout.checks.get(name, ()))
            parts.append(t)
            begin.append(begin[-1] + t.num_rows)
            h.update(f"{name}/{f.name}".encode())
            h.update(f.read_bytes())
        tables[name] = pa.concat_tables(parts)
        files[name] = [str(f) for f in found]
        starts[name] = begin[:-1]
    for extra in layout.extra_files:
        f = root / extra
        if not f.is_file():
            raise DatasetError(f"{root}: no {extra} ({layout.study} needs it: {layout.doc})")
        h.update(f.read_bytes())
    b = Brought(root, layout, tables, files, {}, {}, "byo-" + h.hexdigest()[:16], starts)
    splits: dict[int, str] = {}
    first: dict[int, str] = {}
    for name, tab in tables.items():
        split = schema.column_numpy(tab, "split").astype(str)
        ids = schema.column_numpy(tab, "task_id").astype(np.int64)
        task = np.concatenate([schema.column_numpy(tab, c).reshape(len(ids), -1) for c in layout.task_columns], 1)
        ctx = schema.column_numpy(tab, "context_idx").astype(np.int64)
        seen: dict[tuple[int, int], int] = {}
        for i, (s, t, c) in enumerate(zip(split.tolist(), ids.tolist(), ctx.tolist(), strict=True)):
            at = b.where(name, i)
            if s not in SPLITS:
                raise DatasetError(f"{at}: split {s!r}, expected one of {', '.join(SPLITS)}")
            if not 0 <= t < MAX_TASK_ID:
                raise DatasetError(f"{at}: task_id {t}; task ids are 0..{MAX_TASK_ID - 1} (number your tasks 0..N-1)")
            j = first.setdefault(t, at)
            if splits.setdefault(t, s) != s:
                raise DatasetError(
                    f"{at}: task_id {t} is in split {s!r}, and in {splits[t]!r} at {j}; a task belongs to one split"
                )
            if b.tasks.setdefault(t, task[i].tolist()) != task[i].tolist():
                raise DatasetError(
                    f"{at}: task_id {t} has {'/'.join(layout.task_columns)} {task[i].tolist()}, {b.tasks[t]} at {j}"
                )
            key = (t, c)
            if key in seen:
                raise DatasetError(f"{at}: task_id {t}, context_idx {c} again (first at {b.where(name, seen[key])})")
            seen[key] = i
        for s in SPLITS:
            if s not in split:
                raise DatasetError(
                    f"{root}: table {name!r} has no row of split {s!r} (train and val pretrain and validate, test is "
                    "deployed on)"
                )
    b.splits.update({s: sorted(t for t, x in splits.items() if x == s) for s in SPLITS})
    return b


ACTION_NAMES = "actions 0..4 are +x, -x, +y, -y, stay"


def check_moves(b: Brought, table: str, obs: str, action: np.ndarray, next_obs: str, size: int, taken: str) -> None:
    """:func:`first_bad_step` on columns of a brought table, the row named in the error."""
    tab = b.tables[table]
    o, n = schema.column_numpy(tab, obs), schema.column_numpy(tab, next_obs)
    bad = first_bad_step(o, action, n, size)
    if bad is not None:
        i, t = bad
        raise DatasetError(
            f"{b.where(table, i)}: step {t}: {next_obs} {n[i, t].tolist()} is not {obs} {o[i, t].tolist()} moved by "
            f"{taken} {int(action[i, t])} ({ACTION_NAMES}; a move off the grid stays)"
        )


def first_bad_step(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, size: int) -> tuple[int, int] | None:
    """The first (row, step) whose ``next_obs`` is not DarkRoom's move of ``action`` from ``obs``, or None
    (``obs`` / ``next_obs`` ``(N, H, 2)``, ``action`` ``(N, H)``): the check that catches an action
    numbering other than ours."""
    want = np.clip(obs + darkroom.ACTIONS[action.astype(np.int64)], 0, size - 1)
    bad = np.argwhere((want != next_obs).any(-1))
    return (int(bad[0, 0]), int(bad[0, 1])) if len(bad) else None


def base_manifest(b: Brought, row_counts: Mapping[str, int], seconds: float) -> dict[str, Any]:
    """The manifest fields every brought dataset has; a study adds what it reads (``env``, ``dims``, ...)."""
    n = max(b.tasks) + 1
    width = len(next(iter(b.tasks.values())))
    goals = [b.tasks.get(t, [-1.0] * width) for t in range(n)]  # -1: a task id no row uses
    return {
        "schema_version": schema.SCHEMA_VERSION,
        "hash": b.digest,
        "source": {"kind": SOURCE, "folder": str(b.folder), "files": b.files},
        "splits": b.splits,
        "goals": goals,
        "row_counts": dict(row_counts),
        "generation_seconds": round(seconds, 2),
        "code_version": icprl.__version__,
        "created_unix": int(time.time()),
    }


def read_json(b: Brought, name: str) -> Any:
    f = b.folder / name
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{f}: cannot read it ({e})") from e


def shard_table(shard: tuple[str, str, pa.Schema]) -> pa.Table:
    """One brought file, conformed again (what Ray Data writes into the store): ``(table, file, schema)``."""
    _, file, expected = shard
    return conform_file(Path(file), expected)


def list_size(folder: Path, table: str, column: str) -> int | None:
    """The length of ``column``'s lists in the first row of ``table``'s first file (a size the schema
    takes from the data, such as the number of query states), or None when there is none to read."""
    files = table_files(folder, table) if folder.is_dir() else []
    if not files:
        return None
    try:
        first = pq.ParquetFile(files[0]).read_row_group(0, columns=[column]).slice(0, 1).column(0)
    except Exception:  # noqa: BLE001 - conform_file names the problem
        return None
    listed = (
        pa.types.is_list(first.type) or pa.types.is_large_list(first.type) or pa.types.is_fixed_size_list(first.type)
    )
    if len(first) == 0 or not listed:
        return None
    return int(pc.list_value_length(first.combine_chunks())[0].as_py() or 0) or None


def is_imported(manifest: Mapping[str, Any]) -> bool:
    return manifest.get("source", {}).get("kind") == SOURCE


def store_copy(folder: str | Path) -> dict[str, Any] | None:
    """The manifest of ``folder`` if it is the store's copy of a brought dataset (what a checkpoint
    records, and ``jobs/evaluate.py`` deploys from), else None (a folder of your own Parquet files,
    whatever else it holds)."""
    file = Path(folder) / MANIFEST
    try:
        raw = json.loads(file.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(raw, dict) or not is_imported(raw) or "hash" not in raw:
        return None
    return read_manifest(folder)


def context_behavior(
    task_id: np.ndarray, quality: np.ndarray, context_return: np.ndarray, test_ids: Sequence[int]
) -> dict[str, np.ndarray]:
    """A brought dataset's behavior line: per quality, each held-out task's mean ``context_return``
    (the return of the contexts' own trajectories; there is no calibrated behavior to roll out)."""
    out = {}
    for q in dict.fromkeys(quality.tolist()):
        vals = []
        for t in test_ids:
            m = (task_id == t) & (quality == q)
            vals.append(float(context_return[m].mean()) if m.any() else float("nan"))
        out[str(q)] = np.asarray(vals)
    return out
