"""Meta-World reach context datasets (appendix F), one Parquet table ``mw``, one row per context.

Every context is one episode of ``horizon`` steps. At each step two actions are drawn from SAC
checkpoints (pretraining: the 20 % and the 80 % one; deployment at quality q: both from checkpoint q),
labelled by Bradley-Terry on the converged critic's advantage A*, and the environment steps with the
preferred one. The same row holds the I-PRL view (the pair and its label), the DPT view (the action
taken and its true reward) and DPT/DP²T's query states (from another trajectory of the same task)
labelled with the converged expert's deterministic action. Deployment rows (split ``test``: the
held-out tasks; ``val_eval``: the validation tasks, for choosing settings without the held-out ones)
also carry the return of an episode of the plain checkpoint (the behavior policy the quality names).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import torch

from icprl.behavior import sac_experts
from icprl.behavior.expert import Expert
from icprl.config import QUALITIES, MetaWorldConfig, config_hash, hash_view, to_dict
from icprl.store import columns, io, schema, storage
from icprl.tasks import metaworld_reach as mw
from icprl.tasks import teachers

TABLE = "mw"
DEPLOY_SPLITS = {"test": "test", "val": "val_eval"}
"""The table split holding each evaluation split's deployment contexts (``eval.split``: held-out or
validation tasks; the ``val`` split itself holds the validation tasks' pretraining contexts)."""
PRETRAIN = "mixed"
"""The ``quality`` of pretraining contexts (pairs from two checkpoints)."""


def mw_schema(horizon: int, n_queries: int, obs_dim: int, act_dim: int, task_dim: int = 6) -> pa.Schema:
    obs_seq = pa.list_(pa.list_(pa.float32(), obs_dim), horizon)
    act_seq = pa.list_(pa.list_(pa.float32(), act_dim), horizon)
    step = lambda t: pa.list_(t, horizon)  # noqa: E731
    return pa.schema(
        [
            pa.field("split", pa.string()),
            pa.field("task_id", pa.int32()),
            pa.field("task", pa.list_(pa.float32(), task_dim)),
            pa.field("context_idx", pa.int32()),
            pa.field("quality", pa.string()),
            pa.field("obs", obs_seq),
            pa.field("next_obs", obs_seq),
            pa.field("action_a", act_seq),
            pa.field("action_b", act_seq),
            pa.field("label", step(pa.int8())),
            pa.field("action", act_seq),
            pa.field("reward", step(pa.float32())),
            pa.field("query_obs", pa.list_(pa.list_(pa.float32(), obs_dim), n_queries)),
            pa.field("query_action", pa.list_(pa.list_(pa.float32(), act_dim), n_queries)),
            pa.field("context_return", pa.float32()),
            pa.field("context_success", pa.float32()),
            pa.field("behavior_return", pa.float32()),
            pa.field("behavior_success", pa.float32()),
        ]
    )


@dataclass(frozen=True)
class MWShard:
    split: str
    task_id: int
    quality: str
    """``mixed`` (pretraining pairs) or a deployment quality (low / medium / high)."""
    fractions: tuple[float, float]
    """The two checkpoints each step's actions come from."""
    n_contexts: int
    seed: tuple[int, ...]
    teacher: str = teachers.DEFAULT
    """Who labels the shard's pairs (``data.teacher``; ``eval.teacher`` for the held-out split)."""


class Rollout:
    """Arrays of N lock-step episodes."""

    def __init__(self, n: int, horizon: int, obs_dim: int, act_dim: int):
        self.obs = np.zeros((n, horizon, obs_dim), np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.first = np.zeros((n, horizon, act_dim), np.float32)
        self.second = np.zeros_like(self.first)
        self.label = np.zeros((n, horizon), np.int8)
        self.clean_label = np.zeros((n, horizon), np.float32)
        self.action = np.zeros_like(self.first)
        self.reward = np.zeros((n, horizon), np.float32)
        self.success = np.zeros(n, np.float32)


def pair_rollout(
    expert: Expert, envs: list[Any], fractions: tuple[float, float], m: MetaWorldConfig, rng: np.random.Generator,
    teacher: teachers.Teacher = teachers.PAPER,
) -> Rollout:  # fmt: skip
    """I-PRL episodes: a pair per step from the two checkpoints, labelled by ``teacher`` on A* (the
    paper's: Bradley-Terry), step with the preferred."""
    n, horizon = len(envs), m.horizon
    obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
    ro = Rollout(n, horizon, obs.shape[1], envs[0].action_space.shape[0])
    for t in range(horizon):
        a, b = expert.sample(fractions[0], obs), expert.sample(fractions[1], obs)
        adv = expert.advantage(np.concatenate([obs, obs]), np.concatenate([a, b]), m.advantage_samples)
        a_wins = teachers.labels(teacher, adv[:n], adv[n:], rng, m.bt_temperature) == 1.0
        swap = rng.random(n) < 0.5  # which checkpoint's action is listed first carries no information
        clean = teachers.clean_labels(adv[:n], adv[n:])
        ro.clean_label[:, t] = np.where(swap, 1.0 - clean, clean)
        ro.first[:, t] = np.where(swap[:, None], b, a)
        ro.second[:, t] = np.where(swap[:, None], a, b)
        ro.label[:, t] = a_wins != swap  # 1: the first-listed action is preferred
        ro.action[:, t] = taken = np.where(a_wins[:, None], a, b)
        ro.obs[:, t] = obs
        obs = _step(envs, taken, ro, t)
        ro.next_obs[:, t] = obs
    return ro


def trajectories(act: Callable[[np.ndarray], np.ndarray], envs: list[Any], horizon: int) -> Rollout:
    """Lock-step episodes of ``act(obs (N, o)) -> (N, d)``, every step recorded (``action`` = taken;
    ``first`` / ``second`` / ``label`` unused)."""
    n = len(envs)
    obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
    ro = Rollout(n, horizon, obs.shape[1], envs[0].action_space.shape[0])
    for t in range(horizon):
        ro.obs[:, t] = obs
        ro.action[:, t] = a = act(obs)
        obs = _step(envs, a, ro, t)
        ro.next_obs[:, t] = obs
    return ro


def _step(envs: list[Any], actions: np.ndarray, ro: Rollout, t: int) -> np.ndarray:
    out = []
    for i, env in enumerate(envs):
        o, r, _, _, info = env.step(actions[i])
        ro.reward[i, t] = r
        ro.success[i] = max(ro.success[i], float(info.get("success", 0.0)))
        out.append(o)
    return np.stack(out).astype(np.float32)


def shard_table(shard: MWShard, m: MetaWorldConfig, expert_path: str, task: np.ndarray, chunk: int = 32) -> pa.Table:
    """Generate one shard's contexts (pure given the shard's seed and the expert on disk)."""
    torch.manual_seed(int(np.random.SeedSequence(shard.seed).generate_state(1)[0]))
    rng = np.random.default_rng(np.random.SeedSequence(shard.seed))
    expert = Expert.load(expert_path)
    envs = mw.take_envs(m.env_name, [task] * min(chunk, shard.n_contexts), m.horizon, goal_visible=True)
    obs_dim, act_dim = mw.spaces(m.env_name)
    parts: list[dict[str, np.ndarray]] = []
    for lo in range(0, shard.n_contexts, len(envs)):
        k = min(len(envs), shard.n_contexts - lo)
        ro = pair_rollout(expert, envs[:k], shard.fractions, m, rng, teachers.parse(shard.teacher))
        # query states from another trajectory of the same task (the next context's, cyclically)
        src = np.roll(np.arange(k), -1) if k > 1 else np.zeros(1, np.int64)
        times = rng.integers(0, m.horizon, size=(k, m.queries_per_context))
        query_obs = ro.obs[src[:, None], times]  # (k, Q, o)
        query_action = expert.act(query_obs.reshape(-1, obs_dim)).reshape(k, -1, act_dim)
        if shard.split in DEPLOY_SPLITS.values():
            b_ret, b_succ = mw.episodes(lambda o: expert.sample(shard.fractions[1], o), envs[:k])
        else:
            b_ret, b_succ = np.full(k, np.nan), np.full(k, np.nan)
        parts.append(
            {
                "split": np.array([shard.split] * k, dtype=object),
                "task_id": np.full(k, shard.task_id, np.int32),
                "task": np.repeat(np.asarray(task, np.float32)[None], k, 0),
                "context_idx": np.arange(lo, lo + k, dtype=np.int32),
                "quality": np.array([shard.quality] * k, dtype=object),
                "obs": ro.obs,
                "next_obs": ro.next_obs,
                "action_a": ro.first,
                "action_b": ro.second,
                "label": ro.label,
                "clean_label": ro.clean_label,
                "action": ro.action,
                "reward": ro.reward,
                "query_obs": query_obs,
                "query_action": query_action.astype(np.float32),
                "context_return": ro.reward.sum(1),
                "context_success": ro.success,
                "behavior_return": b_ret.astype(np.float32),
                "behavior_success": b_succ.astype(np.float32),
            }
        )
    mw.give_back(envs)
    cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    tab = schema.to_arrow(cols, mw_schema(m.horizon, m.queries_per_context, obs_dim, act_dim, len(task)))
    return schema.with_clean_labels(tab, cols["clean_label"])


# ------------------------------------------------------------ the Meta-World I-PRL dataset
DATA_FIELDS = (
    "env_name", "horizon", "n_tasks", "n_test_tasks", "n_val_tasks", "split_seed", "sac", "checkpoint_fractions",
    "pair_fractions", "quality_fractions", "advantage_samples", "bt_temperature", "contexts_per_task",
    "eval_contexts_per_task", "queries_per_context", "data_seed",
)  # fmt: skip
"""The MetaWorldConfig fields a dataset depends on (its hash); model and training settings are not."""


def data_fields(section: Any, fields: tuple[str, ...]) -> dict[str, Any]:
    """``fields`` of a config section (a dataclass) as every config hash reads them
    (:func:`~icprl.config.hash_view`: a setting added at a default that changes nothing, such as
    ``sac.final_learning_rate = 0``, leaves them as they were, so the datasets made before it stay cached)."""
    return {k: v for k, v in hash_view(type(section), to_dict(section)).items() if k in fields}


class MWBatch(NamedTuple):
    obs: torch.Tensor
    next_obs: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor
    label: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    query_obs: torch.Tensor
    query_action: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


class MWMeta(NamedTuple):
    task_id: np.ndarray
    task: np.ndarray
    quality: np.ndarray
    context_return: np.ndarray
    context_success: np.ndarray
    behavior_return: np.ndarray
    behavior_success: np.ndarray


@dataclass(frozen=True)
class ExpertPlan:
    """A Meta-World dataset's plan: shards over tasks whose SAC experts are trained (``experts``:
    task -> folder), the split, and the spaces' dimensions ``(obs_dim, act_dim)``."""

    digest: str
    cfg: Any
    tasks: np.ndarray
    splits: dict[str, list[int]]
    experts: dict[int, str]
    shards: tuple[Any, ...]
    dims: tuple[int, int]
    teachers: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The manifest's ``teachers`` (:func:`icprl.tasks.teachers.record`)."""
    fit_digest: str = ""
    """What the fits depend on of this dataset: its digest without the deployment teacher."""


class MWPlan(ExpertPlan):
    cfg: MetaWorldConfig

    def table(self, shard: MWShard) -> Any:
        return shard_table(shard, self.cfg, self.experts[shard.task_id], self.tasks[shard.task_id])

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        configs = {"metaworld": to_dict(self.cfg)}
        return manifest_of("metaworld_iprl", self, configs, row_counts, seconds)


def manifest_of(
    study: str, p: Any, configs: dict[str, Any], row_counts: dict[str, int], seconds: float
) -> dict[str, Any]:
    """A Meta-World dataset's manifest: its study, the configs it depends on, tasks, split, the
    experts' hashes and the spaces' dimensions (``p``: a plan with ``digest``, ``tasks``, ``splits``,
    ``experts`` and ``dims``)."""
    return {
        "schema_version": schema.SCHEMA_VERSION,
        "hash": p.digest,
        "study": study,
        **configs,
        "tasks": p.tasks.tolist(),
        "splits": p.splits,
        "experts": {str(k): storage.name(v) for k, v in p.experts.items()},
        "obs_dim": p.dims[0],
        "act_dim": p.dims[1],
        "teachers": p.teachers,
        "row_counts": row_counts,
        "generation_seconds": round(seconds, 2),
    }


def pretrain_chunks(
    splits: dict[str, list[int]], per_task: int, per_shard: int = 100
) -> Iterator[tuple[int, str, int, int, int]]:
    """``(split index, split, task, chunk, rows)`` of the pretraining splits' shards: each task's
    ``per_task`` rows in chunks of at most ``per_shard``."""
    for j, split in enumerate(("train", "val")):
        for t in splits[split]:
            for c, lo in enumerate(range(0, per_task, per_shard)):
                yield j, split, t, c, min(per_shard, per_task - lo)


def split_rows(m: MetaWorldConfig, per_task: int, per_test_quality: int, val_eval: bool = False) -> dict[str, int]:
    """Rows per split of a table with ``per_task`` rows per pretraining task and ``per_test_quality``
    per held-out task and quality (and per validation task and quality, with ``val_eval``)."""
    n = {k: len(v) for k, v in mw.task_split(m.n_tasks, m.n_test_tasks, m.n_val_tasks).items()}
    per_deploy_task = len(QUALITIES) * per_test_quality
    rows = {"train": n["train"] * per_task, "val": n["val"] * per_task, "test": n["test"] * per_deploy_task}
    return {**rows, "val_eval": n["val"] * per_deploy_task} if val_eval else rows


def tasks_and_split(m: MetaWorldConfig) -> tuple[np.ndarray, dict[str, list[int]]]:
    return mw.task_vectors(m.env_name, m.n_tasks, m.split_seed), mw.task_split(m.n_tasks, m.n_test_tasks, m.n_val_tasks)


def plan(m: MetaWorldConfig, experts: dict[int, str], pretrain_teacher: str = teachers.DEFAULT,
         deploy_teacher: str = "") -> MWPlan:  # fmt: skip
    """Shards of the dataset, given every task's trained expert; pretraining pairs labelled by
    ``pretrain_teacher``, held-out ones by ``deploy_teacher`` (empty: the same)."""
    pre, dep = teachers.pair(pretrain_teacher, deploy_teacher, "iprl", scale_known=False)
    for f in (*m.pair_fractions, *m.quality_fractions):
        if f not in m.checkpoint_fractions:
            raise ValueError(
                f"metaworld: fraction {f} is used but not in checkpoint_fractions {m.checkpoint_fractions}"
            )
    tasks, splits = tasks_and_split(m)
    shards = [
        MWShard(split, t, PRETRAIN, m.pair_fractions, n, (m.data_seed, j, t, c), pre.name)
        for j, split, t, c, n in pretrain_chunks(splits, m.contexts_per_task)
    ]
    for j, (split, tasks_of) in enumerate((("test", "test"), ("val_eval", "val")), start=2):
        for t in splits[tasks_of]:
            for qi, (q, f) in enumerate(zip(QUALITIES, m.quality_fractions, strict=True)):
                shards.append(MWShard(split, t, q, (f, f), m.eval_contexts_per_task, (m.data_seed, j, t, qi), dep.name))
    fit_digest, digest = digests(data_fields(m, DATA_FIELDS), TABLE, experts, len(tasks), pre, dep)
    return MWPlan(
        digest, m, tasks, splits, experts, tuple(shards), mw.spaces(m.env_name), teachers.record(pre, dep, None),
        fit_digest,
    )  # fmt: skip


def dataset_digest(m: MetaWorldConfig, experts: Mapping[int, str], pretrain_teacher: str, deploy_teacher: str) -> str:
    """The digest :func:`plan` gives the dataset on these experts, without building the plan (the
    estimate's check for a dataset already in storage)."""
    pre, dep = teachers.pair(pretrain_teacher, deploy_teacher, "iprl", scale_known=False)
    return digests(data_fields(m, DATA_FIELDS), TABLE, experts, len(experts), pre, dep)[1]


def digests(
    data: Any, table: str, experts: Mapping[int, str], n_tasks: int, pre: teachers.Teacher, dep: teachers.Teacher
) -> tuple[str, str]:
    """A Meta-World dataset's two digests: what its fits depend on (its data settings, the experts by
    content hash and the pretraining teacher where not the default), and the whole dataset's (that and
    the deployment teacher where it differs)."""
    hashes = [storage.name(experts[t]) for t in range(n_tasks)]
    key = {"schema_version": schema.SCHEMA_VERSION, "table": table, "experts": hashes}
    teach = () if pre.is_default else ({"teacher": pre.name},)
    return config_hash(data, key, *teach), config_hash(data, key, *teach, *teachers.deploy_key(pre, dep))


def load(path: str | Path, split: str) -> tuple[MWBatch, MWMeta]:
    """Contexts of one split as tensors, and their bookkeeping."""
    manifest = io.read_manifest(path)
    m = manifest["metaworld"]
    expected = mw_schema(m["horizon"], m["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    tab = io.read_table(path, TABLE, split, expected=expected)
    order = np.lexsort((schema.column_numpy(tab, "context_idx"), schema.column_numpy(tab, "task_id")))
    tab = tab.take(order)  # Ray Data writes blocks in any order; rows are sorted for determinism
    col = lambda n: schema.column_numpy(tab, n)  # noqa: E731
    t = lambda n: torch.from_numpy(np.array(col(n), dtype=np.float32))  # noqa: E731
    batch = MWBatch(
        t("obs"), t("next_obs"), t("action_a"), t("action_b"), t("label"), t("action"), t("reward"),
        t("query_obs"), t("query_action"),
    )  # fmt: skip
    meta = MWMeta(
        col("task_id").astype(np.int64),
        col("task").astype(np.float64),
        col("quality").astype(str),
        col("context_return").astype(np.float64),
        col("context_success").astype(np.float64),
        col("behavior_return").astype(np.float64),
        col("behavior_success").astype(np.float64),
    )
    return batch, meta


def open_split(path: str | Path, split: str) -> MWBatch:
    """:func:`load`'s contexts as on-disk columns (indexed like tensors, read a batch at a time)."""
    manifest = io.read_manifest(path)
    m = manifest["metaworld"]
    expected = mw_schema(m["horizon"], m["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    names = ("obs", "next_obs", "action_a", "action_b", "label", "action", "reward", "query_obs", "query_action")
    cols = columns.open_split(path, TABLE, split, expected, dict.fromkeys(names, np.float32))
    return MWBatch(*(cols[n] for n in names))  # type: ignore[arg-type]


def expert_digests(m: MetaWorldConfig) -> tuple[str, ...]:
    """The cache keys of the SAC experts the study needs, one per task."""
    return tuple(sac_experts.expert_digest(m, task) for task in tasks_and_split(m)[0])


def expert_infos(experts: Mapping[int, str]) -> list[dict[str, Any]]:
    """Each task's expert manifest (steps, returns, checkpoints) with its folder as ``path``."""
    return [{**io.read_manifest(experts[t]), "path": experts[t]} for t in range(len(experts))]
