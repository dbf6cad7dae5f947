"""The Meta-World reach T-PRL study (section 7, Figure 3; appendices F, H, J; Algorithm 2).

SAC experts (shared with the I-PRL study, same cache) -> trajectory pairs of each task's 50 %-return
checkpoint labelled by Bradley-Terry on their returns (Ray Data) -> ICRG (Gaussian R_psi, Q/V, DIT
policy) and DP²T x seeds (Ray Tune trials) -> deployment in MuJoCo on held-out tasks at three
context qualities -> table with return and success rate, the reward estimator's preference accuracy
and reward correlation, figures, MLflow runs. The ICRG/DP²T machinery is :mod:`icprl.tprl_study`'s;
this module supplies the continuous-control :class:`~icprl.tprl_study.Domain`, the data and the
deployment.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from icprl import estimate, plots, storage
from icprl import metaworld_study as mws
from icprl import tprl_study as ts
from icprl.config import QUALITIES, ExperimentConfig, MetaWorldConfig, config_hash, from_dict, to_dict
from icprl.data import io, schema
from icprl.data import mw_tprl as mtdata
from icprl.data.metaworld import PRETRAIN
from icprl.envs import metaworld_reach as mw
from icprl.models import transformer as tfm
from icprl.models.gaussian import GaussianPolicy
from icprl.models.tprl import BoxCodec
from icprl.objectives import icrg
from icprl.objectives.dpt import dpt_gaussian_loss
from icprl.stats import Summary

ENV, SETTING, STUDY = "metaworld_reach", "tprl", "metaworld_tprl"
Progress = Callable[[str], None]
MW_DATA_FIELDS = (
    "env_name", "horizon", "n_tasks", "n_test_tasks", "n_val_tasks", "split_seed", "sac", "checkpoint_fractions",
    "quality_fractions", "data_seed",
)  # fmt: skip
"""The MetaWorldConfig fields this study's dataset depends on (with ``metaworld_tprl``'s data fields)."""
TPRL_DATA_FIELDS = ("pair_fraction", "pairs_per_task", "eval_pairs_per_task", "bt_temperature", "queries_per_context")


class Meta(NamedTuple):
    """Per-pair bookkeeping; the field names :func:`icprl.metaworld_study.references` reads, plus
    ``partner`` (another row of the same task: the conditioning pair in training)."""

    task_id: np.ndarray
    task: np.ndarray
    quality: np.ndarray
    partner: np.ndarray
    context_return: np.ndarray
    context_success: np.ndarray
    behavior_return: np.ndarray
    behavior_success: np.ndarray


# -------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Plan:
    digest: str
    cfg: ExperimentConfig
    tasks: np.ndarray
    splits: dict[str, list[int]]
    experts: dict[int, str]
    shards: tuple[mtdata.MWTPRLShard, ...]
    dims: tuple[int, int]

    def table(self, shard: mtdata.MWTPRLShard) -> Any:
        m, t = self.cfg.metaworld, self.cfg.metaworld_tprl
        return mtdata.shard_table(shard, m, t, self.experts[shard.task_id], self.tasks[shard.task_id])

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "hash": self.digest,
            "study": STUDY,
            "metaworld": to_dict(self.cfg.metaworld),
            "metaworld_tprl": to_dict(self.cfg.metaworld_tprl),
            "tasks": self.tasks.tolist(),
            "splits": self.splits,
            "experts": {str(k): storage.name(v) for k, v in self.experts.items()},
            "obs_dim": self.dims[0],
            "act_dim": self.dims[1],
            "row_counts": row_counts,
            "generation_seconds": round(seconds, 2),
        }


def plan(cfg: ExperimentConfig, experts: dict[int, str]) -> Plan:
    """Shards of the dataset (100 pairs at most each), given every task's trained expert."""
    m, t = cfg.metaworld, cfg.metaworld_tprl
    for f in (t.pair_fraction, *m.quality_fractions):
        if f not in m.checkpoint_fractions:
            raise ValueError(
                f"metaworld_tprl: checkpoint fraction {f} is used but not in metaworld.checkpoint_fractions "
                f"{m.checkpoint_fractions}"
            )
    tasks, splits = mws.tasks_and_split(m)
    shards = []
    per_shard = 100
    for j, split in enumerate(("train", "val")):
        for task in splits[split]:
            for c, lo in enumerate(range(0, t.pairs_per_task, per_shard)):
                n = min(per_shard, t.pairs_per_task - lo)
                shards.append(
                    mtdata.MWTPRLShard(split, task, PRETRAIN, t.pair_fraction, n, (m.data_seed, 11, j, task, c))
                )
    for task in splits["test"]:
        for qi, (q, f) in enumerate(zip(QUALITIES, m.quality_fractions, strict=True)):
            shards.append(mtdata.MWTPRLShard("test", task, q, f, t.eval_pairs_per_task, (m.data_seed, 12, task, qi)))
    data = {
        "metaworld": {k: v for k, v in to_dict(m).items() if k in MW_DATA_FIELDS},
        "metaworld_tprl": {k: v for k, v in to_dict(t).items() if k in TPRL_DATA_FIELDS},
    }
    expert_hashes = [storage.name(experts[i]) for i in range(len(tasks))]
    digest = config_hash(
        data, {"schema_version": schema.SCHEMA_VERSION, "table": mtdata.TABLE, "experts": expert_hashes}
    )
    return Plan(digest, cfg, tasks, splits, experts, tuple(shards), mw.spaces(m.env_name))


def load(path: Path, split: str) -> tuple[ts.PairBatch, Meta]:
    """The pairs of one split as tensors (actions continuous), rows sorted by (task, index)."""
    manifest = io.read_manifest(path)
    m, t = manifest["metaworld"], manifest["metaworld_tprl"]
    expected = mtdata.mw_tprl_schema(m["horizon"], t["queries_per_context"], manifest["obs_dim"], manifest["act_dim"])
    tab = io.read_table(path, mtdata.TABLE, split, expected=expected)
    order = np.lexsort((schema.column_numpy(tab, "context_idx"), schema.column_numpy(tab, "task_id")))
    tab = tab.take(order)
    col = lambda n: schema.column_numpy(tab, n)  # noqa: E731
    batch = ts.PairBatch(**{f: torch.from_numpy(np.array(col(f), dtype=np.float32)) for f in ts.PairBatch._fields})
    task_id = col("task_id").astype(np.int64)
    partner = ts.same_task_partners(task_id)
    f64 = lambda n: col(n).astype(np.float64)  # noqa: E731
    meta = Meta(
        task_id, f64("task"), col("quality").astype(str), partner, (f64("return_1") + f64("return_2")) / 2,
        (f64("success_1") + f64("success_2")) / 2, f64("return_3"), f64("success_3"),
    )  # fmt: skip
    return batch, meta


# --------------------------------------------------------------------------------------- models
def domain(cfg: ExperimentConfig, obs_dim: int, act_dim: int) -> ts.Domain:
    """Meta-World's side of ICRG and DP²T: standardised, masked observations (``metaworld.policy_obs``)
    and raw actions; DIT's policy and DP²T are Gaussian N(a; T(s, D), gamma I) with a tanh mean, so
    eq. 14 weights the squared error ``||a - T(s, D)||^2 / (2 gamma)`` and DP²T minimises it at the
    expert's action."""
    m, t = cfg.metaworld, cfg.metaworld_tprl
    mask = torch.as_tensor(mw.policy_obs_mask(obs_dim, m.policy_obs))

    def codec(b: ts.PairBatch | None) -> BoxCodec:
        c = BoxCodec(obs_dim, act_dim, mask)
        return c if b is None else c.set_normalisation(torch.cat([b.obs_1, b.obs_2]))

    def dit_policy(b: ts.PairBatch | None) -> nn.Module:
        p = GaussianPolicy("dpt", obs_dim, act_dim, m.horizon, t.model, t.reward_scale, mask)
        if b is not None:
            p.set_normalisation(torch.cat([b.obs_1, b.obs_2]).cpu())
        return p

    def dit_loss(policy: nn.Module, core: nn.Module, d: ts.ValueData, w: torch.Tensor) -> torch.Tensor:
        tokens = core.context_tokens(d.c_obs, d.c_next, action=d.c_action, reward=d.c_reward)  # type: ignore[operator]
        mean = policy(tokens, d.t_obs, tfm.full_visible(d.t_obs.shape[1], tokens.shape[1], tokens.device))
        return icrg.weighted_gaussian_nll(mean, d.t_action, w, t.gamma)

    def dp2t_loss(mean: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return dpt_gaussian_loss(mean, action, t.gamma)

    spec = {"obs_dim": obs_dim, "act_dim": act_dim}
    return ts.Domain(STUDY, m.horizon, t, load, codec, dit_policy, dit_loss, dp2t_loss, spec)


def dataset_domain(cfg: ExperimentConfig, dataset: Path) -> ts.Domain:
    manifest = io.read_manifest(dataset)
    return domain(cfg, manifest["obs_dim"], manifest["act_dim"])


# ------------------------------------------------------------------------------------- evaluation
def evaluate_checkpoint(checkpoint: str | Path, dataset: str | Path, seed: int) -> dict[str, Any]:
    """Deploy one fit on every held-out pair, one MuJoCo episode each (mean actions). DP²T conditions
    on the pair; ICRG labels the pair's behavior trajectory with R_psi conditioned on the pair and
    acts on that reward-augmented trajectory (Algorithm 2). ICRG also reports the reward estimator's
    ``pref_accuracy`` / ``reward_pearson`` on the held-out pairs and a sample of (true, estimated)
    rewards for the figure."""
    from icprl import train

    ckpt = torch.load(storage.local(checkpoint) / train.CHECKPOINT_FILE, map_location="cpu", weights_only=False)
    cfg = from_dict(ExperimentConfig, ckpt["config"])
    dom = domain(cfg, ckpt["spec"]["obs_dim"], ckpt["spec"]["act_dim"])
    models = ts.load_models(dom, ckpt)
    b, meta = load(dataset, "test")
    m = from_dict(MetaWorldConfig, ckpt["config"]["metaworld"])
    t0 = time.perf_counter()
    extra: dict[str, float] = {}
    points: dict[str, np.ndarray] = {}
    policy = models["policy"]
    if ckpt["algo"] == "dp2t":
        tokens = lambda ids: policy.context_tokens(b.select(torch.as_tensor(ids)))  # type: ignore[operator]  # noqa: E731
    else:
        reward = models["reward"]
        # Algorithm 2: label the behavior trajectory (with the gauge the policy was trained with)
        (rhat,) = ts.label_rewards(reward, b, (b.traj(3),), cfg.metaworld_tprl.reward_gauge)
        extra = ts.preference_metrics(reward, b, meta, rhat)  # type: ignore[arg-type]

        def tokens(ids: list[int]) -> torch.Tensor:
            i = torch.as_tensor(ids)
            return policy.context_tokens(b.obs_3[i], b.next_obs_3[i], action=b.action_3[i], reward=rhat[i])  # type: ignore[operator]

        pick = np.random.default_rng(seed).permutation(rhat.numel())[:2000]
        centred = (rhat - rhat.mean(1, keepdim=True)).flatten().numpy()
        points = {"true": b.reward_3.flatten().numpy()[pick], "estimated": centred[pick]}
    returns, success = mws.deploy_tokens(policy, tokens, len(b), meta.task, m)
    return {
        "returns": returns,
        "success": success,
        "task_id": meta.task_id,
        "quality": meta.quality,
        "seconds": time.perf_counter() - t0,
        "episodes": len(returns),
        "metrics": extra,
        "reward_points": points,
    }


# ------------------------------------------------------------------------------------------ study
@dataclass(frozen=True)
class MWTPRLResult:
    rows: tuple[mws.Row, ...]
    reward_metrics: dict[str, Summary]
    experts: tuple[dict[str, Any], ...]
    parent_run_id: str
    dataset: Path
    seconds: float


def steps(
    cfg: ExperimentConfig, progress: Progress = print, resume: bool = False, tags: dict[str, str] | None = None
) -> Generator[Any, Any, MWTPRLResult]:
    """The study as a generator: experts and data, then it yields its ``TrialBatch`` and receives the
    trials' checkpoints and evaluations, then logs to MLflow and returns its result."""
    from icprl import distributed

    t0 = time.perf_counter()
    stamp = lambda: f"[{time.perf_counter() - t0:6.0f}s]"  # noqa: E731
    m, t = cfg.metaworld, cfg.metaworld_tprl
    root = storage.root(cfg.storage)
    tasks, splits = mws.tasks_and_split(m)
    progress(
        f"{stamp()} metaworld tprl: {m.env_name}, {len(tasks)} tasks ({len(splits['train'])} pretraining, "
        f"{len(splits['val'])} validation, {len(splits['test'])} held out); {t.pairs_per_task} pairs per "
        f"pretraining task from the {t.pair_fraction:.0%} checkpoint, {t.eval_pairs_per_task} per held-out task "
        "and quality"
    )
    experts = distributed.train_experts(m, tasks, storage.join(root, "experts"), progress)
    infos = [{**io.read_manifest(experts[i]), "path": experts[i]} for i in range(len(tasks))]
    p = plan(cfg, experts)
    dataset = distributed.build_study_table(root, mtdata.TABLE, p)
    manifest = io.read_manifest(dataset)
    progress(f"{stamp()} metaworld tprl data: {dataset} ({manifest['row_counts']} rows)")

    device = distributed.resolve_device(t.train.device)
    jobs = [(a, s) for a in t.algos for s in cfg.seeds]
    tag = config_hash(t, m.policy_obs, list(cfg.seeds), p.digest)
    run_name = lambda job: f"{ENV}-{SETTING}-{job[0]}-s{job[1]}-{tag}"  # noqa: E731
    checkpoints, evals = yield distributed.TrialBatch(
        to_dict(cfg), jobs, dataset, device, STUDY, t.train,
        lambda job, ck: distributed.evaluate(evaluate_checkpoint, ck, dataset, job[1]),
        run_name, progress, resume,
    )  # fmt: skip
    meta = load(dataset, "test")[1]
    rows = mws.summarise(cfg, evals, meta, infos, splits, algos=t.algos)
    reward_metrics = ts.reward_summaries(evals, cfg.seeds, t.algos)
    out = Path(tempfile.mkdtemp(prefix="icprl-mwtprl-"))
    figures: tuple[Path, ...] = ()
    if "icrg" in t.algos:
        figures = (
            plots.reward_scatter(
                out / "reward_estimates.png",
                f"Meta-World {m.env_name} T-PRL: R_psi on held-out behavior trajectories ({cfg.preset})",
                {s: evals[("icrg", s)]["reward_points"] for s in cfg.seeds},
                {s: evals[("icrg", s)]["metrics"] for s in cfg.seeds},
            ),
        )
    parent = mws._log(
        cfg, rows, checkpoints, evals, infos, manifest, dataset, time.perf_counter() - t0, tags or {},
        study=STUDY, setting=SETTING, algos=t.algos,
        load_ckpt=lambda ck: torch.load(Path(ck) / "policy.pt", map_location="cpu", weights_only=False),
        eval_extra={job: e["metrics"] for job, e in evals.items()},
        parent_metrics={f"{k}_mean": v.mean for k, v in reward_metrics.items()}, figures=figures,
    )  # fmt: skip
    return MWTPRLResult(tuple(rows), reward_metrics, tuple(infos), parent, dataset, time.perf_counter() - t0)


def cost(cfg: ExperimentConfig) -> estimate.StudyCost:
    """The study's work, for the sweep's time estimate (:mod:`icprl.estimate`): the I-PRL study's
    experts (trained once per sweep), rollouts of pairs, DP²T and ICRG."""
    m, t = cfg.metaworld, cfg.metaworld_tprl
    steps_eval = m.n_test_tasks * t.eval_pairs_per_task * len(QUALITIES) * m.horizon
    trials = estimate.tprl_trials(
        t.algos, cfg.seeds, t.model, t.train, m.horizon, t.queries_per_context, 5 + steps_eval / 300
    )
    data = 5 + m.n_tasks * t.pairs_per_task * 2 * m.horizon / mws.MUJOCO_STEPS_PER_S
    return estimate.StudyCost(data, mws.expert_digests(m), m.sac.max_steps, trials, 10)
