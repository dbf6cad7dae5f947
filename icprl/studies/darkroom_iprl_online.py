"""DarkRoom I-PRL deployed online (#20): the fits of ``darkroom_iprl`` (the same data, the same run
names, so a sweep of both fits once), each deployed on the held-out goals with an empty context that
fills with its own steps over ``online.episodes`` episodes (:mod:`icprl.deploy.online`). DP²T and ICPO
ask their teacher about a pair of actions per step (``online.query``, within the budget); DPT, the
oracle baseline, sees its own rewards. The figure is the return per episode, of the greedy query-free
evaluation episode after each steered one and of the steered episodes themselves."""

from __future__ import annotations

import time

import numpy as np

from icprl import estimate
from icprl.config import ExperimentConfig
from icprl.deploy.online import STRATEGIES, Budget, deploy_online
from icprl.report import builders
from icprl.report.records import Evaluation, StudyReport
from icprl.report.stats import summarize
from icprl.store import io
from icprl.studies.base import Context
from icprl.studies.darkroom_iprl import DarkRoomIPRL, load_policy
from icprl.tasks import registry, teachers

GROUP = "online"
"""The ``group`` of every row of an online evaluation (it has no context quality)."""


def budget(cfg: ExperimentConfig) -> Budget:
    o = cfg.online
    return Budget(None if o.queries_per_episode < 0 else o.queries_per_episode,
                  None if o.query_budget < 0 else o.query_budget)  # fmt: skip


def check(cfg: ExperimentConfig) -> None:
    """The ``online`` section's values, each error naming its field."""
    o = cfg.online
    if o.query not in STRATEGIES:
        raise ValueError(f"online.query = {o.query!r}: choose from {list(STRATEGIES)}")
    if o.episodes < 1 or o.runs_per_goal < 1:
        raise ValueError(f"online.episodes = {o.episodes}, online.runs_per_goal = {o.runs_per_goal}: each must be >= 1")
    for name in ("queries_per_episode", "query_budget"):
        if getattr(o, name) < -1:
            raise ValueError(f"online.{name} = {getattr(o, name)}: a number of queries >= 0, or -1 for no limit")


def online_goals(manifest: dict, split: str, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """The goal ids of ``split``, each ``runs`` times (one online run per row), and their goals ``(N, 2)``."""
    ids = np.repeat(np.asarray(manifest["splits"][split], dtype=np.int64), runs)
    return ids, np.asarray(manifest["goals"], dtype=np.int64)[ids]


class DarkRoomIPRLOnline(DarkRoomIPRL):
    name, title = "darkroom_iprl_online", "DarkRoom I-PRL online"
    sections = (*DarkRoomIPRL.sections, "online")

    def check_config(self, cfg: ExperimentConfig) -> str | None:
        """The first bad ``online.*`` setting, as one line (``jobs/full_sweep.py`` checks before Ray starts)."""
        try:
            check(cfg)
        except ValueError as e:
            return str(e)
        return None

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        base = super().cost(cfg)
        o = cfg.online  # each step encodes its window again; laptop (20 goals x 2 runs x 20 x 2 episodes): 91 s
        seconds = 3 + cfg.env.n_test_tasks * o.runs_per_goal * o.episodes * 2 / 18
        if o.query == "context_bootstrap":  # 8 more encodings a queried step
            seconds *= 5
        return base.deploying_for(seconds)

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        """Deploy one checkpoint online on every goal of ``split``, ``online.runs_per_goal`` times each:
        ``values`` the evaluation episodes' returns ``(N, K)``, ``points["steered"]`` the steered ones'."""
        check(cfg)
        policy, _ = load_policy(ckpt_dir)
        manifest = io.read_manifest(dataset)
        ids, goals = online_goals(manifest, split, cfg.online.runs_per_goal)
        _, dep = teachers.pair(cfg.data.teacher, cfg.eval.teacher, self.setting, True)
        scale = (manifest.get("teachers") or {}).get("scale")
        t0 = time.perf_counter()
        res = deploy_online(
            policy, goals, cfg.online.episodes, cfg.env.start, cfg.online.query, budget(cfg), dep,
            seed=20_000 + seed, temperature=cfg.data.bt_temperature,
            scale=None if scale is None else teachers.Scale(**scale),
        )  # fmt: skip
        asked = float(res.queries[-1]) if policy.spec.context_kind == "iprl" else 0.0
        return Evaluation(
            res.evaluation, ids, np.full(len(ids), GROUP), time.perf_counter() - t0, res.evaluation.size * 2,
            metrics={"queries_per_run": asked},
            points={"steered": res.steered, "queries": np.broadcast_to(res.queries * (asked > 0), res.steered.shape)},
        )  # fmt: skip

    def report(self, ctx: Context) -> StudyReport:
        cfg = ctx.cfg
        goals = np.asarray(ctx.manifest["goals"], dtype=np.int64)[ctx.manifest["splits"][cfg.eval.split]]
        optimum = summarize(np.asarray(registry.get(cfg.env.name).optimal_return(goals, cfg.env)))
        o = cfg.online
        return builders.darkroom_online(self.common(ctx), ctx.evals, cfg.algos, cfg.seeds, optimum, o.episodes, o.query)


STUDY = DarkRoomIPRLOnline()
