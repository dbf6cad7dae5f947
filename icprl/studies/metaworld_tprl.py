"""Meta-World reach T-PRL (section 7, Figure 3; appendices F, H, J; Algorithm 2).

SAC experts (the I-PRL study's, same cache) -> trajectory pairs of each task's 50 %-return checkpoint
labelled by Bradley-Terry on their returns -> ICRG (Gaussian R_psi, Q/V, DIT policy) and DP²T x seeds
-> deployment in MuJoCo on held-out tasks at three context qualities -> return and success rate,
the reward estimator's preference accuracy and reward correlation.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from icprl import estimate
from icprl.config import QUALITIES, ExperimentConfig, MetaWorldConfig, config_hash, from_dict, one_fit
from icprl.datasets import metaworld as mwdata
from icprl.datasets import mw_tprl as mtdata
from icprl.datasets.pairs import PairBatch
from icprl.deploy.metaworld import deploy_tokens
from icprl.deploy.preferences import preference_metrics
from icprl.models import transformer as tfm
from icprl.models.gaussian import GaussianPolicy
from icprl.models.reward_labels import label_rewards
from icprl.models.tprl import BoxCodec
from icprl.objectives import icrg as icrg_loss
from icprl.objectives.dpt import dpt_gaussian_loss
from icprl.pretrain import checkpoint, icrg
from icprl.report import builders, plots
from icprl.report.records import Evaluation, StudyReport
from icprl.report.summaries import metaworld_rows, reward_summaries
from icprl.store import io
from icprl.studies.base import Context, DataPlan, Experts, Say, TPRLStudyBase, Trials
from icprl.studies.metaworld_iprl import names_once_trained, stored_experts
from icprl.tasks import metaworld_reach as mw


def domain(cfg: ExperimentConfig, obs_dim: int, act_dim: int) -> icrg.Domain:
    """Meta-World's side of ICRG and DP²T: standardised, masked observations (``metaworld.policy_obs``)
    and raw actions; DIT's policy and DP²T are Gaussian N(a; T(s, D), gamma I) with a tanh mean, so
    eq. 14 weights the squared error ``||a - T(s, D)||^2 / (2 gamma)`` and DP²T minimises it at the
    expert's action."""
    m, t = cfg.metaworld, cfg.metaworld_tprl
    mask = torch.as_tensor(mw.policy_obs_mask(obs_dim, m.policy_obs))

    def codec(b: PairBatch | None) -> BoxCodec:
        c = BoxCodec(obs_dim, act_dim, mask)
        return c if b is None else c.set_normalisation([b.obs_1, b.obs_2])

    def dit_policy(b: PairBatch | None) -> nn.Module:
        p = GaussianPolicy("dpt", obs_dim, act_dim, m.horizon, t.model, t.reward_scale, mask)
        if b is not None:
            p.set_normalisation([b.obs_1, b.obs_2])
        return p

    def dit_loss(policy: nn.Module, core: nn.Module, d: icrg.ValueData, w: torch.Tensor) -> torch.Tensor:
        tokens = core.context_tokens(d.c_obs, d.c_next, action=d.c_action, reward=d.c_reward)  # type: ignore[operator]
        mean = policy(tokens, d.t_obs, tfm.full_visible(d.t_obs.shape[1], tokens.shape[1], tokens.device))
        return icrg_loss.weighted_gaussian_nll(mean, d.t_action, w, t.gamma)

    def dp2t_loss(mean: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return dpt_gaussian_loss(mean, action, t.gamma)

    spec = {"obs_dim": obs_dim, "act_dim": act_dim}
    return icrg.Domain(
        STUDY.name, m.horizon, t, mtdata.load, mtdata.open_split, codec, dit_policy, dit_loss, dp2t_loss, spec
    )


class MetaWorldTPRL(TPRLStudyBase):
    name, title, env, setting = "metaworld_tprl", "Meta-World reach T-PRL", "metaworld_reach", "tprl"
    algo_field, train_field = "metaworld_tprl.algos", "metaworld_tprl.train"
    sections = ("metaworld", "metaworld_tprl")

    def rows(self, cfg: ExperimentConfig) -> dict[str, dict[str, int]]:
        m, t = cfg.metaworld, cfg.metaworld_tprl
        return {mtdata.TABLE: mwdata.split_rows(m, t.pairs_per_task, t.eval_pairs_per_task)}

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        """The I-PRL study's experts (trained once per sweep), rollouts of pairs, DP²T and ICRG."""
        m, t = cfg.metaworld, cfg.metaworld_tprl
        steps_eval = m.n_test_tasks * t.eval_pairs_per_task * len(QUALITIES) * m.horizon
        trials = estimate.tprl_trials(
            t.algos, cfg.seeds, t.model, t.train_of, m.horizon, t.queries_per_context, 5 + steps_eval / 300
        )
        # a row is a pair: two trajectories
        steps = sum(self.rows(cfg)[mtdata.TABLE].values()) * 2 * m.horizon * estimate.TPRL_TRAJECTORY_COST
        data = 5 + steps / estimate.MUJOCO_STEPS_PER_S
        return estimate.StudyCost(data, mwdata.expert_digests(m), estimate.expected_sac_steps(m.sac), trials, 10)

    def stored_dataset(self, cfg: ExperimentConfig) -> str:
        """As the I-PRL study's: the dataset's digest once every expert is in storage, else empty."""
        made = stored_experts(cfg)
        return mtdata.dataset_digest(cfg, made) if made else ""

    def fit_names(self, cfg: ExperimentConfig) -> Mapping[tuple[str, int], str] | None:
        return names_once_trained(self, cfg)

    def prerequisites(self, cfg: ExperimentConfig) -> Experts:
        return Experts(cfg.metaworld, mwdata.tasks_and_split(cfg.metaworld)[0])

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        m, t = cfg.metaworld, cfg.metaworld_tprl
        tasks, splits = mwdata.tasks_and_split(m)
        say(
            f"data: {m.env_name}, {len(tasks)} tasks ({len(splits['train'])} pretraining, {len(splits['val'])} "
            f"validation, {len(splits['test'])} held out); {t.pairs_per_task} pairs per pretraining task from the "
            f"{t.pair_fraction:.0%} checkpoint, {t.eval_pairs_per_task} per held-out task and quality"
        )
        p = mtdata.plan(cfg, dict(experts))
        return DataPlan(p.digest, {mtdata.TABLE: list(p.shards)}, p.table, p.manifest, p)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        m, t = cfg.metaworld, cfg.metaworld_tprl
        tags = {
            a: config_hash(one_fit(cfg, self.algo_field, a).metaworld_tprl, m.policy_obs, plan.fit_key) for a in t.algos
        }
        names = {(a, s): f"{self.env}-{self.setting}-{a}-s{s}-{tags[a]}" for a in t.algos for s in cfg.seeds}
        return Trials(t.train, names)

    def domain_of(self, cfg: ExperimentConfig, dataset: Path) -> icrg.Domain:
        manifest = io.read_manifest(dataset)
        return domain(cfg, manifest["obs_dim"], manifest["act_dim"])

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        """One MuJoCo episode per held-out pair (mean actions). DP²T conditions on the pair; ICRG labels
        the pair's behavior trajectory with R_psi conditioned on the pair and acts on that
        reward-augmented trajectory (Algorithm 2), and reports R_psi's ``pref_accuracy`` /
        ``reward_pearson`` and a sample of (true, estimated) rewards for the figure."""
        ckpt = checkpoint.read(ckpt_dir, self.name)
        ck_cfg = from_dict(ExperimentConfig, ckpt["config"])
        models = icrg.load_models(domain(ck_cfg, ckpt["spec"]["obs_dim"], ckpt["spec"]["act_dim"]), ckpt)
        b, meta = mtdata.load(dataset, split)
        m = from_dict(MetaWorldConfig, ckpt["config"]["metaworld"])
        t0 = time.perf_counter()
        extra: dict[str, float] = {}
        points: dict[str, np.ndarray] = {}
        policy: Any = models["policy"]
        if ckpt["algo"] == "dp2t":

            def tokens(ids: list[int]) -> torch.Tensor:
                return policy.context_tokens(b.select(torch.as_tensor(ids)))
        else:
            reward = models["reward"]
            # Algorithm 2: label the behavior trajectory (with the gauge the policy was trained with)
            (rhat,) = label_rewards(reward, b, (b.traj(3),), ck_cfg.metaworld_tprl.reward_gauge)  # type: ignore[arg-type]
            extra = preference_metrics(reward, b, meta, rhat)  # type: ignore[arg-type]

            def tokens(ids: list[int]) -> torch.Tensor:
                i = torch.as_tensor(ids)
                return policy.context_tokens(b.obs_3[i], b.next_obs_3[i], action=b.action_3[i], reward=rhat[i])

            pick = np.random.default_rng(seed).permutation(rhat.numel())[:2000]
            centred = (rhat - rhat.mean(1, keepdim=True)).flatten().numpy()
            points = {"true": b.reward_3.flatten().numpy()[pick], "estimated": centred[pick]}
        returns, success = deploy_tokens(policy, tokens, len(b), meta.task, m, gain=cfg.eval.action_gain)
        return Evaluation(
            returns, meta.task_id, meta.quality, time.perf_counter() - t0, len(returns), success=success,
            metrics=extra, points=points,
        )  # fmt: skip

    def report(self, ctx: Context) -> StudyReport:
        cfg, m, t = ctx.cfg, ctx.cfg.metaworld, ctx.cfg.metaworld_tprl
        infos = mwdata.expert_infos(ctx.experts)
        splits = ctx.plan.info.splits
        meta = mtdata.load(ctx.dataset, "test")[1]
        rows = metaworld_rows(m, ctx.evals, t.algos, cfg.seeds, meta, infos, splits["test"])
        reward_metrics = reward_summaries(ctx.evals, cfg.seeds, t.algos)
        figures: tuple[Path, ...] = ()
        if "icrg" in t.algos:
            figures = (
                plots.reward_scatter(
                    ctx.out / "reward_estimates.png",
                    f"Meta-World {m.env_name} T-PRL: R_psi on held-out behavior trajectories ({cfg.preset})",
                    {s: dict(ctx.evals[("icrg", s)].points) for s in cfg.seeds},
                    {s: dict(ctx.evals[("icrg", s)].metrics) for s in cfg.seeds},
                ),
            )
        c = self.common(ctx, figures, {f"{k}_mean": v.mean for k, v in reward_metrics.items()})
        c = dataclasses.replace(c, extra_rows=builders.fit_rows(c, {"icrg": reward_metrics}, 1.0))
        return builders.metaworld(c, m, ctx.evals, rows, infos, splits, t.algos)


STUDY = MetaWorldTPRL()
