"""Parquet -> typed torch batches. The hidden task (goal) and true returns are *not* loaded into
:class:`ContextBatch`; models never see them."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch

from icprl.store import columns, io, schema


class ContextBatch(NamedTuple):
    """Contexts of one table. Shapes: obs/next_obs ``(B, H, obs_dim)``, actions/label/reward
    ``(B, H)``, query_obs ``(B, Q, obs_dim)``, query_action ``(B, Q)``; unused fields are None."""

    obs: torch.Tensor
    next_obs: torch.Tensor
    query_obs: torch.Tensor
    query_action: torch.Tensor
    action_a: torch.Tensor | None = None
    action_b: torch.Tensor | None = None
    label: torch.Tensor | None = None
    action: torch.Tensor | None = None
    reward: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.obs.shape[0]

    def select(self, idx: torch.Tensor | slice) -> ContextBatch:
        """The contexts at ``idx`` (rows of every field)."""
        return select_rows(self, idx)

    def to(self, device: torch.device) -> ContextBatch:
        return to_device(self, device)


def kept_steps(label: torch.Tensor | None) -> torch.Tensor | None:
    """``(B, H)`` True where the teacher labelled the pair (a skipped pair's label is NaN), or None where
    every pair is labelled (the models then take their unmasked path)."""
    if label is None or not label.is_floating_point():
        return None
    skipped = torch.isnan(label)
    return ~skipped if bool(skipped.any()) else None


def soft_labels(label: torch.Tensor) -> torch.Tensor:
    """Labels as the models read them: 1 / 0 / 0.5 (a tie), skipped pairs' NaN as 0.5 (they are masked)."""
    return torch.nan_to_num(label.float(), nan=0.5)


B = TypeVar("B", bound=tuple)


def select_rows(batch: B, idx: torch.Tensor | slice) -> B:
    """Rows ``idx`` of every tensor field of a NamedTuple batch (None fields stay None); a dataset
    that builds its rows on demand says how with a ``take(idx)`` method."""
    take = getattr(batch, "take", None)
    if take is not None:
        return take(idx)
    fields: list[Any] = [None if t is None else t[idx] for t in batch]
    return type(batch)(*fields)


def to_device(batch: B, device: torch.device) -> B:
    fields: list[Any] = [None if t is None else t.to(device) for t in batch]
    return type(batch)(*fields)


class ContextMeta(NamedTuple):
    """Row bookkeeping that stays outside the model: which task, quality and true return."""

    task_id: np.ndarray
    quality: np.ndarray
    context_return: np.ndarray


_FIELDS = {
    "iprl": ("action_a", "action_b", "label"),
    "dpt": ("action", "reward"),
}


def load(path: str | Path, table: str, split: str) -> tuple[ContextBatch, ContextMeta]:
    """Load every context of ``split`` from ``table`` of the dataset at ``path`` (CPU tensors)."""
    tab = io.read_table(path, table, split)
    if tab.num_rows == 0:
        raise io.DatasetError(f"{path}/{table}: no rows for split {split!r}")

    def col(name: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.from_numpy(np.array(schema.column_numpy(tab, name))).to(dtype)

    discrete = io.dims_of(io.read_manifest(path)).act_dim == 0
    act = torch.long if discrete else torch.float32
    extra = {}
    for name in _FIELDS[table]:
        extra[name] = col(name, torch.float32 if name in ("reward", "label") else act)
    batch = ContextBatch(
        obs=col("obs", torch.float32),
        next_obs=col("next_obs", torch.float32),
        query_obs=col("query_obs", torch.float32),
        query_action=col("query_action", act),
        **extra,
    )
    meta = ContextMeta(
        task_id=schema.column_numpy(tab, "task_id"),
        quality=schema.column_numpy(tab, "quality").astype(str),
        context_return=schema.column_numpy(tab, "context_return"),
    )
    return batch, meta


def open_split(path: str | Path, table: str, split: str) -> ContextBatch:
    """The contexts of ``split`` as on-disk :class:`~icprl.store.columns.Column` fields (indexed like
    tensors, read a batch at a time): what a Train worker pretrains on, however large the table.
    The rows and values are :func:`load`'s."""
    dims = io.dims_of(io.read_manifest(path))
    act = np.int64 if dims.act_dim == 0 else np.float32
    fields: dict[str, Any] = {"obs": np.float32, "next_obs": np.float32, "query_obs": np.float32, "query_action": act}
    for name in _FIELDS[table]:
        fields[name] = np.float32 if name in ("reward", "label") else act
    cols = columns.open_split(path, table, split, schema.schema(table, dims), fields)
    return ContextBatch(**cols)  # type: ignore[arg-type]
