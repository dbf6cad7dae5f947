"""DarkRoom T-PRL contexts (appendix F): pairs of rollouts of one calibrated mixture, labelled by
Bradley-Terry on their true returns (eq. 4). Table ``tprl``, one row per pair.

Each row also holds a third rollout of the same mixture (the *behavior trajectory* that ICRG labels
with its reward estimator at deployment, Algorithm 2) and query states with optimal actions (DP²T).
True per-step rewards are stored for the metrics (``reward_pearson``) and are never model input.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import torch

from icprl.behavior import darkroom as beh
from icprl.config import QUALITIES, ExperimentConfig, config_hash
from icprl.datasets import build, collect
from icprl.datasets.pairs import PairBatch, same_task_partners
from icprl.store import columns, io, schema
from icprl.tasks import teachers

TABLE = "tprl"
TRAJS = ("1", "2", "3")
"""Trajectory 1 and 2 form the pair; 3 is the behavior trajectory."""


def tprl_schema(horizon: int, n_queries: int) -> pa.Schema:
    cell_seq = pa.list_(pa.list_(pa.float32(), 2), horizon)
    fields = [
        pa.field("split", pa.string()),
        pa.field("task_id", pa.int32()),
        pa.field("task", pa.list_(pa.float32(), 2)),
        pa.field("context_idx", pa.int32()),
        pa.field("quality", pa.string()),
        pa.field("p", pa.float32()),
        pa.field("label", pa.int8()),
        pa.field("query_obs", pa.list_(pa.list_(pa.float32(), 2), n_queries)),
        pa.field("query_action", pa.list_(pa.int16(), n_queries)),
    ]
    for k in TRAJS:
        fields += [
            pa.field(f"obs_{k}", cell_seq),
            pa.field(f"action_{k}", pa.list_(pa.int16(), horizon)),
            pa.field(f"next_obs_{k}", cell_seq),
            pa.field(f"reward_{k}", pa.list_(pa.float32(), horizon)),
            pa.field(f"return_{k}", pa.float32()),
        ]
    return pa.schema(fields)


@dataclass(frozen=True)
class TPRLShard:
    split: str
    task_ids: tuple[int, ...]
    goals: tuple[tuple[int, int], ...]
    qualities: tuple[str, ...]
    ps: tuple[float, ...]
    pairs: int
    """Pairs per task (train / val: qualities cycle) or per (task, quality) (test)."""
    seed: tuple[int, ...]
    teacher: str = teachers.DEFAULT
    """Who labels the shard's pairs (``data.teacher``; ``eval.teacher`` for the held-out split)."""


def generate(spec: TPRLShard, horizon: int, size: int, start: str, temperature: float, n_queries: int) -> pa.Table:
    rng = np.random.default_rng(np.random.SeedSequence(list(spec.seed)))
    n_q = len(spec.qualities)
    per_task = spec.pairs * (n_q if spec.split == "test" else 1)
    ctx = np.tile(np.arange(per_task), len(spec.task_ids))
    goals = np.repeat(np.asarray(spec.goals, np.int64).reshape(-1, 2), per_task, axis=0)
    q_idx = ctx // spec.pairs if spec.split == "test" else ctx % n_q
    p = np.asarray(spec.ps, np.float64)[q_idx]
    n = len(goals)
    cols: dict[str, np.ndarray] = {}
    for k in TRAJS:
        ro = beh.rollout_mixed(goals, p, horizon, size, start, rng)
        cols[f"obs_{k}"] = ro.states.astype(np.float32)
        cols[f"action_{k}"] = ro.actions.astype(np.int16)
        cols[f"next_obs_{k}"] = ro.next_states.astype(np.float32)
        cols[f"reward_{k}"] = ro.rewards.astype(np.float32)
        cols[f"return_{k}"] = ro.rewards.sum(1).astype(np.float32)
    teacher = teachers.parse(spec.teacher)
    u1, u2 = (teacher.utility(cols[f"reward_{k}"]) for k in (1, 2))  # the returns, or myopic's weighted sums
    cols["label"] = teachers.labels(teacher, u1, u2, rng, temperature).astype(np.int8)  # 1: traj 1 preferred
    q = collect.queries(goals, n_queries, size, rng)
    cols["query_obs"] = q["query_obs"].astype(np.float32)
    cols["query_action"] = q["query_action"].astype(np.int16)
    cols.update(
        split=np.full(n, spec.split),
        task_id=np.repeat(np.asarray(spec.task_ids, np.int32), per_task),
        task=goals.astype(np.float32),
        context_idx=ctx.astype(np.int32),
        quality=np.asarray(spec.qualities)[q_idx],
        p=p.astype(np.float32),
    )
    clean = teachers.clean_labels(cols["return_1"], cols["return_2"])
    return schema.with_clean_labels(schema.to_arrow(cols, tprl_schema(horizon, n_queries)), clean)


# ------------------------------------------------------------------ the DarkRoom T-PRL dataset
@dataclass(frozen=True)
class TPRLPlan:
    digest: str
    base: build.DatasetPlan
    shards: tuple[TPRLShard, ...]
    data_fields: dict[str, Any]
    teachers: dict[str, Any]

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        """The I-PRL manifest's split, goals and calibration, plus the T-PRL data settings."""
        m = self.base.manifest(row_counts, seconds)
        m.update(hash=self.digest, study="darkroom_tprl", tprl=self.data_fields, teachers=self.teachers)
        return m


def plan(cfg: ExperimentConfig) -> tuple[TPRLPlan, Callable[[TPRLShard], Any]]:
    pre, dep = teachers.pair(cfg.data.teacher, cfg.eval.teacher, "tprl")
    # the split and the calibrated mixtures of the I-PRL study (its labels are not used here)
    base = build.plan(cfg.env, dataclasses.replace(cfg.data, teacher=teachers.DEFAULT))
    t = cfg.tprl
    ps = tuple(c.p for c in base.calibration)
    shards = []
    for s_i, (split, ids) in enumerate(base.splits.items()):
        for c_i, chunk in enumerate(np.array_split(np.asarray(ids), min(cfg.data.n_shards, len(ids)))):
            shards.append(
                TPRLShard(
                    split,
                    tuple(int(i) for i in chunk),
                    tuple((int(g[0]), int(g[1])) for g in base.goals[chunk]),
                    QUALITIES,
                    ps,
                    t.eval_pairs_per_task if split == "test" else t.pairs_per_task,
                    (cfg.data.seed, 7, s_i, c_i),
                    (dep if split == "test" else pre).name,
                )
            )
    data_fields = {
        "pairs": t.pairs_per_task,
        "eval_pairs": t.eval_pairs_per_task,
        "bt": t.bt_temperature,
        "queries": t.queries_per_context,
        "table": TABLE,
        "schema_version": schema.SCHEMA_VERSION,
    }
    digest = config_hash(cfg.env, cfg.data, data_fields, *teachers.deploy_key(pre, dep))
    p = TPRLPlan(digest, base, tuple(shards), data_fields, teachers.record(pre, dep, None))
    e = cfg.env

    def make(shard: TPRLShard) -> Any:
        return generate(shard, e.horizon, e.size, e.start, t.bt_temperature, t.queries_per_context)

    return p, make


class Meta(NamedTuple):
    task_id: np.ndarray
    quality: np.ndarray
    partner: np.ndarray
    """Index of another row of the same task (the next one, cyclically): the conditioning context."""
    context_return: np.ndarray


def load(path: str | Path, split: str) -> tuple[PairBatch, Meta]:
    manifest = io.read_manifest(path)
    expected = tprl_schema(manifest["env"]["horizon"], manifest["tprl"]["queries"])
    tab = io.read_table(path, TABLE, split, expected=expected)
    order = np.lexsort((schema.column_numpy(tab, "context_idx"), schema.column_numpy(tab, "task_id")))
    tab = tab.take(order)
    col = lambda n, dt=torch.float32: torch.from_numpy(np.array(schema.column_numpy(tab, n))).to(dt)  # noqa: E731
    fields = {}
    for name in PairBatch._fields:
        fields[name] = col(name, torch.long if name.startswith(("action", "query_action")) else torch.float32)
    batch = PairBatch(**fields)
    task_id = schema.column_numpy(tab, "task_id").astype(np.int64)
    partner = same_task_partners(task_id)
    ret = (schema.column_numpy(tab, "return_1") + schema.column_numpy(tab, "return_2")) / 2
    return batch, Meta(task_id, schema.column_numpy(tab, "quality").astype(str), partner, ret.astype(np.float64))


def open_split(path: str | Path, split: str) -> tuple[PairBatch, Meta]:
    """:func:`load`'s pairs as on-disk columns (read a batch at a time) and its bookkeeping in memory."""
    manifest = io.read_manifest(path)
    expected = tprl_schema(manifest["env"]["horizon"], manifest["tprl"]["queries"])
    dt = {n: np.int64 if n.startswith(("action", "query_action")) else np.float32 for n in PairBatch._fields}
    cols = columns.open_split(path, TABLE, split, expected, dt)
    small = columns.read_rows(path, TABLE, split, expected, ("task_id", "quality", "return_1", "return_2"))
    task_id = small["task_id"].astype(np.int64)
    ret = (small["return_1"] + small["return_2"]) / 2
    meta = Meta(task_id, small["quality"].astype(str), same_task_partners(task_id), ret.astype(np.float64))
    return PairBatch(**cols), meta  # type: ignore[arg-type]
