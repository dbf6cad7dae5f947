"""DarkRoom I-PRL (section 6.1, Figure 2): calibrated behavior mixtures -> preference contexts ->
DPT (reward oracle), DP²T and ICPO x seeds -> offline deployment on held-out goals -> returns by
context quality against the optimum."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from icprl import estimate
from icprl.config import QUALITIES, ExperimentConfig, ModelConfig, config_hash, fit_config, from_dict, one_fit, to_dict
from icprl.datasets import build, imported, loader
from icprl.deploy.darkroom import deploy_offline, reference_returns
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.pretrain import checkpoint, losses
from icprl.pretrain.fit import Problem
from icprl.report import builders
from icprl.report.records import Evaluation, StudyReport
from icprl.report.stats import summarize
from icprl.store import io, schema
from icprl.studies.base import Context, DataPlan, Say, StudyBase, Trials
from icprl.tasks import registry, teachers

CONTEXT_TABLE: dict[str, Literal["iprl", "dpt"]] = {"dpt": "dpt", "dp2t": "iprl", "icpo": "iprl"}
"""Which dataset table each method pretrains on (DPT: rewards; DP²T and ICPO: preferences)."""


def policy_spec(cfg: ExperimentConfig, algo: str) -> PolicySpec:
    if algo not in CONTEXT_TABLE:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {sorted(CONTEXT_TABLE)}")
    n_actions = registry.get(cfg.env.name).n_actions
    return PolicySpec(
        context_kind=CONTEXT_TABLE[algo], grid_size=cfg.env.size, n_actions=n_actions, horizon=cfg.env.horizon
    )


def problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    table = CONTEXT_TABLE[algo]
    spec = policy_spec(cfg, algo)
    core = DiscretePolicy(spec, cfg.model).to(device)

    def loss(policy: nn.Module, b: loader.ContextBatch, training: bool) -> torch.Tensor:
        return losses.darkroom(policy, core, b, algo, cfg.train, cfg.train.icpo_queries if training else 0)

    train_data, val_data = loader.open_split(dataset, table, "train"), loader.open_split(dataset, table, "val")
    return Problem(STUDY.name, core, dataclasses.asdict(spec), train_data, val_data, loss, cfg.train)


def load_policy(ckpt_dir: str | Path) -> tuple[DiscretePolicy, dict[str, Any]]:
    ckpt = checkpoint.read(ckpt_dir, STUDY.name)
    policy = DiscretePolicy(PolicySpec(**ckpt["spec"]), from_dict(ModelConfig, ckpt["config"]["model"]))
    policy.load_state_dict(ckpt["state_dict"])
    return policy.eval(), ckpt


class DarkRoomIPRL(StudyBase):
    name, title, env, setting = "darkroom_iprl", "DarkRoom I-PRL", "darkroom", "iprl"
    algo_field, train_field = "algos", "train"
    eval_splits = ("test", "val")
    teacher_scale, online_contexts = True, True
    sections = ("env", "data", "model", "train", "eval", "algos")

    def rows(self, cfg: ExperimentConfig) -> dict[str, dict[str, int]]:
        return dict.fromkeys(schema.TABLES, build.split_rows(cfg.env, cfg.data, cfg.data.contexts_per_task))

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        h, d = cfg.env.horizon, cfg.data
        val = build.split_rows(cfg.env, d, d.contexts_per_task)["val"]
        episodes = cfg.env.n_test_tasks * d.eval_contexts_per_task * len(QUALITIES) * cfg.eval.episodes_per_context
        trials = tuple(
            estimate.TrialCost(
                a,
                s,
                (estimate.iprl_stage(a, cfg.model, cfg.train, h, d.queries_per_context or h + 1, val),),
                3 + episodes / 400,
            )
            for a in cfg.algos
            for s in cfg.seeds
        )
        return estimate.StudyCost(5 + cfg.env.n_tasks * d.contexts_per_task / 5000, (), 0, trials)

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        plan = build.plan(cfg.env, cfg.data, cfg.eval.teacher)
        say(
            "data: behavior policies calibrated: "
            + ", ".join(
                f"{q} p = {c.p:.3f} ({c.measured_fraction:.3f} of optimum, target {c.target})"
                for q, c in zip(QUALITIES, plan.calibration, strict=True)
            )
        )
        tables = {t: [s for s in plan.specs if s.table == t] for t in schema.TABLES}
        return DataPlan(plan.digest, tables, functools.partial(build.run_spec, plan), plan.manifest, plan)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        # fits do not depend on the eval section, nor DPT's (reward contexts) on data.teacher, nor on the other
        # algorithms and seeds of the sweep: variants share them
        clean = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, teacher=teachers.DEFAULT))
        tags = {
            a: config_hash(
                fit_config(one_fit(clean if CONTEXT_TABLE.get(a) == "dpt" else cfg, self.algo_field, a), self.sections)
            )
            for a in cfg.algos
        }
        names = {(a, s): f"{self.env}-{self.setting}-{a}-s{s}-{tags[a]}" for a in cfg.algos for s in cfg.seeds}
        return Trials(cfg.train, names)

    problem = staticmethod(problem)

    def layout(self, cfg: ExperimentConfig, folder: Path) -> imported.Layout:
        """I-PRL steps (``iprl``) and, for DPT, reward contexts (``dpt``) on DarkRoom goals."""
        n_q = imported.list_size(folder, "iprl", "query_obs") or cfg.data.queries_per_context or cfg.env.horizon + 1
        dims = schema.Dims(cfg.env.horizon, n_q, 2, 2, 0)
        size, n_actions = cfg.env.size, registry.get(cfg.env.name).n_actions
        cells = f"DarkRoom cells are 0..{size - 1} (env.size = {size})"
        acts = f"DarkRoom has {n_actions} actions"
        common = [imported.Check(c, "range", 0, size, why=cells) for c in ("task", "obs", "next_obs", "query_obs")]
        common += [imported.Check("query_action", "range", 0, n_actions, why=acts)]
        checks = {
            "iprl": (*common, *(imported.Check(c, "range", 0, n_actions, why=acts) for c in ("action_a", "action_b")),
                     imported.Check("label", "preference", why="1: action_a preferred, 0: action_b, 0.5: a tie, "
                                    "NaN: not labelled")),
            "dpt": (*common, imported.Check("action", "range", 0, n_actions, why=acts),
                    imported.Check("reward", "finite")),
        }  # fmt: skip
        horizon = f"contexts are env.horizon = {cfg.env.horizon} steps (--set env.horizon=N for yours)"
        hints = dict.fromkeys(("obs", "next_obs", "action_a", "action_b", "label", "action", "reward"), horizon)
        hints["query_obs"] = hints["query_action"] = "every row has the first row's number of query states"
        return imported.Layout(
            self.name, {t: schema.schema(t, dims) for t in schema.TABLES}, checks, frozenset({"dpt"}), hints=hints
        )

    def check_imported(self, cfg: ExperimentConfig, brought: imported.Brought) -> dict[str, Any]:
        if "dpt" not in brought.tables and "dpt" in cfg.algos:
            rest = ",".join(a for a in cfg.algos if a != "dpt") or "dp2t,icpo"
            raise io.DatasetError(
                f"{brought.folder}: no dpt.parquet (reward contexts), so DPT cannot be trained: "
                f"--set algos={rest}, or add the table (docs/datasets.md)"
            )
        size = cfg.env.size
        t = brought.tables["iprl"]
        a, b_, y = (schema.column_numpy(t, c) for c in ("action_a", "action_b", "label"))
        moved = teachers.executed(y, a, b_)
        why = "the preferred action (action_a on a tie or a skip)"
        imported.check_moves(brought, "iprl", "obs", moved, "next_obs", size, why)
        if "dpt" in brought.tables:
            act = schema.column_numpy(brought.tables["dpt"], "action")
            imported.check_moves(brought, "dpt", "obs", act, "next_obs", size, "action")
        q = brought.tables["iprl"].schema.field("query_obs").type.list_size
        dims = schema.Dims(cfg.env.horizon, q, 2, 2, 0)
        return {"env": to_dict(cfg.env), "data": to_dict(cfg.data), "dims": dataclasses.asdict(dims)}

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        """Deploy one checkpoint on every context of its table on ``split`` (the held-out tasks, or the
        validation ones); true returns per context."""
        policy, ckpt = load_policy(ckpt_dir)
        batch, meta = loader.load(dataset, CONTEXT_TABLE[ckpt["algo"]], split)
        goals = np.asarray(io.read_manifest(dataset)["goals"], dtype=np.int64)[meta.task_id]
        t0 = time.perf_counter()
        e = cfg.eval
        returns = deploy_offline(
            policy, batch, goals, e.episodes_per_context, cfg.env.start, e.action_selection, seed=10_000 + seed
        )
        return Evaluation(
            returns, meta.task_id, meta.quality, time.perf_counter() - t0, returns.size,
            context_return=meta.context_return,
        )  # fmt: skip

    def report(self, ctx: Context) -> StudyReport:
        cfg = ctx.cfg
        # a brought dataset's behavior line is its deployment contexts' own returns
        split = cfg.eval.split
        contexts = loader.load(ctx.dataset, "iprl", split)[1] if imported.is_imported(ctx.manifest) else None
        behavior, optimum = reference_returns(dict(ctx.manifest), cfg, contexts=contexts, split=split)
        c = self.common(ctx)
        behavior_s = {q: summarize(v) for q, v in behavior.items()}
        return builders.darkroom(c, ctx.evals, cfg.algos, cfg.seeds, behavior_s, summarize(optimum))


STUDY = DarkRoomIPRL()
