"""Dueling-bandit context datasets (appendix K.1): sequences of H comparisons (a, a', y).

Kinds: ``uniform`` (random distinct pairs: the pretraining data), ``dirichlet`` (both arms from a
behavior policy w ~ Dirichlet(1)), ``dts`` (the comparisons Double Thompson Sampling makes online).
Pure generators; :mod:`icprl.distributed` runs them on Ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from icprl.baselines.dts import DoubleThompsonSampling
from icprl.data import schema
from icprl.envs import dueling_bandit as db

KINDS = ("uniform", "dirichlet", "dts")


def bandit_schema(horizon: int, dim: int) -> pa.Schema:
    seq = lambda t: pa.list_(t, horizon)  # noqa: E731
    return pa.schema(
        [
            pa.field("split", pa.string()),
            pa.field("task_id", pa.int32()),
            pa.field("task", pa.list_(pa.float32(), dim)),
            pa.field("context_idx", pa.int32()),
            pa.field("kind", pa.string()),
            pa.field("first", seq(pa.int16())),
            pa.field("second", seq(pa.int16())),
            pa.field("label", seq(pa.int8())),
            pa.field("optimal_arm", pa.int16()),
        ]
    )


@dataclass(frozen=True)
class BanditShard:
    split: str
    kind: str
    task_ids: tuple[int, ...]
    seed: tuple[int, ...]


def dts_contexts(r: np.ndarray, horizon: int, alpha: float, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Run DTS online on each problem (rows of r ``(n, K)``) and record its H comparisons."""
    n, k = r.shape
    first = np.empty((n, horizon), np.int64)
    second = np.empty((n, horizon), np.int64)
    label = np.empty((n, horizon), np.int8)
    for i in range(n):
        dts = DoubleThompsonSampling(k, alpha, seed=int(rng.integers(2**31)))
        for h in range(horizon):
            a, b = dts.select_pair()
            y = db.duel(r[i : i + 1], np.array([a]), np.array([b]), rng)[0]
            dts.update(a, b, bool(y))
            first[i, h], second[i, h], label[i, h] = a, b, y
    return first, second, label


def generate(
    kind: str, thetas: np.ndarray, phi: np.ndarray, horizon: int, dts_alpha: float, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Contexts of one kind, one per problem in ``thetas`` ``(n, d)``."""
    r = db.arm_rewards(thetas, phi)  # (n, K)
    n, k = r.shape
    if kind == "dts":
        first, second, label = dts_contexts(r, horizon, dts_alpha, rng)
    else:
        pairs = db.uniform_pairs if kind == "uniform" else db.dirichlet_pairs
        if kind not in ("uniform", "dirichlet"):
            raise ValueError(f"unknown context kind {kind!r}; expected one of {KINDS}")
        first, second = pairs(n, horizon, k, rng)
        rows = np.repeat(np.arange(n), horizon)
        label = db.duel(r[rows], first.ravel(), second.ravel(), rng).reshape(n, horizon)
    return {"first": first, "second": second, "label": label, "optimal_arm": r.argmax(1)}


def shard_table(shard: BanditShard, thetas: np.ndarray, phi: np.ndarray, horizon: int, dts_alpha: float) -> pa.Table:
    rng = np.random.default_rng(np.random.SeedSequence(list(shard.seed)))
    ids = np.asarray(shard.task_ids, np.int64)
    cols = generate(shard.kind, thetas[ids], phi, horizon, dts_alpha, rng)
    n = len(ids)
    cols.update(
        split=np.full(n, shard.split),
        task_id=ids.astype(np.int32),
        task=thetas[ids].astype(np.float32),
        context_idx=np.zeros(n, np.int32),
        kind=np.full(n, shard.kind),
    )
    return schema.to_arrow(cols, bandit_schema(horizon, thetas.shape[1]))
