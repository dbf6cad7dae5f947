"""Planning a context dataset: task split, calibration, shard specs and the manifest (pure).

:func:`icprl.distributed.build_dataset` executes a plan on Ray; :func:`write_local` executes the same
plan in-process (used by unit tests and as the reference the Ray path must agree with).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import icprl
from icprl.behavior import darkroom as beh
from icprl.config import QUALITIES, DataConfig, EnvConfig, config_hash, to_dict
from icprl.datasets import collect, label_stats
from icprl.store import io, schema
from icprl.tasks import registry, teachers


@dataclass(frozen=True)
class DatasetPlan:
    digest: str
    env: EnvConfig
    data: DataConfig
    dims: schema.Dims
    specs: tuple[collect.ShardSpec, ...]
    calibration: tuple[beh.Calibration, ...]
    splits: dict[str, list[int]]
    """Task ids per split (``train`` / ``val`` are pretraining tasks; ``test`` held out)."""
    goals: np.ndarray
    """Goal of every task id, ``(n_tasks, 2)``."""
    teachers: dict[str, Any]
    """The manifest's ``teachers``: who labelled pretraining and deployment pairs, and the scale."""

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "hash": self.digest,
            "env": to_dict(self.env),
            "data": to_dict(self.data),
            "dims": to_dict(self.dims),
            "seeds": {"data": self.data.seed, "split": self.env.split_seed},
            "splits": self.splits,
            "goals": self.goals.tolist(),
            "calibration": {
                q: c._asdict()
                | {
                    "optimal_return_train": float(
                        registry.get(self.env.name).optimal_return(self.goals[self.splits["train"]], self.env).mean()
                    )
                }
                for q, c in zip(QUALITIES, self.calibration, strict=True)
            },
            "teachers": self.teachers,
            "row_counts": row_counts,
            "generation_seconds": round(seconds, 2),
            "code_version": icprl.__version__,
            "python": platform.python_version(),
            "created_unix": int(time.time()),
        }


def split_goals(env: EnvConfig, data: DataConfig) -> dict[str, int]:
    """How many goals each split has (the split of :func:`plan`, without calibrating anything)."""
    n_train = env.n_tasks - env.n_test_tasks
    n_val = max(1, int(round(data.val_fraction * n_train)))
    return {"train": n_train - n_val, "val": n_val, "test": env.n_test_tasks}


def split_rows(env: EnvConfig, data: DataConfig, per_task: int, per_test_quality: int | None = None) -> dict[str, int]:
    """Rows per split of a DarkRoom table with ``per_task`` rows per pretraining goal and
    ``per_test_quality`` (default ``data.eval_contexts_per_task``) per held-out goal and quality."""
    n = split_goals(env, data)
    test = per_test_quality if per_test_quality is not None else data.eval_contexts_per_task
    return {"train": n["train"] * per_task, "val": n["val"] * per_task, "test": n["test"] * len(QUALITIES) * test}


def plan(env: EnvConfig, data: DataConfig, eval_teacher: str = "") -> DatasetPlan:
    """Split tasks, calibrate the behavior mixtures on the *pretraining* goals, and cut shards. The
    pretraining splits' pairs are labelled by ``data.teacher``, the held-out split's by ``eval_teacher``
    (empty: the same); the digest names both."""
    pre, dep = teachers.pair(data.teacher, eval_teacher, "iprl")
    family = registry.get(env.name)
    if family.name != "darkroom":
        raise ValueError(f"context datasets for env {env.name!r} are not implemented yet")
    train_goals, test_goals = family.split(env)
    goals = np.concatenate([train_goals, test_goals])
    n_train = len(train_goals)
    n_val = max(1, int(round(data.val_fraction * n_train)))
    ids = np.arange(len(goals))
    splits = {
        "train": ids[: n_train - n_val].tolist(),
        "val": ids[n_train - n_val : n_train].tolist(),
        "test": ids[n_train:].tolist(),
    }
    calib = tuple(
        beh.calibrate(
            train_goals, t, env.horizon, env.size, env.start, data.calibration_episodes, seed=data.seed * 7919 + i
        )
        for i, t in enumerate(data.target_fractions)
    )
    scale = None
    if pre.needs_scale or dep.needs_scale:
        scale = collect.utility_scale(
            train_goals[: n_train - n_val], tuple(c.p for c in calib), env.horizon, env.size, env.start,
            data.bt_temperature, data.seed,
        )  # fmt: skip
    n_queries = data.queries_per_context or env.horizon + 1
    dims = schema.Dims(horizon=env.horizon, n_queries=n_queries, obs_dim=2, task_dim=2)
    specs = []
    for t_i, table in enumerate(schema.TABLES):
        for s_i, (split, task_ids) in enumerate(splits.items()):
            chunks = np.array_split(np.asarray(task_ids), min(data.n_shards, len(task_ids)))
            for c_i, chunk in enumerate(chunks):
                specs.append(
                    collect.ShardSpec(
                        table=table,
                        split=split,
                        task_ids=tuple(int(i) for i in chunk),
                        goals=tuple((int(g[0]), int(g[1])) for g in goals[chunk]),
                        qualities=QUALITIES,
                        ps=tuple(c.p for c in calib),
                        contexts_per_quality=data.eval_contexts_per_task if split == "test" else data.contexts_per_task,
                        seed=(data.seed, t_i, s_i, c_i),
                        teacher=(dep if split == "test" else pre).name,
                        scale=scale,
                        online_share=data.online_share,
                    )
                )
    digest = config_hash(env, data, {"schema_version": schema.SCHEMA_VERSION}, *teachers.deploy_key(pre, dep))
    return DatasetPlan(digest, env, data, dims, tuple(specs), calib, splits, goals, teachers.record(pre, dep, scale))


def run_spec(p: DatasetPlan, spec: collect.ShardSpec):
    return collect.generate_shard(spec, p.env.horizon, p.env.size, p.env.start, p.data.bt_temperature, p.dims.n_queries)


def write_tables_local(
    digest: str,
    root: str | Path,
    tables: dict[str, list[Any]],
    make_table: Callable[[Any], pa.Table],
    manifest: Callable[[dict[str, int], float], dict[str, Any]],
) -> Path:
    """Generate and commit a dataset in this process (no Ray): one Parquet file per shard. Reuses a
    complete dataset of the same hash. :func:`icprl.distributed.build_tables` is the Ray version."""

    def write(tmp: Path) -> dict[str, int]:
        counts: dict[str, int] = {}
        for table, specs in tables.items():
            (tmp / table).mkdir()
            for i, spec in enumerate(specs):
                tab = make_table(spec)
                pq.write_table(tab, tmp / table / f"part-{i:05d}.parquet")
                counts[table] = counts.get(table, 0) + tab.num_rows
        stats.update(label_stats.dataset_stats(tmp, tables))
        return counts

    stats: dict[str, Any] = {}

    def full(counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {**manifest(counts, seconds), **({"label_stats": stats} if stats else {})}

    return io.write_atomically(root, digest, write, full)


def write_local(p: DatasetPlan, root: str | Path) -> Path:
    """The DarkRoom dataset of ``p``, generated in this process."""
    tables = {t: [s for s in p.specs if s.table == t] for t in schema.TABLES}
    return write_tables_local(p.digest, root, tables, lambda spec: run_spec(p, spec), p.manifest)
