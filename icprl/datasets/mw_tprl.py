"""Meta-World reach T-PRL contexts (appendix F): pairs of rollouts of one SAC checkpoint, labelled by
Bradley-Terry on their true returns (eq. 4). Table ``mwtprl``, one row per pair.

Pretraining rows (train / validation tasks): both trajectories from the checkpoint at
``pair_fraction`` (50 % of the converged return). Held-out rows at quality q: from the checkpoint of
that quality. Every row also holds a third rollout of the same checkpoint (the *behavior trajectory*
ICRG labels with its reward estimator at deployment, Algorithm 2; its return is the behavior
policy's return) and query states from another row's behavior trajectory with the converged
expert's deterministic action (DP²T). True per-step rewards are stored for the metrics
(``reward_pearson``, returns) and are never model input.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import torch

from icprl.behavior.expert import Expert
from icprl.config import QUALITIES, ExperimentConfig, MetaWorldConfig, MWTPRLConfig, to_dict
from icprl.datasets import metaworld as mwdata
from icprl.datasets.metaworld import PRETRAIN, ExpertPlan, manifest_of, pretrain_chunks, tasks_and_split, trajectories
from icprl.datasets.pairs import PairBatch, same_task_partners
from icprl.store import columns, io, schema
from icprl.tasks import metaworld_reach as mw
from icprl.tasks import teachers

TABLE = "mwtprl"
TRAJS = ("1", "2", "3")
"""Trajectory 1 and 2 form the pair; 3 is the behavior trajectory."""


def mw_tprl_schema(horizon: int, n_queries: int, obs_dim: int, act_dim: int, task_dim: int = 6) -> pa.Schema:
    obs_seq = pa.list_(pa.list_(pa.float32(), obs_dim), horizon)
    act_seq = pa.list_(pa.list_(pa.float32(), act_dim), horizon)
    fields = [
        pa.field("split", pa.string()),
        pa.field("task_id", pa.int32()),
        pa.field("task", pa.list_(pa.float32(), task_dim)),
        pa.field("context_idx", pa.int32()),
        pa.field("quality", pa.string()),
        pa.field("fraction", pa.float32()),
        pa.field("label", pa.int8()),
        pa.field("query_obs", pa.list_(pa.list_(pa.float32(), obs_dim), n_queries)),
        pa.field("query_action", pa.list_(pa.list_(pa.float32(), act_dim), n_queries)),
    ]
    for k in TRAJS:
        fields += [
            pa.field(f"obs_{k}", obs_seq),
            pa.field(f"action_{k}", act_seq),
            pa.field(f"next_obs_{k}", obs_seq),
            pa.field(f"reward_{k}", pa.list_(pa.float32(), horizon)),
            pa.field(f"return_{k}", pa.float32()),
            pa.field(f"success_{k}", pa.float32()),
        ]
    return pa.schema(fields)


@dataclass(frozen=True)
class MWTPRLShard:
    split: str
    task_id: int
    quality: str
    """``mixed`` for pretraining rows (named as in the I-PRL table), else low / medium / high."""
    fraction: float
    """The checkpoint every trajectory of the shard comes from."""
    n_pairs: int
    seed: tuple[int, ...]
    teacher: str = teachers.DEFAULT
    """Who labels the shard's pairs (``data.teacher``; ``eval.teacher`` for the held-out split)."""


def shard_table(
    shard: MWTPRLShard, m: MetaWorldConfig, t: MWTPRLConfig, expert_path: str, task: np.ndarray, chunk: int = 32
) -> pa.Table:
    """Generate one shard's pairs (pure given the shard's seed and the expert on disk)."""
    torch.manual_seed(int(np.random.SeedSequence(shard.seed).generate_state(1)[0]))
    rng = np.random.default_rng(np.random.SeedSequence(shard.seed))
    expert = Expert.load(expert_path)
    envs = mw.take_envs(m.env_name, [task] * min(chunk, shard.n_pairs), m.horizon, goal_visible=True)
    obs_dim, act_dim = mw.spaces(m.env_name)
    parts: list[dict[str, np.ndarray]] = []
    for lo in range(0, shard.n_pairs, len(envs)):
        k = min(len(envs), shard.n_pairs - lo)
        cols: dict[str, np.ndarray] = {}
        for name in TRAJS:
            ro = trajectories(lambda o: expert.sample(shard.fraction, o), envs[:k], m.horizon)
            cols[f"obs_{name}"], cols[f"action_{name}"], cols[f"next_obs_{name}"] = ro.obs, ro.action, ro.next_obs
            cols[f"reward_{name}"], cols[f"return_{name}"] = ro.reward, ro.reward.sum(1)
            cols[f"success_{name}"] = ro.success.copy()
        teacher = teachers.parse(shard.teacher)
        u1, u2 = (teacher.utility(cols[f"reward_{k}"]) for k in (1, 2))  # returns, or myopic's weighted sums
        cols["label"] = teachers.labels(teacher, u1, u2, rng, t.bt_temperature).astype(np.int8)
        cols["clean_label"] = teachers.clean_labels(cols["return_1"], cols["return_2"])
        src = np.roll(np.arange(k), -1) if k > 1 else np.zeros(1, np.int64)  # another row's behavior states
        times = rng.integers(0, m.horizon, size=(k, t.queries_per_context))
        query_obs = cols["obs_3"][src[:, None], times]  # (k, Q, o)
        cols["query_obs"] = query_obs
        cols["query_action"] = expert.act(query_obs.reshape(-1, obs_dim)).reshape(k, -1, act_dim).astype(np.float32)
        cols.update(
            split=np.array([shard.split] * k, dtype=object),
            task_id=np.full(k, shard.task_id, np.int32),
            task=np.repeat(np.asarray(task, np.float32)[None], k, 0),
            context_idx=np.arange(lo, lo + k, dtype=np.int32),
            quality=np.array([shard.quality] * k, dtype=object),
            fraction=np.full(k, shard.fraction, np.float32),
        )
        parts.append(cols)
    mw.give_back(envs)
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    tab = schema.to_arrow(out, mw_tprl_schema(m.horizon, t.queries_per_context, obs_dim, act_dim, len(task)))
    return schema.with_clean_labels(tab, out["clean_label"])


# ------------------------------------------------------------ the Meta-World T-PRL dataset
MW_DATA_FIELDS = (
    "env_name", "horizon", "n_tasks", "n_test_tasks", "n_val_tasks", "split_seed", "sac", "checkpoint_fractions",
    "quality_fractions", "data_seed",
)  # fmt: skip
"""The MetaWorldConfig fields this study's dataset depends on (with ``metaworld_tprl``'s data fields)."""
TPRL_DATA_FIELDS = ("pair_fraction", "pairs_per_task", "eval_pairs_per_task", "bt_temperature", "queries_per_context")


class Meta(NamedTuple):
    """Per-pair bookkeeping; the field names :func:`icprl.report.summaries.metaworld_references` reads, plus
    ``partner`` (another row of the same task: the conditioning pair in training)."""

    task_id: np.ndarray
    task: np.ndarray
    quality: np.ndarray
    partner: np.ndarray
    context_return: np.ndarray
    context_success: np.ndarray
    behavior_return: np.ndarray
    behavior_success: np.ndarray


class Plan(ExpertPlan):
    cfg: ExperimentConfig

    def table(self, shard: MWTPRLShard) -> Any:
        m, t = self.cfg.metaworld, self.cfg.metaworld_tprl
        return shard_table(shard, m, t, self.experts[shard.task_id], self.tasks[shard.task_id])

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        configs = {"metaworld": to_dict(self.cfg.metaworld), "metaworld_tprl": to_dict(self.cfg.metaworld_tprl)}
        return manifest_of("metaworld_tprl", self, configs, row_counts, seconds)


def _data_part(cfg: ExperimentConfig) -> dict[str, Any]:
    """The settings the dataset depends on, as its digest names them."""
    return {
        "metaworld": mwdata.data_fields(cfg.metaworld, MW_DATA_FIELDS),
        "metaworld_tprl": mwdata.data_fields(cfg.metaworld_tprl, TPRL_DATA_FIELDS),
    }


def dataset_digest(cfg: ExperimentConfig, experts: Mapping[int, str]) -> str:
    """The digest :func:`plan` gives the dataset on these experts, without building the plan."""
    pre, dep = teachers.pair(cfg.data.teacher, cfg.eval.teacher, "tprl", scale_known=False)
    return mwdata.digests(_data_part(cfg), TABLE, experts, len(experts), pre, dep)[1]


def plan(cfg: ExperimentConfig, experts: dict[int, str]) -> Plan:
    """Shards of the dataset (100 pairs at most each), given every task's trained expert."""
    m, t = cfg.metaworld, cfg.metaworld_tprl
    for f in (t.pair_fraction, *m.quality_fractions):
        if f not in m.checkpoint_fractions:
            raise ValueError(
                f"metaworld_tprl: checkpoint fraction {f} is used but not in metaworld.checkpoint_fractions "
                f"{m.checkpoint_fractions}"
            )
    pre, dep = teachers.pair(cfg.data.teacher, cfg.eval.teacher, "tprl", scale_known=False)
    tasks, splits = tasks_and_split(m)
    shards = [
        MWTPRLShard(split, task, PRETRAIN, t.pair_fraction, n, (m.data_seed, 11, j, task, c), pre.name)
        for j, split, task, c, n in pretrain_chunks(splits, t.pairs_per_task)
    ]
    for task in splits["test"]:
        for qi, (q, f) in enumerate(zip(QUALITIES, m.quality_fractions, strict=True)):
            shards.append(MWTPRLShard("test", task, q, f, t.eval_pairs_per_task, (m.data_seed, 12, task, qi), dep.name))
    fit_digest, digest = mwdata.digests(_data_part(cfg), TABLE, experts, len(tasks), pre, dep)
    return Plan(
        digest, cfg, tasks, splits, experts, tuple(shards), mw.spaces(m.env_name), teachers.record(pre, dep, None),
        fit_digest,
    )  # fmt: skip


def load(path: str | Path, split: str) -> tuple[PairBatch, Meta]:
    """The pairs of one split as tensors (actions continuous), rows sorted by (task, index)."""
    manifest = io.read_manifest(path)
    m, t = manifest["metaworld"], manifest["metaworld_tprl"]
    expected = mw_tprl_schema(m["horizon"], t["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    tab = io.read_table(path, TABLE, split, expected=expected)
    order = np.lexsort((schema.column_numpy(tab, "context_idx"), schema.column_numpy(tab, "task_id")))
    tab = tab.take(order)
    col = lambda n: schema.column_numpy(tab, n)  # noqa: E731
    batch = PairBatch(**{f: torch.from_numpy(np.array(col(f), dtype=np.float32)) for f in PairBatch._fields})
    task_id = col("task_id").astype(np.int64)
    partner = same_task_partners(task_id)
    f64 = lambda n: col(n).astype(np.float64)  # noqa: E731
    meta = Meta(
        task_id, f64("task"), col("quality").astype(str), partner, (f64("return_1") + f64("return_2")) / 2,
        (f64("success_1") + f64("success_2")) / 2, f64("return_3"), f64("success_3"),
    )  # fmt: skip
    return batch, meta


def open_split(path: str | Path, split: str) -> tuple[PairBatch, Meta]:
    """:func:`load`'s pairs as on-disk columns (read a batch at a time) and its bookkeeping in memory."""
    manifest = io.read_manifest(path)
    m, t = manifest["metaworld"], manifest["metaworld_tprl"]
    expected = mw_tprl_schema(m["horizon"], t["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    cols = columns.open_split(path, TABLE, split, expected, dict.fromkeys(PairBatch._fields, np.float32))
    names = ("task_id", "task", "quality", "return_1", "return_2", "success_1", "success_2", "return_3", "success_3")
    small = columns.read_rows(path, TABLE, split, expected, names)
    task_id = small["task_id"].astype(np.int64)
    f64 = lambda n: small[n].astype(np.float64)  # noqa: E731
    meta = Meta(
        task_id, f64("task"), small["quality"].astype(str), same_task_partners(task_id),
        (f64("return_1") + f64("return_2")) / 2, (f64("success_1") + f64("success_2")) / 2, f64("return_3"),
        f64("success_3"),
    )  # fmt: skip
    return PairBatch(**cols), meta  # type: ignore[arg-type]
