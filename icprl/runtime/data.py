"""Datasets through Ray Data: a study's :class:`~icprl.studies.base.DataPlan`, one generation task
per shard, written as Parquet and committed atomically (:mod:`icprl.store.io`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import ray

from icprl.datasets import label_stats
from icprl.runtime.cluster import cluster_cpus
from icprl.store import io, storage
from icprl.studies.base import DataPlan


def build_tables(
    digest: str,
    root: str | Path,
    tables: dict[str, list[Any]],
    make_table: Callable[[Any], pa.Table],
    manifest: Callable[[dict[str, int], float], dict[str, Any]],
    workers: int = 2,
) -> str:
    """Generate each table's shards with Ray Data (one block per shard), write them as Parquet and
    commit the dataset atomically; return its ref (:mod:`icprl.store.storage`). A complete dataset of the
    same hash is reused as is. On an object store the write tasks upload their shards themselves."""

    # Each task asks for its share of the CPUs, so at most ``workers`` run at once, and one task more than
    # that is submitted: it waits in Ray's own queue and starts the moment a CPU frees. Submitted only
    # when a task ended, it waited on Ray Data's executor in the driver: 0.34-0.37 s between two shards
    # of a worker with both CPUs generating, 0.23 s with the task queued (docs/results.md)
    task_cpus = max(1.0, cluster_cpus() / workers)

    def write(tmp: Path | str) -> dict[str, int]:
        counts: dict[str, int] = {}
        # Ray Data reserves half of the CPUs for each operator by default; with 2 CPUs that left the
        # generator one task at a time while the cheap Parquet writer held the other CPU idle
        ray.data.DataContext.get_current().op_resource_reservation_enabled = False
        for table, specs in tables.items():

            def generate(batch: pa.Table, specs: list[Any] = specs) -> pa.Table:
                return pa.concat_tables([make_table(specs[i]) for i in batch.column("shard").to_pylist()])

            shards = ray.data.from_items([{"shard": i} for i in range(len(specs))], override_num_blocks=len(specs))
            pool = max(1, min(workers + 1, len(specs)))  # a pool larger than the shards draws Ray Data's warning
            rows = shards.map_batches(
                generate,
                batch_size=1,
                batch_format="pyarrow",
                num_cpus=task_cpus,
                compute=ray.data.TaskPoolStrategy(size=pool),
            )
            # the same pool size and CPUs as the generator's, so Ray Data fuses the two: each shard is
            # written by the task that made it, without a trip through the object store to a writer
            rows.write_parquet(storage.join(tmp, table), concurrency=pool, ray_remote_args={"num_cpus": task_cpus})
            counts[table] = 0
            for f in storage.files(storage.join(tmp, table), ".parquet"):
                fs, path = storage.filesystem(f)
                counts[table] += pq.read_metadata(path, filesystem=fs).num_rows
        stats.update(label_stats.dataset_stats(tmp, tables))
        return counts

    stats: dict[str, Any] = {}
    return str(io.write_atomically(root, digest, write, with_label_stats(manifest, stats), remote_staging=True))


def with_label_stats(
    manifest: Callable[[dict[str, int], float], dict[str, Any]], stats: dict[str, Any]
) -> Callable[[dict[str, int], float], dict[str, Any]]:
    """The manifest with the written tables' label statistics (filled by the write) under ``label_stats``."""
    return lambda counts, seconds: {**manifest(counts, seconds), **({"label_stats": stats} if stats else {})}


def build(plan: DataPlan, store: str) -> str:
    """The dataset of ``plan`` under ``<store>/datasets`` (reused when complete)."""
    return build_at(plan, storage.join(storage.root(store), "datasets"))


def build_at(plan: DataPlan, root: str | Path, workers: int | None = None) -> str:
    """The dataset of ``plan`` under ``root``; ``workers`` generation tasks at a time (default: one
    per cluster CPU)."""
    tables = {t: list(specs) for t, specs in plan.tables.items()}
    return build_tables(plan.digest, root, tables, plan.make_table, plan.manifest, workers or cluster_cpus())
