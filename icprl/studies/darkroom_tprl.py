"""DarkRoom T-PRL (section 6.2; appendices F, H, J; Algorithm 2).

Data: pairs of rollouts of a calibrated mixture, labelled by Bradley-Terry on their returns.
ICRG (:mod:`icprl.pretrain.icrg`, one fit per seed, three stages) and DP²T. Deployment
(Algorithm 2): R_psi, conditioned on the test pair, labels a behavior trajectory of the test task;
the DIT policy acts on that reward-augmented context. DP²T conditions on the pair itself. The
Bayes-optimal in-context estimator's preference accuracy (:mod:`icprl.report.bayes_bound`) is
R_psi's ceiling.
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
from icprl.config import QUALITIES, ExperimentConfig, config_hash, from_dict, one_fit, to_dict
from icprl.datasets import build, imported
from icprl.datasets import tprl as tdata
from icprl.datasets.loader import ContextBatch
from icprl.deploy.darkroom import deploy_offline, reference_returns
from icprl.deploy.preferences import preference_metrics
from icprl.models import transformer as tfm
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.models.reward_labels import label_rewards
from icprl.models.tprl import GridCodec
from icprl.objectives import icrg as icrg_loss
from icprl.objectives.dpt import dpt_loss
from icprl.pretrain import checkpoint, icrg
from icprl.report import bayes_bound, builders, plots
from icprl.report.records import Evaluation, StudyReport
from icprl.report.stats import summarize
from icprl.report.summaries import reward_summaries
from icprl.store import io, schema
from icprl.studies.base import Context, DataPlan, Say, TPRLStudyBase, Trials
from icprl.tasks import darkroom as dr


def domain(cfg: ExperimentConfig) -> icrg.Domain:
    """DarkRoom's side of ICRG and DP²T: grid states and actions, a categorical DIT policy."""
    t = cfg.tprl
    size, horizon = cfg.env.size, cfg.env.horizon

    def policy(_: Any) -> nn.Module:
        return DiscretePolicy(PolicySpec("dpt", size, dr.N_ACTIONS, horizon), t.model)

    def loss(policy: nn.Module, core: nn.Module, d: icrg.ValueData, w: torch.Tensor) -> torch.Tensor:
        ctx = ContextBatch(d.c_obs, d.c_next, d.t_obs, d.t_action, action=d.c_action, reward=d.c_reward)
        tokens = core.context_tokens(ctx)  # type: ignore[operator]
        logits = policy(tokens, d.t_obs, tfm.full_visible(d.t_obs.shape[1], tokens.shape[1], tokens.device))
        return icrg_loss.weighted_nll(logits, d.t_action, w)

    codec = lambda _: GridCodec(size, dr.N_ACTIONS)  # noqa: E731
    return icrg.Domain(
        STUDY.name, horizon, t, tdata.load, tdata.open_split, codec, policy, loss, dpt_loss, {"size": size}
    )


def bayes_reference(dataset: str, cfg: ExperimentConfig, split: str = "test") -> tuple[float, int]:
    """``pref_accuracy`` of the Bayes-optimal in-context estimator on the pairs of ``split`` (the held-out
    ones by default) and the number of pairs it scored: the ceiling for R_psi's."""
    b, m = tdata.load(dataset, split)
    calibration = io.read_manifest(dataset)["calibration"]
    n = lambda x: x.numpy()  # noqa: E731
    post = bayes_bound.goal_posterior(
        (n(b.obs_1), n(b.obs_2)), (n(b.action_1), n(b.action_2)), (n(b.next_obs_1), n(b.next_obs_2)), n(b.label),
        [calibration[q]["p"] for q in QUALITIES], cfg.env.size, cfg.tprl.bt_temperature,
    )  # fmt: skip
    r1, r2 = (bayes_bound.goal_returns(n(x), cfg.env.size) for x in (b.next_obs_1, b.next_obs_2))
    true = (n(b.reward_1.sum(1)), n(b.reward_2.sum(1)))
    return bayes_bound.bayes_pref_accuracy(post, r1, r2, *true, m.task_id, m.quality, ranking_contexts(cfg, split))


def ranking_contexts(cfg: ExperimentConfig, split: str) -> int | None:
    """Pairs of each task and quality that condition R_psi's (and the Bayes bound's) ranking of the others:
    all of a held-out task's, as many of a validation task's (100 pairs) as a held-out one has."""
    return None if split == "test" else cfg.tprl.eval_pairs_per_task


class DarkRoomTPRL(TPRLStudyBase):
    name, title, env, setting = "darkroom_tprl", "DarkRoom T-PRL", "darkroom", "tprl"
    algo_field, train_field = "tprl.algos", "tprl.train"
    sections = ("env", "data", "eval", "tprl")
    eval_splits = ("test", "val")

    def rows(self, cfg: ExperimentConfig) -> dict[str, dict[str, int]]:
        t = cfg.tprl
        return {tdata.TABLE: build.split_rows(cfg.env, cfg.data, t.pairs_per_task, t.eval_pairs_per_task)}

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        t = cfg.tprl
        pairs = build.split_rows(cfg.env, cfg.data, t.pairs_per_task, t.eval_pairs_per_task)[cfg.eval.split]
        episodes = pairs * cfg.eval.episodes_per_context
        trials = estimate.tprl_trials(
            t.algos, cfg.seeds, t.model, t.train_of, cfg.env.horizon, t.queries_per_context, 3 + episodes / 400
        )
        return estimate.StudyCost(5 + (cfg.env.n_tasks * t.pairs_per_task) / 2000, (), 0, trials, 10)

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        t = cfg.tprl
        say(
            f"data: {t.pairs_per_task} pairs per pretraining task, "
            f"{t.eval_pairs_per_task} per held-out task and quality"
        )
        p, make = tdata.plan(cfg)
        return DataPlan(p.digest, {tdata.TABLE: list(p.shards)}, make, p.manifest, p)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        t = cfg.tprl
        tags = {a: config_hash(c.env, c.data, c.tprl) for a in t.algos for c in (one_fit(cfg, self.algo_field, a),)}
        names = {(a, s): f"{self.env}-{self.setting}-{a}-s{s}-{tags[a]}" for a in t.algos for s in cfg.seeds}
        return Trials(t.train, names)

    def layout(self, cfg: ExperimentConfig, folder: Path) -> imported.Layout:
        """Labelled trajectory pairs (``tprl``), each with a third behavior trajectory, on DarkRoom goals."""
        n_q = imported.list_size(folder, tdata.TABLE, "query_obs") or cfg.tprl.queries_per_context
        size, n_actions = cfg.env.size, dr.N_ACTIONS
        cells = f"DarkRoom cells are 0..{size - 1} (env.size = {size})"
        acts = f"DarkRoom has {n_actions} actions"
        grid = ["task", "query_obs", *(f"{c}_{k}" for k in tdata.TRAJS for c in ("obs", "next_obs"))]
        checks = (
            *(imported.Check(c, "range", 0, size, why=cells) for c in grid),
            *(imported.Check(c, "range", 0, n_actions, why=acts) for c in ["query_action",
              *(f"action_{k}" for k in tdata.TRAJS)]),
            imported.Check("label", "binary", why="1: trajectory 1 preferred"),
        )  # fmt: skip
        horizon = f"trajectories are env.horizon = {cfg.env.horizon} steps (--set env.horizon=N for yours)"
        hints = {f"{c}_{k}": horizon for k in tdata.TRAJS for c in ("obs", "next_obs", "action", "reward")}
        hints["query_obs"] = hints["query_action"] = "every row has the first row's number of query states"
        table = {tdata.TABLE: tdata.tprl_schema(cfg.env.horizon, n_q)}
        return imported.Layout(self.name, table, {tdata.TABLE: checks}, hints=hints)

    def check_imported(self, cfg: ExperimentConfig, brought: imported.Brought) -> dict[str, Any]:
        tab = brought.tables[tdata.TABLE]
        for k in tdata.TRAJS:
            act = schema.column_numpy(tab, f"action_{k}")
            imported.check_moves(brought, tdata.TABLE, f"obs_{k}", act, f"next_obs_{k}", cfg.env.size, f"action_{k}")
        q = tab.schema.field("query_obs").type.list_size
        tprl = {"queries": q, "table": tdata.TABLE, "schema_version": schema.SCHEMA_VERSION}
        return {"study": self.name, "env": to_dict(cfg.env), "data": to_dict(cfg.data), "tprl": tprl}

    def domain_of(self, cfg: ExperimentConfig, dataset: Path) -> icrg.Domain:
        return domain(cfg)

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        ckpt = checkpoint.read(ckpt_dir, self.name)
        models = icrg.load_models(domain(from_dict(ExperimentConfig, ckpt["config"])), ckpt)
        b, m = tdata.load(dataset, split)
        goals = np.asarray(io.read_manifest(dataset)["goals"], dtype=np.int64)[m.task_id]
        t0 = time.perf_counter()
        extra: dict[str, float] = {}
        contexts: Any = b
        if ckpt["algo"] != "dp2t":
            reward = models["reward"]
            # Algorithm 2: label the behavior trajectory (with the gauge the policy was trained with)
            (rhat,) = label_rewards(reward, b, (b.traj(3),), ckpt["config"]["tprl"]["reward_gauge"])  # type: ignore[arg-type]
            extra = preference_metrics(reward, b, m, rhat, ranking_contexts(cfg, split))  # type: ignore[arg-type]
            contexts = ContextBatch(b.obs_3, b.next_obs_3, b.query_obs, b.query_action, action=b.action_3, reward=rhat)
        returns = deploy_offline(
            models["policy"], contexts, goals, cfg.eval.episodes_per_context, cfg.env.start,  # type: ignore[arg-type]
            cfg.eval.action_selection, seed=30_000 + seed,
        )  # fmt: skip
        return Evaluation(
            returns, m.task_id, m.quality, time.perf_counter() - t0, returns.size, context_return=m.context_return,
            metrics=extra,
        )  # fmt: skip

    def report(self, ctx: Context) -> StudyReport:
        cfg, t, split = ctx.cfg, ctx.cfg.tprl, ctx.cfg.eval.split
        where = "held-out" if split == "test" else "validation"
        reward_metrics = reward_summaries(ctx.evals, cfg.seeds, t.algos)
        if imported.is_imported(ctx.manifest):
            # no calibrated mixtures: the behavior line is the pairs' own returns, and the Bayes bound
            # (a posterior over goals under those mixtures) does not exist
            contexts = tdata.load(ctx.dataset, split)[1]
            behavior, optimum = reference_returns(dict(ctx.manifest), cfg, contexts=contexts, split=split)
            bound = float("nan")
        else:
            behavior, optimum = reference_returns(dict(ctx.manifest), cfg, split=split)
            # after the trials, not before: the driver computes it while nothing waits on it
            bound, bound_pairs = bayes_reference(ctx.dataset, cfg, split)
            ctx.say(f"Bayes-optimal in-context pref_accuracy {bound:.3f} on {bound_pairs} {where} pairs")
        figures = []
        if reward_metrics:
            figures.append(
                plots.reward_estimates(
                    ctx.out / "reward_estimates.png",
                    f"DarkRoom T-PRL: R_psi on {where} behavior trajectories ({cfg.preset})",
                    {s: dict(ctx.evals[("icrg", s)].metrics) for s in cfg.seeds},
                )
            )
        metrics = {**{f"{k}_mean": v.mean for k, v in reward_metrics.items()}, "pref_accuracy_bayes": bound}
        c = self.common(ctx, tuple(figures), metrics)
        c = dataclasses.replace(c, extra_rows=builders.fit_rows(c, {"icrg": reward_metrics}, 1.0))
        behavior_s = {q: summarize(v) for q, v in behavior.items()}
        return builders.darkroom(c, ctx.evals, t.algos, cfg.seeds, behavior_s, summarize(optimum))


STUDY = DarkRoomTPRL()
