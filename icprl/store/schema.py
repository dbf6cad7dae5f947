"""Arrow schemas of the context datasets, and their version.

Every array column is a (nested) *fixed-size list*, so any Parquet reader (``pyarrow.parquet.read_table``
alone) gets the shapes back without Ray's tensor extension type. One row is one context.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

SCHEMA_VERSION = 2
TABLES = ("iprl", "dpt")
"""``iprl``: per-step action pairs with preference labels; ``dpt``: behavior trajectories with rewards."""


@dataclass(frozen=True)
class Dims:
    """The shapes a schema is built from (taken from the environment, never hard-coded)."""

    horizon: int
    n_queries: int
    obs_dim: int
    task_dim: int
    act_dim: int = 0
    """0 for a discrete action (stored as one int16 index), else the continuous action's size."""


def _action(d: Dims) -> pa.DataType:
    return pa.int16() if d.act_dim == 0 else pa.list_(pa.float32(), d.act_dim)


def schema(table: str, d: Dims) -> pa.Schema:
    """The Arrow schema of ``table`` (one of :data:`TABLES`)."""
    obs_seq = pa.list_(pa.list_(pa.float32(), d.obs_dim), d.horizon)
    act_seq = pa.list_(_action(d), d.horizon)
    common = [
        pa.field("split", pa.string()),
        pa.field("task_id", pa.int32()),
        pa.field("task", pa.list_(pa.float32(), d.task_dim)),
        pa.field("context_idx", pa.int32()),
        pa.field("quality", pa.string()),
        pa.field("p", pa.float32()),
        pa.field("obs", obs_seq),
        pa.field("next_obs", obs_seq),
        pa.field("query_obs", pa.list_(pa.list_(pa.float32(), d.obs_dim), d.n_queries)),
        pa.field("query_action", pa.list_(_action(d), d.n_queries)),
        pa.field("context_return", pa.float32()),
    ]
    if table == "iprl":
        extra = [
            pa.field("action_a", act_seq),
            pa.field("action_b", act_seq),
            pa.field("label", pa.list_(pa.float32(), d.horizon)),
        ]
    elif table == "dpt":
        extra = [pa.field("action", act_seq), pa.field("reward", pa.list_(pa.float32(), d.horizon))]
    else:
        raise ValueError(f"unknown table {table!r}; expected one of {TABLES}")
    return pa.schema(common + extra)


CLEAN_LABEL = "clean_label"
"""A generated table's extra column: the noiseless label of each pair (1 / 0 / 0.5 where the utilities are
equal), beside the teacher's ``label``. Learners never read it (it is not in any table's schema); the
dataset's manifest measures each teacher against it (``label_stats``)."""


def with_clean_labels(tab: pa.Table, clean: np.ndarray) -> pa.Table:
    """``tab`` with the :data:`CLEAN_LABEL` column (``(N,)`` or ``(N, H)`` float32) appended."""
    c = np.asarray(clean, np.float32)
    typ = pa.float32() if c.ndim == 1 else pa.list_(pa.float32(), c.shape[1])
    return tab.append_column(pa.field(CLEAN_LABEL, typ), pa.chunked_array([_array(c, typ, CLEAN_LABEL)]))


def to_arrow(columns: Mapping[str, np.ndarray], sch: pa.Schema) -> pa.Table:
    """Build a table of ``sch`` from numpy arrays shaped like the nested fixed-size lists."""
    arrays = []
    for f in sch:
        if f.name not in columns:
            raise KeyError(f"generator produced no column {f.name!r}")
        arrays.append(_array(np.asarray(columns[f.name]), f.type, f.name))
    return pa.Table.from_arrays(arrays, schema=sch)


def _array(x: np.ndarray, typ: pa.DataType, name: str) -> pa.Array:
    if pa.types.is_fixed_size_list(typ):
        if x.ndim < 2 or x.shape[1] != typ.list_size:
            raise ValueError(f"column {name!r}: shape {x.shape} does not fit {typ}")
        flat = x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])
        return pa.FixedSizeListArray.from_arrays(_array(flat, typ.value_type, name), typ.list_size)
    return pa.array(x, type=typ)


def column_numpy(table: pa.Table, name: str) -> np.ndarray:
    """A column as a numpy array of shape ``(rows, *list sizes)``."""
    col = table.column(name).combine_chunks()
    shape = [len(col)]
    typ = col.type
    while pa.types.is_fixed_size_list(typ):
        shape.append(typ.list_size)
        col = col.flatten()
        typ = typ.value_type
    return col.to_numpy(zero_copy_only=False).reshape(shape)
