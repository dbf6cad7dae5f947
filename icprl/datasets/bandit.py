"""Dueling-bandit context datasets (appendix K.1): sequences of H comparisons (a, a', y).

Kinds: ``uniform`` (random distinct pairs: the pretraining data), ``dirichlet`` (both arms from a
behavior policy w ~ Dirichlet(1)), ``dts`` (the comparisons Double Thompson Sampling makes online).
Pure generators; :mod:`icprl.distributed` runs them on Ray.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import torch

from icprl.behavior.dts import DoubleThompsonSampling
from icprl.config import BanditConfig, config_hash, to_dict
from icprl.store import columns, io, schema
from icprl.tasks import dueling_bandit as db
from icprl.tasks.teachers import DEFAULT, PAPER, Scale, Teacher, clean_labels, pair, parse, record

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
            pa.field("label", seq(pa.float32())),
            pa.field("optimal_arm", pa.int16()),
        ]
    )


@dataclass(frozen=True)
class BanditShard:
    split: str
    kind: str
    task_ids: tuple[int, ...]
    seed: tuple[int, ...]
    teacher: str = DEFAULT
    """Who labels the shard's comparisons (``data.teacher``; ``eval.teacher`` for the held-out split)."""
    scale: Scale | None = None


def dts_contexts(
    r: np.ndarray, horizon: int, alpha: float, rng: np.random.Generator, teacher: Teacher = PAPER,
    scale: Scale | None = None,
) -> tuple[np.ndarray, ...]:  # fmt: skip
    """Run DTS online on each problem (rows of r ``(n, K)``) and record its H comparisons, labelled by
    ``teacher`` (DTS learns from the same labels)."""
    n, k = r.shape
    first = np.empty((n, horizon), np.int64)
    second = np.empty((n, horizon), np.int64)
    label = np.empty((n, horizon), np.float32)
    for i in range(n):
        dts = DoubleThompsonSampling(k, alpha, seed=int(rng.integers(2**31)))
        for h in range(horizon):
            a, b = dts.select_pair()
            y = db.duel(r[i : i + 1], np.array([a]), np.array([b]), rng, teacher, scale)[0]
            dts.update(a, b, float(y))
            first[i, h], second[i, h], label[i, h] = a, b, y
    return first, second, label


def generate(
    kind: str, thetas: np.ndarray, phi: np.ndarray, horizon: int, dts_alpha: float, rng: np.random.Generator,
    teacher: Teacher = PAPER, scale: Scale | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Contexts of one kind, one per problem in ``thetas`` ``(n, d)``, labelled by ``teacher``."""
    r = db.arm_rewards(thetas, phi)  # (n, K)
    n, k = r.shape
    if kind == "dts":
        first, second, label = dts_contexts(r, horizon, dts_alpha, rng, teacher, scale)
    else:
        pairs = db.uniform_pairs if kind == "uniform" else db.dirichlet_pairs
        if kind not in ("uniform", "dirichlet"):
            raise ValueError(f"unknown context kind {kind!r}; expected one of {KINDS}")
        first, second = pairs(n, horizon, k, rng)
        rows = np.repeat(np.arange(n), horizon)
        label = db.duel(r[rows], first.ravel(), second.ravel(), rng, teacher, scale).reshape(n, horizon)
    rows = np.arange(n)[:, None]
    clean = clean_labels(r[rows, first], r[rows, second])
    return {"first": first, "second": second, "label": label, "clean_label": clean, "optimal_arm": r.argmax(1)}


def shard_table(shard: BanditShard, thetas: np.ndarray, phi: np.ndarray, horizon: int, dts_alpha: float) -> pa.Table:
    rng = np.random.default_rng(np.random.SeedSequence(list(shard.seed)))
    ids = np.asarray(shard.task_ids, np.int64)
    cols = generate(shard.kind, thetas[ids], phi, horizon, dts_alpha, rng, parse(shard.teacher), shard.scale)
    n = len(ids)
    cols.update(
        split=np.full(n, shard.split),
        task_id=ids.astype(np.int32),
        task=thetas[ids].astype(np.float32),
        context_idx=np.zeros(n, np.int32),
        kind=np.full(n, shard.kind),
    )
    return schema.with_clean_labels(schema.to_arrow(cols, bandit_schema(horizon, thetas.shape[1])), cols["clean_label"])


# --------------------------------------------------------------- the dueling-bandit dataset
class BanditBatch(NamedTuple):
    """Comparison contexts: arms ``(B, H)`` long, labels ``(B, H)`` float, optimal arm ``(B,)``."""

    first: torch.Tensor
    second: torch.Tensor
    label: torch.Tensor
    optimal_arm: torch.Tensor

    def __len__(self) -> int:
        return self.first.shape[0]


@dataclass(frozen=True)
class BanditPlan:
    digest: str
    cfg: BanditConfig
    phi: np.ndarray
    thetas: np.ndarray
    """Every problem's theta ``(n_train + n_val + n_test, d)``; ids index it."""
    splits: dict[str, list[int]]
    shards: tuple[BanditShard, ...]
    teachers: dict[str, Any]

    def table(self, shard: BanditShard) -> Any:
        return shard_table(shard, self.thetas, self.phi, self.cfg.horizon, self.cfg.dts_alpha)

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "hash": self.digest,
            "study": "dueling_bandit",
            "bandit": to_dict(self.cfg),
            "seeds": {"feature": self.cfg.feature_seed, "problem": self.cfg.problem_seed, "data": self.cfg.data_seed},
            "splits": self.splits,
            "teachers": self.teachers,
            "row_counts": row_counts,
            "phi": self.phi.tolist(),
            "generation_seconds": round(seconds, 2),
        }


def utility_scale(thetas: np.ndarray, phi: np.ndarray, seed: int, pairs: int = 20_000) -> Scale:
    """The pretraining comparisons' utility scale (arm rewards of uniform distinct pairs), measured on
    ``pairs`` of them, seeded apart from every shard."""
    rng = np.random.default_rng([seed, 424242])
    r = db.arm_rewards(thetas, phi)
    n = rng.integers(0, len(r), pairs)
    first, second = db.uniform_pairs(1, pairs, phi.shape[0], rng)
    return Scale.of(r[n, first[0]], r[n, second[0]])


def plan(cfg: BanditConfig, pretrain_teacher: str = DEFAULT, deploy_teacher: str = "") -> BanditPlan:
    """Problems, splits and shards; pretraining comparisons labelled by ``pretrain_teacher``, held-out
    ones by ``deploy_teacher`` (empty: the same)."""
    t_pre, t_dep = pair(pretrain_teacher, deploy_teacher, "iprl")
    phi = db.arm_features(cfg.n_arms, cfg.dim, cfg.feature_seed)
    pre = db.problems(cfg.n_train + cfg.n_val, cfg.dim, cfg.problem_seed, stream=0)
    held = db.problems(cfg.n_test, cfg.dim, cfg.problem_seed, stream=1)
    thetas = np.concatenate([pre, held])
    ids = np.arange(len(thetas))
    splits = {
        "train": ids[: cfg.n_train].tolist(),
        "val": ids[cfg.n_train : cfg.n_train + cfg.n_val].tolist(),
        "test": ids[cfg.n_train + cfg.n_val :].tolist(),
    }
    shards = []
    jobs = [("train", "uniform"), ("val", "uniform")] + [("test", k) for k in KINDS]
    for j, (split, kind) in enumerate(jobs):
        for c, chunk in enumerate(np.array_split(np.asarray(splits[split]), cfg.n_shards)):
            if len(chunk):
                shards.append(BanditShard(split, kind, tuple(int(i) for i in chunk), (cfg.data_seed, j, c)))
    needs = t_pre.needs_scale or t_dep.needs_scale
    scale = utility_scale(thetas[splits["train"]], phi, cfg.data_seed) if needs else None
    shards = [dataclasses.replace(s, teacher=(t_dep if s.split == "test" else t_pre).name, scale=scale) for s in shards]
    teach = () if t_pre.is_default and t_dep.is_default else ({"teachers": [t_pre.name, t_dep.name]},)
    digest = config_hash(cfg, {"schema_version": schema.SCHEMA_VERSION, "table": "bandit"}, *teach)
    return BanditPlan(digest, cfg, phi, thetas, splits, tuple(shards), record(t_pre, t_dep, scale))


def load(path: str | Path, split: str, kind: str | None = None) -> tuple[BanditBatch, np.ndarray, np.ndarray]:
    """Contexts of a split (and kind), the problems' thetas ``(B, d)`` and the features ``(K, d)``."""
    manifest = io.read_manifest(path)
    bc = manifest["bandit"]
    tab = io.read_table(path, "bandit", split, expected=bandit_schema(bc["horizon"], bc["dim"]))
    if kind is not None:
        tab = tab.filter(tab.column("kind").to_numpy(zero_copy_only=False) == kind)
    col = lambda n: torch.from_numpy(np.array(schema.column_numpy(tab, n)))  # noqa: E731
    batch = BanditBatch(col("first").long(), col("second").long(), col("label").float(), col("optimal_arm").long())
    return batch, schema.column_numpy(tab, "task").astype(np.float64), np.asarray(manifest["phi"])


def kinds_of(path: str | Path) -> tuple[str, ...]:
    """The context kinds of the held-out split: :data:`KINDS` for a generated dataset, the ``kind``
    values of its test rows for a brought one (``manifest["kinds"]``)."""
    return tuple(io.read_manifest(path).get("kinds", KINDS))


def open_split(path: str | Path, split: str) -> BanditBatch:
    """:func:`load`'s contexts of a pretraining split as on-disk columns (read a batch at a time)."""
    bc = io.read_manifest(path)["bandit"]
    dt = {"first": np.int64, "second": np.int64, "label": np.float32, "optimal_arm": np.int64}
    cols = columns.open_split(path, "bandit", split, bandit_schema(bc["horizon"], bc["dim"]), dt)
    return BanditBatch(**cols)  # type: ignore[arg-type]
