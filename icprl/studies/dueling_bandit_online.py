"""Dueling bandits online (#20): the fits of ``dueling_bandit`` (the same data, the same run names, so a
sweep of both fits once), each deployed on the held-out problems with an empty context that fills with
the comparisons it chooses itself (``online.query`` on T(a | D_h), :func:`icprl.deploy.bandit.online_regret`),
against Double Thompson Sampling choosing its own pairs from the same teacher. The paper's bandit
protocol (``dueling_bandit``) is offline: the policy reads someone else's comparisons."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from icprl import estimate
from icprl.config import ExperimentConfig
from icprl.datasets import bandit as bdata
from icprl.deploy.bandit import dts_online_regret, online_regret
from icprl.deploy.online import STRATEGIES
from icprl.report.records import Evaluation
from icprl.store import io
from icprl.studies.base import Baseline, Context
from icprl.studies.dueling_bandit import DuelingBandit, load_policy
from icprl.tasks import teachers

KIND = "online"
"""The ``group`` of every row of an online evaluation (the context kind its table column shows)."""


def problems(dataset: str, split: str) -> tuple[np.ndarray, np.ndarray]:
    """The problems ``thetas`` ``(B, d)`` of ``split`` (held out: each once, as the offline kinds share
    them) and the arms' features ``phi``."""
    kind = bdata.kinds_of(dataset)[0] if split == "test" else None
    _, thetas, phi = bdata.load(dataset, split, kind)
    return thetas, phi


def deploy_teacher(cfg: ExperimentConfig, dataset: str) -> tuple[teachers.Teacher, teachers.Scale | None]:
    """Who labels the online duels (``eval.teacher``, as the offline held-out contexts) and its scale."""
    _, dep = teachers.pair(cfg.data.teacher, cfg.eval.teacher, "iprl", True)
    scale = (io.read_manifest(dataset).get("teachers") or {}).get("scale")
    return dep, None if scale is None else teachers.Scale(**scale)


def evaluate_dts(cfg: ExperimentConfig, dataset: str, seed: int) -> dict[str, np.ndarray]:
    """DTS online: weak regret ``(B, H)`` on every problem of ``eval.split``."""
    thetas, phi = problems(dataset, cfg.eval.split)
    dep, scale = deploy_teacher(cfg, dataset)
    bc = cfg.bandit
    return {KIND: dts_online_regret(thetas, phi, bc.dts_alpha, 40_000 + seed, dep, scale, bc.horizon)}


class DuelingBanditOnline(DuelingBandit):
    name, title = "dueling_bandit_online", "dueling bandits online"
    sections = (*DuelingBandit.sections, "online")
    eval_splits = ("test", "val")

    def check_config(self, cfg: ExperimentConfig) -> str | None:
        if cfg.online.query not in STRATEGIES:
            return f"online.query = {cfg.online.query!r}: choose from {list(STRATEGIES)}"
        return None

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        base = super().cost(cfg)
        bc = cfg.bandit  # one forward over every problem per step (x 9 for context_bootstrap)
        n = bc.n_val if cfg.eval.split == "val" else bc.n_test  # validation: 1000 problems at laptop, not 200
        # laptop, measured on 2 shared cores: 53-150 s per fit for 200 problems x 200 steps; DTS ~25 s per seed
        seconds = 3 + bc.horizon * n / 750 * (9 if cfg.online.query == "context_bootstrap" else 1)
        dts = len(cfg.seeds) * n * bc.horizon / 1500  # one online DTS run per seed
        return dataclasses.replace(base.deploying_for(seconds), report_seconds=5 + dts)

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        """Weak regret ``(B, H)`` of one policy choosing its own pairs on every problem of ``split``."""
        policy = load_policy(ckpt_dir)
        thetas, phi = problems(dataset, split)
        dep, scale = deploy_teacher(cfg, dataset)
        t0 = time.perf_counter()
        res = online_regret(policy, thetas, phi, cfg.online.query, dep, 20_000 + seed, scale)
        n = len(thetas)
        return Evaluation(res.regret, np.arange(n), np.full(n, KIND), time.perf_counter() - t0, n)

    def baselines(self, cfg: ExperimentConfig, dataset: str) -> tuple[Baseline, ...]:
        return tuple(Baseline(("dts", s), evaluate_dts, (cfg, dataset, s)) for s in cfg.seeds)

    def kinds(self, ctx: Context) -> tuple[str, ...]:
        return (KIND,)

    def behavior(self, ctx: Context) -> dict[str, np.ndarray]:
        return {}  # no one else's comparisons: each agent makes its own


STUDY = DuelingBanditOnline()
