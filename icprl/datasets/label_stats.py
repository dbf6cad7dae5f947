"""What each teacher did, measured on a written dataset: its labels against the noiseless ones.

Generated tables carry the noiseless label of every pair (:data:`icprl.store.schema.CLEAN_LABEL`) beside
the teacher's; the manifest's ``label_stats`` gives per table and split the flip rate, the tie and skip
fractions (:func:`icprl.tasks.teachers.label_stats`), so a reader checks ``mistake(0.2)`` flips about 20 %
more labels than the clean teacher does."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from icprl.store import schema, storage
from icprl.tasks.teachers import label_counts, stats_of_counts


def table_stats(files: Iterable[str | Path]) -> dict[str, dict[str, float]]:
    """Per split, the label statistics of a table's Parquet files (empty where it has no clean labels),
    summed file by file as counts (no table is held whole)."""
    by_split: dict[str, dict[str, int]] = {}
    for f in files:
        fs, path = storage.filesystem(str(f))
        file = pq.ParquetFile(path, filesystem=fs)
        if schema.CLEAN_LABEL not in file.schema_arrow.names:
            return {}
        t = file.read(columns=["split", "label", schema.CLEAN_LABEL])
        splits = t.column("split").to_numpy(zero_copy_only=False)
        y, c = schema.column_numpy(t, "label"), schema.column_numpy(t, schema.CLEAN_LABEL)
        names = np.unique(splits)
        for s in names:
            rows = slice(None) if len(names) == 1 else splits == s
            counts = label_counts(y[rows], c[rows])
            total = by_split.setdefault(str(s), dict.fromkeys(counts, 0))
            for k, v in counts.items():
                total[k] += v
    return {s: stats_of_counts(n) for s, n in sorted(by_split.items())}


def dataset_stats(folder: str | Path, tables: Iterable[str]) -> dict[str, Any]:
    """``{table: {split: stats}}`` for the tables of a dataset folder that carry clean labels."""
    out = {}
    for t in tables:
        stats = table_stats(storage.files(storage.join(folder, t), ".parquet"))
        if stats:
            out[t] = stats
    return out
