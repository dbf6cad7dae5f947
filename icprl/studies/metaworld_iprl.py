"""Meta-World reach I-PRL (section 7): SAC experts per task -> preference contexts of their
checkpoints -> DPT, DP²T and ICPO (eq. 11) x seeds -> offline deployment in MuJoCo on held-out
tasks -> return and success rate by context quality, against the converged expert and SAC from
scratch on each held-out task (the baseline)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from icprl import estimate
from icprl.behavior import sac_experts
from icprl.behavior.expert import Expert
from icprl.config import QUALITIES, ExperimentConfig, MetaWorldConfig, config_hash, from_dict, one_fit
from icprl.datasets import metaworld as mwdata
from icprl.deploy import metaworld as deploy
from icprl.models.gaussian import GaussianPolicy
from icprl.pretrain import checkpoint, losses
from icprl.pretrain.fit import Problem
from icprl.report import builders
from icprl.report.records import Evaluation, StudyReport
from icprl.report.summaries import fit_summaries, metaworld_rows
from icprl.store import io, storage
from icprl.studies.base import Context, DataPlan, Experts, Say, StudyBase, Trials
from icprl.tasks import metaworld_reach as mw

CONTEXT_KIND: dict[str, Literal["iprl", "dpt"]] = {"dpt": "dpt", "dp2t": "iprl", "icpo": "iprl"}


def build_policy(m: MetaWorldConfig, algo: str, obs_dim: int, act_dim: int) -> GaussianPolicy:
    if algo not in CONTEXT_KIND:
        raise ValueError(f"Meta-World trains one of {sorted(CONTEXT_KIND)}, not {algo!r}")
    mask = torch.as_tensor(mw.policy_obs_mask(obs_dim, m.policy_obs))
    return GaussianPolicy(CONTEXT_KIND[algo], obs_dim, act_dim, m.horizon, m.model, m.reward_scale, mask)


def problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    m = cfg.metaworld
    tc = m.train_of(algo)
    manifest = io.read_manifest(dataset)
    core = build_policy(m, algo, manifest["obs_dim"], manifest["act_dim"])
    train_data = mwdata.open_split(dataset, "train")
    core.set_normalisation(train_data.obs)
    core = core.to(device)

    def loss(policy: nn.Module, b: mwdata.MWBatch, training: bool) -> torch.Tensor:
        n_queries = tc.icpo_queries if training else 0
        return losses.gaussian(policy, core, b, algo, tc, m.gamma, n_queries)

    spec = {"algo": algo, "obs_dim": manifest["obs_dim"], "act_dim": manifest["act_dim"]}
    val_data = mwdata.open_split(dataset, "val")
    return Problem(STUDY.name, core, spec, train_data, val_data, loss, tc)


def visited_expert_actions(
    cfg: ExperimentConfig, dataset: str, task_id: np.ndarray, obs: np.ndarray
) -> np.ndarray | None:  # fmt: skip
    """The converged experts' deterministic actions ``(N, H, d)`` at the states ``obs (N, H, o)`` that
    deployment visited on tasks ``task_id (N,)``, read from this storage's experts (None where one is
    not there: a brought dataset's contexts have no experts of ours)."""
    names = io.read_manifest(dataset).get("experts", {})
    root = storage.join(storage.root(cfg.storage), "experts")
    out: np.ndarray | None = None
    for t in dict.fromkeys(task_id.tolist()):
        path = storage.join(root, names[str(t)]) if str(t) in names else None
        if path is None or not io.is_complete(path):
            return None
        rows = np.flatnonzero(task_id == t)
        acts = Expert.load(path).act(obs[rows].reshape(-1, obs.shape[-1]))
        if out is None:
            out = np.zeros((*obs.shape[:2], acts.shape[-1]), np.float32)
        out[rows] = acts.reshape(len(rows), obs.shape[1], -1)
    return out


def stored_experts(cfg: ExperimentConfig) -> dict[int, str] | None:
    """Every task's expert in ``cfg.storage`` (a retry's where attempt 0 missed the bar), or None unless all are."""
    return sac_experts.stored_experts(cfg.metaworld, mwdata.tasks_and_split(cfg.metaworld)[0], cfg.storage)


def names_once_trained(study: StudyBase, cfg: ExperimentConfig) -> Mapping[tuple[str, int], str] | None:
    """A Meta-World study's run names, from its data plan on the stored experts (None unless all are there)."""
    made = stored_experts(cfg)
    return study.trials(cfg, study.data(cfg, made, lambda _: None)).names if made else None  # type: ignore[attr-defined]


class MetaWorldIPRL(StudyBase):
    name, title, env, setting = "metaworld_iprl", "Meta-World reach I-PRL", "metaworld_reach", "iprl"
    algo_field, train_field = "metaworld.algos", "metaworld.train"
    sections = ("metaworld",)
    eval_splits = ("test", "val")

    def rows(self, cfg: ExperimentConfig) -> dict[str, dict[str, int]]:
        m = cfg.metaworld
        return {mwdata.TABLE: mwdata.split_rows(m, m.contexts_per_task, m.eval_contexts_per_task, val_eval=True)}

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        m = cfg.metaworld
        val = self.rows(cfg)[mwdata.TABLE]["val"]
        steps_eval = m.n_test_tasks * m.eval_contexts_per_task * len(QUALITIES) * m.horizon
        trials = tuple(
            estimate.TrialCost(
                a, s, (estimate.iprl_stage(a, m.model, m.train_of(a), m.horizon, m.queries_per_context, val),),
                5 + steps_eval / 300,
            )
            for a in m.algos
            for s in cfg.seeds
        )  # fmt: skip
        data = 5 + sum(self.rows(cfg)[mwdata.TABLE].values()) * m.horizon / estimate.MUJOCO_STEPS_PER_S
        return estimate.StudyCost(data, mwdata.expert_digests(m), estimate.expected_sac_steps(m.sac), trials, 10)

    def stored_dataset(self, cfg: ExperimentConfig) -> str:
        """The digest of the dataset the data stage will make, once every expert is in storage (a retry's
        where attempt 0 missed: not the config's alone), else empty; the estimate's check for a dataset
        made already."""
        made = stored_experts(cfg)
        return mwdata.dataset_digest(cfg.metaworld, made, cfg.data.teacher, cfg.eval.teacher) if made else ""

    def fit_names(self, cfg: ExperimentConfig) -> Mapping[tuple[str, int], str] | None:
        """Its fits' run names once every expert is in storage (they name the experts), else None."""
        return names_once_trained(self, cfg)

    def prerequisites(self, cfg: ExperimentConfig) -> Experts:
        m = cfg.metaworld
        if m.sac_scratch_episodes * m.horizon > m.sac.max_steps:
            raise ValueError(
                f"metaworld.sac_scratch_episodes={m.sac_scratch_episodes} needs {m.sac_scratch_episodes * m.horizon} "
                f"SAC steps, more than metaworld.sac.max_steps={m.sac.max_steps}"
            )
        return Experts(m, mwdata.tasks_and_split(m)[0])

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        m = cfg.metaworld
        tasks, splits = mwdata.tasks_and_split(m)
        say(
            f"data: {m.env_name}, {len(tasks)} tasks ({len(splits['train'])} pretraining, {len(splits['val'])} "
            f"validation, {len(splits['test'])} held out), SAC up to {m.sac.max_steps} steps each"
        )
        p = mwdata.plan(m, dict(experts), cfg.data.teacher, cfg.eval.teacher)
        return DataPlan(p.digest, {mwdata.TABLE: list(p.shards)}, p.table, p.manifest, p)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        m = cfg.metaworld
        tags = {a: config_hash(one_fit(cfg, self.algo_field, a).metaworld, plan.fit_key) for a in m.algos}
        names = {(a, s): f"{self.env}-{self.setting}-{a}-s{s}-{tags[a]}" for a in m.algos for s in cfg.seeds}
        return Trials(m.train, names)

    problem = staticmethod(problem)

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        ckpt = checkpoint.read(ckpt_dir, self.name)
        m = from_dict(MetaWorldConfig, ckpt["config"]["metaworld"])
        spec = ckpt["spec"]
        policy = build_policy(m, spec["algo"], spec["obs_dim"], spec["act_dim"])
        policy.load_state_dict(ckpt["state_dict"])
        policy.eval()
        batch, meta = mwdata.load(dataset, mwdata.DEPLOY_SPLITS[split])
        t0 = time.perf_counter()
        ep = deploy.deploy_offline(policy, batch, meta.task, m, gain=cfg.eval.action_gain)
        seconds = time.perf_counter() - t0
        metrics = deploy.query_actions(policy, batch, meta.quality)
        expert = visited_expert_actions(cfg, dataset, meta.task_id, ep.obs)
        if expert is not None:
            metrics |= deploy.closed_loop_by_quality(ep, expert, meta.quality)
        n = len(ep.returns)
        return Evaluation(ep.returns, meta.task_id, meta.quality, seconds, n, success=ep.success, metrics=metrics)

    def report(self, ctx: Context) -> StudyReport:
        cfg, m = ctx.cfg, ctx.cfg.metaworld
        infos = mwdata.expert_infos(ctx.experts)
        splits = ctx.plan.info.splits
        split = cfg.eval.split
        meta = mwdata.load(ctx.dataset, mwdata.DEPLOY_SPLITS[split])[1]
        rows = metaworld_rows(m, ctx.evals, m.algos, cfg.seeds, meta, infos, splits[split])
        c = self.common(ctx)
        # two groups: a brought dataset's evaluations (no experts of ours) and a resumed sweep's older
        # records carry the query-state figures without the closed-loop ones
        groups = [
            fit_summaries(ctx.evals, cfg.seeds, m.algos, n) for n in (deploy.ACTION_METRICS, deploy.CLOSED_LOOP_METRICS)
        ]
        fits = {a: {k: v for g in groups for k, v in g.get(a, {}).items()} for a in m.algos}
        c = dataclasses.replace(c, extra_rows=builders.fit_rows(c, fits))
        return builders.metaworld(c, m, ctx.evals, rows, infos, splits, m.algos)


STUDY = MetaWorldIPRL()
