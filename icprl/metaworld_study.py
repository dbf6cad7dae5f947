"""The Meta-World reach I-PRL study: SAC experts (Ray actors) -> preference contexts (Ray Data) ->
pretraining (DPT, DP²T, ICPO x seeds, Ray Train) -> offline deployment on held-out tasks (evaluation
tasks) -> results table with return and success rate, figure, MLflow runs. SAC from scratch on each
held-out task is the baseline (section 7).
"""

from __future__ import annotations

import csv
import json
import tempfile
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import nn

from icprl import estimate, plots, storage
from icprl.behavior import sac_experts
from icprl.config import QUALITIES, ExperimentConfig, MetaWorldConfig, config_hash, flatten, from_dict, to_dict
from icprl.data import io, schema
from icprl.data import metaworld as mwdata
from icprl.envs import metaworld_reach as mw
from icprl.models import transformer as tfm
from icprl.models.gaussian import GaussianPolicy
from icprl.objectives.dpt import dpt_gaussian_loss
from icprl.objectives.icpo import icpo_gaussian_loss
from icprl.stats import Summary, mean_ci95
from icprl.tracking import Tracker

ENV, SETTING, STUDY = "metaworld_reach", "iprl", "metaworld_iprl"
CONTEXT_KIND: dict[str, Literal["iprl", "dpt"]] = {"dpt": "dpt", "dp2t": "iprl", "icpo": "iprl"}
Progress = Callable[[str], None]
DATA_FIELDS = (
    "env_name", "horizon", "n_tasks", "n_test_tasks", "n_val_tasks", "split_seed", "sac", "checkpoint_fractions",
    "pair_fractions", "quality_fractions", "advantage_samples", "bt_temperature", "contexts_per_task",
    "eval_contexts_per_task", "queries_per_context", "data_seed",
)  # fmt: skip
"""The MetaWorldConfig fields a dataset depends on (its hash); model and training settings are not."""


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


# -------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class MWPlan:
    digest: str
    cfg: MetaWorldConfig
    tasks: np.ndarray
    splits: dict[str, list[int]]
    experts: dict[int, str]
    shards: tuple[mwdata.MWShard, ...]
    dims: tuple[int, int]

    def table(self, shard: mwdata.MWShard) -> Any:
        return mwdata.shard_table(shard, self.cfg, self.experts[shard.task_id], self.tasks[shard.task_id])

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "hash": self.digest,
            "study": STUDY,
            "metaworld": to_dict(self.cfg),
            "tasks": self.tasks.tolist(),
            "splits": self.splits,
            "experts": {str(k): storage.name(v) for k, v in self.experts.items()},
            "obs_dim": self.dims[0],
            "act_dim": self.dims[1],
            "row_counts": row_counts,
            "generation_seconds": round(seconds, 2),
        }


def tasks_and_split(m: MetaWorldConfig) -> tuple[np.ndarray, dict[str, list[int]]]:
    return mw.task_vectors(m.env_name, m.n_tasks, m.split_seed), mw.task_split(m.n_tasks, m.n_test_tasks, m.n_val_tasks)


def plan(m: MetaWorldConfig, experts: dict[int, str]) -> MWPlan:
    """Shards of the dataset, given every task's trained expert."""
    for f in (*m.pair_fractions, *m.quality_fractions):
        if f not in m.checkpoint_fractions:
            raise ValueError(
                f"metaworld: fraction {f} is used but not in checkpoint_fractions {m.checkpoint_fractions}"
            )
    tasks, splits = tasks_and_split(m)
    shards = []
    per_shard = 100
    for j, split in enumerate(("train", "val")):
        for t in splits[split]:
            for c, lo in enumerate(range(0, m.contexts_per_task, per_shard)):
                n = min(per_shard, m.contexts_per_task - lo)
                shards.append(mwdata.MWShard(split, t, mwdata.PRETRAIN, m.pair_fractions, n, (m.data_seed, j, t, c)))
    for t in splits["test"]:
        for qi, (q, f) in enumerate(zip(QUALITIES, m.quality_fractions, strict=True)):
            shards.append(mwdata.MWShard("test", t, q, (f, f), m.eval_contexts_per_task, (m.data_seed, 2, t, qi)))
    expert_hashes = [storage.name(experts[t]) for t in range(len(tasks))]
    data_part = {k: v for k, v in to_dict(m).items() if k in DATA_FIELDS}
    digest = config_hash(
        data_part, {"schema_version": schema.SCHEMA_VERSION, "table": mwdata.TABLE, "experts": expert_hashes}
    )
    return MWPlan(digest, m, tasks, splits, experts, tuple(shards), mw.spaces(m.env_name))


def load(path: Path, split: str) -> tuple[MWBatch, MWMeta]:
    """Contexts of one split as tensors, and their bookkeeping."""
    manifest = io.read_manifest(path)
    m = manifest["metaworld"]
    expected = mwdata.mw_schema(m["horizon"], m["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    tab = io.read_table(path, mwdata.TABLE, split, expected=expected)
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


# --------------------------------------------------------------------------------------- training
def tokens_of(core: GaussianPolicy, b: MWBatch) -> torch.Tensor:
    if core.context_kind == "iprl":
        return core.context_tokens(b.obs, b.next_obs, first=b.first, second=b.second, label=b.label)
    return core.context_tokens(b.obs, b.next_obs, action=b.action, reward=b.reward)


def objective(
    policy: nn.Module, core: GaussianPolicy, b: MWBatch, algo: str, m: MetaWorldConfig, n_queries: int = 0
) -> torch.Tensor:
    """DPT / DP²T: Gaussian likelihood of the expert's action at query states seeing evenly spaced
    prefixes. ICPO (eq. 11): the context's own steps as queries, each seeing only earlier steps."""
    tokens = tokens_of(core, b)
    horizon = tokens.shape[1]
    if algo in ("dpt", "dp2t"):
        visible = tfm.prefix_visible(b.query_obs.shape[1], horizon, tokens.device)
        return dpt_gaussian_loss(policy(tokens, b.query_obs, visible), b.query_action, m.gamma)
    if 0 < n_queries < horizon:
        steps = torch.randperm(horizon)[:n_queries].sort().values.to(tokens.device)
    else:
        steps = torch.arange(horizon, device=tokens.device)
    visible = torch.arange(horizon, device=tokens.device)[None, :] < steps[:, None]
    mean = policy(tokens, b.obs[:, steps], visible)  # (B, Q, d)
    first_wins = b.label[:, steps, None] > 0.5
    first, second = b.first[:, steps], b.second[:, steps]
    pos, neg = torch.where(first_wins, first, second), torch.where(first_wins, second, first)
    return icpo_gaussian_loss(mean, pos, neg, m.train.beta, m.gamma, m.train.lam)


def build_policy(m: MetaWorldConfig, algo: str, obs_dim: int, act_dim: int) -> GaussianPolicy:
    if algo not in CONTEXT_KIND:
        raise ValueError(f"Meta-World trains one of {sorted(CONTEXT_KIND)}, not {algo!r}")
    mask = torch.as_tensor(mw.policy_obs_mask(obs_dim, m.policy_obs))
    return GaussianPolicy(CONTEXT_KIND[algo], obs_dim, act_dim, m.horizon, m.model, m.reward_scale, mask)


def problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device):
    from icprl.data.loader import to_device
    from icprl.train import Problem

    m = cfg.metaworld
    manifest = io.read_manifest(dataset)
    core = build_policy(m, algo, manifest["obs_dim"], manifest["act_dim"])
    train_data = load(dataset, "train")[0]
    core.set_normalisation(train_data.obs)
    core = core.to(device)

    def loss(policy: nn.Module, b: MWBatch, training: bool) -> torch.Tensor:
        return objective(policy, core, b, algo, m, m.train.icpo_queries if training else 0)

    spec = {"algo": algo, "obs_dim": manifest["obs_dim"], "act_dim": manifest["act_dim"]}
    return Problem(
        STUDY, core, spec, to_device(train_data, device), to_device(load(dataset, "val")[0], device), loss, m.train
    )


def load_checkpoint_policy(ckpt: dict[str, Any]) -> GaussianPolicy:
    m = from_dict(MetaWorldConfig, ckpt["config"]["metaworld"])
    spec = ckpt["spec"]
    policy = build_policy(m, spec["algo"], spec["obs_dim"], spec["act_dim"])
    policy.load_state_dict(ckpt["state_dict"])
    return policy.eval()


# ------------------------------------------------------------------------------------- deployment
@torch.no_grad()
def deploy_offline(
    policy: GaussianPolicy, contexts: MWBatch, tasks: np.ndarray, m: MetaWorldConfig, chunk: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Return and success ``(N,)`` of one episode per context on its task, acting with the mean action
    of T(a | s, D) (deterministic; reach-v3 is deterministic given its task)."""
    tokens = lambda ids: tokens_of(policy, MWBatch(*(x[ids] for x in contexts)))  # noqa: E731
    return deploy_tokens(policy, tokens, len(contexts), tasks, m, chunk)


@torch.no_grad()
def deploy_tokens(
    policy: nn.Module, tokens: Callable[[list[int]], torch.Tensor], n: int, tasks: np.ndarray, m: MetaWorldConfig,
    chunk: int = 32,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The deployment loop of any policy with ``encode_context`` / ``mean_cached``: context ``i``'s
    tokens come from ``tokens([i, ...])``; one episode each on ``tasks[i]``."""
    policy.eval()
    returns, success = np.zeros(n), np.zeros(n)
    for lo in range(0, n, chunk):
        ids = list(range(lo, min(lo + chunk, n)))
        cache = policy.encode_context(tokens(ids))  # type: ignore[operator]
        envs = [mw.make_env(m.env_name, tasks[i], m.horizon) for i in ids]
        obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
        ro = mwdata.Rollout(len(ids), m.horizon, obs.shape[1], envs[0].action_space.shape[0])
        for t in range(m.horizon):
            act = policy.mean_cached(cache, torch.from_numpy(obs)[:, None, :])[:, 0].numpy()  # type: ignore[operator]
            obs = mwdata._step(envs, act, ro, t)
        returns[ids], success[ids] = ro.reward.sum(1), ro.success
        for e in envs:
            e.close()
    return returns, success


def _history(expert: str) -> list[dict[str, float]]:
    """An expert's SAC evaluation history (read from this node's copy of an object-store expert)."""
    return json.loads((storage.local(expert) / sac_experts.HISTORY_FILE).read_text())


def evaluate_checkpoint(checkpoint: str | Path, dataset: str | Path) -> dict[str, Any]:
    from icprl import train

    policy, ckpt = train.load_policy(checkpoint)
    batch, meta = load(dataset, "test")
    t0 = time.perf_counter()
    m = from_dict(MetaWorldConfig, ckpt["config"]["metaworld"])
    returns, success = deploy_offline(policy, batch, meta.task, m)  # type: ignore[arg-type]
    return {
        "returns": returns,
        "success": success,
        "task_id": meta.task_id,
        "quality": meta.quality,
        "seconds": time.perf_counter() - t0,
        "episodes": len(returns),
    }


# ------------------------------------------------------------------------------------------ study
@dataclass(frozen=True)
class Row:
    """A method (or reference) at one context quality, over held-out tasks (and seeds)."""

    algo: str
    quality: str
    return_: Summary
    success: Summary
    behavior_return: float
    behavior_success: float
    context_return: float
    expert_return: float
    sac_scratch_return: float


@dataclass(frozen=True)
class MWResult:
    rows: tuple[Row, ...]
    experts: tuple[dict[str, Any], ...]
    parent_run_id: str
    dataset: Path
    seconds: float


def per_task(values: np.ndarray, task_id: np.ndarray) -> np.ndarray:
    return np.array([values[task_id == t].mean() for t in np.unique(task_id)])


def format_table(rows: list[Row] | tuple[Row, ...]) -> str:
    lines = [
        "| algo | quality | return (mean ± 95% CI) | success rate | n | behavior return | behavior success "
        "| context return | expert | SAC from scratch |",
        "|" + "---|" * 10,
    ]
    for r in rows:
        lines.append(
            f"| {r.algo} | {r.quality} | {r.return_.mean:.1f} ± {r.return_.ci95:.1f} | "
            f"{r.success.mean:.2f} ± {r.success.ci95:.2f} | {r.return_.n} | {r.behavior_return:.1f} | "
            f"{r.behavior_success:.2f} | {r.context_return:.1f} | {r.expert_return:.1f} | {r.sac_scratch_return:.1f} |"
        )
    return "\n".join(lines)


def format_experts(experts: list[dict[str, Any]] | tuple[dict[str, Any], ...], splits: dict[str, list[int]]) -> str:
    split_of = {t: s for s, ids in splits.items() for t in ids}
    fr = sorted(experts[0]["checkpoints"], key=float) if experts else []
    head = " | ".join(f"{f} ckpt (step: return)" for f in fr)
    lines = [
        f"| task | split | steps | seconds | converged return | final success | {head} |",
        "|" + "---|" * (6 + len(fr)),
    ]
    for e in experts:
        ck = " | ".join(f"{e['checkpoints'][f]['step']}: {e['checkpoints'][f]['return']:.0f}" for f in fr)
        lines.append(
            f"| {e['task_id']} | {split_of.get(e['task_id'], '?')} | {e['steps']} | {e['train_seconds']:.0f} | "
            f"{e['converged_return']:.1f} | {e['converged_success']:.0f} | {ck} |"
        )
    return "\n".join(lines)


def steps(
    cfg: ExperimentConfig, progress: Progress = print, resume: bool = False, tags: dict[str, str] | None = None
) -> Generator[Any, Any, MWResult]:
    """The study as a generator: data, then it yields its ``TrialBatch`` and receives the trials'
    checkpoints and evaluations, then logs to MLflow and returns its result."""
    from icprl import distributed

    t0 = time.perf_counter()
    stamp = lambda: f"[{time.perf_counter() - t0:6.0f}s]"  # noqa: E731
    m = cfg.metaworld
    root = storage.root(cfg.storage)
    tasks, splits = tasks_and_split(m)
    progress(
        f"{stamp()} metaworld: {m.env_name}, {len(tasks)} tasks ({len(splits['train'])} pretraining, "
        f"{len(splits['val'])} validation, {len(splits['test'])} held out), SAC up to {m.sac.max_steps} steps each"
    )
    experts = distributed.train_experts(m, tasks, storage.join(root, "experts"), progress)
    if m.sac_scratch_episodes * m.horizon > m.sac.max_steps:
        raise ValueError(
            f"metaworld.sac_scratch_episodes={m.sac_scratch_episodes} needs {m.sac_scratch_episodes * m.horizon} "
            f"SAC steps, more than metaworld.sac.max_steps={m.sac.max_steps}"
        )
    infos = [{**io.read_manifest(experts[t]), "path": experts[t]} for t in range(len(tasks))]
    p = plan(m, experts)
    dataset = distributed.build_study_table(root, mwdata.TABLE, p)
    manifest = io.read_manifest(dataset)
    progress(f"{stamp()} metaworld data: {dataset} ({manifest['row_counts']} rows)")

    device = distributed.resolve_device(m.train.device)
    jobs = [(a, s) for a in m.algos for s in cfg.seeds]
    tag = config_hash(m, list(cfg.seeds), p.digest)
    run_name = lambda job: f"{ENV}-{SETTING}-{job[0]}-s{job[1]}-{tag}"  # noqa: E731
    checkpoints, evals = yield distributed.TrialBatch(
        to_dict(cfg),
        jobs,
        dataset,
        device,
        STUDY,
        m.train,
        lambda job, ck: distributed.evaluate(evaluate_checkpoint, ck, dataset),
        run_name,
        progress,
        resume,
    )
    rows = summarise(cfg, evals, load(dataset, "test")[1], infos, splits)
    parent = _log(cfg, rows, checkpoints, evals, infos, manifest, dataset, time.perf_counter() - t0, tags or {})
    return MWResult(tuple(rows), tuple(infos), parent, dataset, time.perf_counter() - t0)


def references(
    m: MetaWorldConfig, meta: MWMeta, experts: list[dict[str, Any]], splits: dict[str, list[int]]
) -> dict[str, Any]:
    """Behavior, context, expert and SAC-from-scratch figures on the held-out tasks."""
    test = splits["test"]
    out: dict[str, Any] = {"behavior": {}, "behavior_success": {}, "context": {}}
    for q in QUALITIES:
        sel = meta.quality == q
        out["behavior"][q] = mean_ci95(per_task(meta.behavior_return[sel], meta.task_id[sel]))
        out["behavior_success"][q] = mean_ci95(per_task(meta.behavior_success[sel], meta.task_id[sel]))
        out["context"][q] = float(meta.context_return[sel].mean())
    by_id = {e["task_id"]: e for e in experts}
    out["expert"] = mean_ci95(np.array([by_id[t]["converged_return"] for t in test]))
    budget = m.sac_scratch_episodes * m.horizon
    scratch = [sac_experts.scratch_baseline(_history(e["path"]), budget) for e in (by_id[t] for t in test)]
    out["sac_scratch"] = mean_ci95(np.array([s["return"] for s in scratch]))
    out["sac_scratch_success"] = mean_ci95(np.array([s["success"] for s in scratch]))
    return out


def summarise(cfg, evals, meta, experts, splits, algos: tuple[str, ...] | None = None) -> list[Row]:
    """Rows per algorithm (default: ``metaworld.algos``) and quality, then behavior and SAC from
    scratch. ``meta`` is any per-context record with the fields :func:`references` reads."""
    ref = references(cfg.metaworld, meta, experts, splits)
    rows = []
    for algo in algos or cfg.metaworld.algos:
        for q in QUALITIES:
            rets, succs = [], []
            for seed in cfg.seeds:
                e = evals[(algo, seed)]
                sel = e["quality"] == q
                rets.append(per_task(e["returns"][sel], e["task_id"][sel]))
                succs.append(per_task(e["success"][sel], e["task_id"][sel]))
            rows.append(
                Row(
                    algo, q, mean_ci95(np.concatenate(rets)), mean_ci95(np.concatenate(succs)),
                    ref["behavior"][q].mean, ref["behavior_success"][q].mean, ref["context"][q],
                    ref["expert"].mean, ref["sac_scratch"].mean,
                )
            )  # fmt: skip
    for q in QUALITIES:
        rows.append(
            Row(
                "behavior", q, ref["behavior"][q], ref["behavior_success"][q], ref["behavior"][q].mean,
                ref["behavior_success"][q].mean, ref["context"][q], ref["expert"].mean, ref["sac_scratch"].mean,
            )
        )  # fmt: skip
    rows.append(
        Row(
            "sac_scratch", "-", ref["sac_scratch"], ref["sac_scratch_success"], float("nan"), float("nan"),
            float("nan"), ref["expert"].mean, ref["sac_scratch"].mean,
        )
    )  # fmt: skip
    return rows


def _log(
    cfg, rows, checkpoints, evals, experts, manifest, dataset: Path, seconds: float, extra_tags, *,
    study: str = STUDY, setting: str = SETTING, algos: tuple[str, ...] | None = None,
    load_ckpt: Callable[[Path], dict[str, Any]] | None = None, eval_extra: dict[tuple[str, int], dict] | None = None,
    parent_metrics: dict[str, float] | None = None, figures: tuple[Path, ...] = (),
) -> str:  # fmt: skip
    """The study's MLflow runs (parent, experts, train, eval, summary) and artifacts. The T-PRL study
    passes its own ``study``/``setting``/``algos``, checkpoint loader, per-fit extra eval metrics
    (the reward estimator's), parent metrics and figures."""
    from icprl import train

    m = cfg.metaworld
    algos = algos or m.algos
    load_ckpt = load_ckpt or (lambda ck: train.load_policy(ck)[1])
    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    params = flatten(cfg)
    base = {
        "study": study,
        "env": ENV,
        "setting": setting,
        "preset": cfg.preset,
        "dataset_hash": manifest["hash"],
        **extra_tags,
    }
    parent = tr.start(
        f"{ENV}-{setting}-{cfg.preset}", {**base, "kind": "study"}, params, extra_tags.get("sweep_run_id")
    )
    out = Path(tempfile.mkdtemp(prefix="icprl-mw-"))
    try:
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
        tr.artifact(parent, out / "manifest.json", "dataset")
        for e in experts:
            rid = tr.start(
                f"expert-task{e['task_id']}",
                {**base, "kind": "expert", "task_id": str(e["task_id"]), "expert_hash": e["hash"]},
                {**params, "task_id": str(e["task_id"])},
                parent,
            )
            tr.history(rid, _history(e["path"]))
            tr.metrics(
                rid,
                {
                    "converged_return": e["converged_return"],
                    "converged_success": e["converged_success"],
                    "train_seconds": e["train_seconds"],
                    "steps_total": e["steps"],
                    **{f"checkpoint_return.{f}": c["return"] for f, c in e["checkpoints"].items()},
                },
            )
            tr.finish(rid)
        train_ids = tr.train_runs(parent, base, params, checkpoints, load_ckpt)
        for (algo, seed), e in evals.items():
            for q in QUALITIES:
                sel = e["quality"] == q
                ret = mean_ci95(per_task(e["returns"][sel], e["task_id"][sel]))
                suc = mean_ci95(per_task(e["success"][sel], e["task_id"][sel]))
                tags = {**base, "kind": "eval", "algo": algo, "quality": q, "seed": str(seed)}
                tags["train_run_id"] = train_ids[(algo, seed)]
                rid = tr.start(f"eval-{algo}-{q}-s{seed}", tags, {**params, "algo": algo, "seed": str(seed)}, parent)
                tr.metrics(
                    rid,
                    {
                        "return_mean": ret.mean,
                        "return_ci95": ret.ci95,
                        "success_rate": suc.mean,
                        "success_rate_ci95": suc.ci95,
                        "n_tasks": ret.n,
                        "deploy_episodes_per_s": e["episodes"] / e["seconds"],
                        **(eval_extra or {}).get((algo, seed), {}),
                    },
                )
                tr.finish(rid)
        for r in rows:
            rid = tr.start(
                f"summary-{r.algo}-{r.quality}",
                {**base, "kind": "summary", "algo": r.algo, "quality": r.quality, "seed": "all"},
                {**params, "algo": r.algo, "seed": "all"},
                parent,
            )
            tr.metrics(
                rid,
                {
                    "return_mean": r.return_.mean,
                    "return_ci95": r.return_.ci95,
                    "success_rate": r.success.mean,
                    "success_rate_ci95": r.success.ci95,
                    "n_units": r.return_.n,
                    "behavior_return_mean": r.behavior_return,
                    "context_return_mean": r.context_return,
                    "expert_return_mean": r.expert_return,
                    "sac_scratch_return_mean": r.sac_scratch_return,
                },
            )
            tr.finish(rid)
        (out / "results.md").write_text(
            format_table(rows) + "\n\nExperts\n\n" + format_experts(experts, manifest["splits"]) + "\n"
        )
        with open(out / "results.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                ["env", "setting", "algo", "quality", "return_mean", "return_ci95", "success_rate", "success_ci95", "n",
                 "behavior_return_mean", "behavior_success", "context_return_mean", "expert_return_mean",
                 "sac_scratch_return_mean"]
            )  # fmt: skip
            for r in rows:
                w.writerow(
                    [ENV, setting, r.algo, r.quality, r.return_.mean, r.return_.ci95, r.success.mean, r.success.ci95,
                     r.return_.n, r.behavior_return, r.behavior_success, r.context_return, r.expert_return,
                     r.sac_scratch_return]
                )  # fmt: skip
        results = {(r.algo, r.quality): r.return_ for r in rows}
        first = rows[0]
        plots.returns_by_quality(
            out / "returns_by_quality.png",
            f"Meta-World {m.env_name} {setting.upper().replace('PRL', '-PRL')} ({cfg.preset})",
            QUALITIES,
            algos,
            results,
            {q: results[("behavior", q)].mean for q in QUALITIES},
            first.expert_return,
            {f"SAC from scratch ({m.sac_scratch_episodes} episodes)": first.sac_scratch_return},
            optimum_label="SAC expert (converged)",
        )
        for name in ("results.md", "results.csv", "returns_by_quality.png"):
            tr.artifact(parent, out / name)
        for fig in figures:
            tr.artifact(parent, fig)
        if parent_metrics:
            tr.metrics(parent, parent_metrics)
        tr.metrics(parent, {f"return_mean.{r.algo}.{r.quality}": r.return_.mean for r in rows if r.quality != "-"})
        tr.metrics(parent, {"study_seconds": seconds})
        tr.finish(parent)
    except BaseException:
        tr.finish(parent, "FAILED")
        raise
    return parent


MUJOCO_STEPS_PER_S = 1300.0
"""Meta-World rollout steps a second over 2 Ray workers (the bench: 2,627 contexts of 150 steps in 299 s)."""


def expert_digests(m: MetaWorldConfig) -> tuple[str, ...]:
    """The cache keys of the SAC experts the study needs, one per task."""
    return tuple(sac_experts.expert_digest(m, task) for task in tasks_and_split(m)[0])


def cost(cfg: ExperimentConfig) -> estimate.StudyCost:
    """The study's work, for the sweep's time estimate (:mod:`icprl.estimate`)."""
    m = cfg.metaworld
    tokens = {"icpo": m.horizon + (m.train.icpo_queries or m.horizon)}
    steps_eval = m.n_test_tasks * m.eval_contexts_per_task * len(QUALITIES) * m.horizon
    trials = tuple(
        estimate.TrialCost(
            a,
            s,
            (estimate.Stage.of(a, m.model, m.train, tokens.get(a, m.horizon + m.queries_per_context)),),
            5 + steps_eval / 300,
        )
        for a in m.algos
        for s in cfg.seeds
    )
    data = 5 + m.n_tasks * m.contexts_per_task * m.horizon / MUJOCO_STEPS_PER_S
    return estimate.StudyCost(data, expert_digests(m), m.sac.max_steps, trials, 10)
