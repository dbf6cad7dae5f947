"""Dueling bandits (appendix K.1, Figure 7): ICPO (and a DPT oracle) pretrained on uniform comparison
contexts, deployed offline on held-out problems from uniform, Dirichlet and DTS contexts, against
Double Thompson Sampling fed the same comparisons. Metric: weak regret at every h = 1..H.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from icprl import estimate
from icprl.config import ExperimentConfig, ModelConfig, config_hash, from_dict, one_fit, to_dict
from icprl.datasets import bandit as bdata
from icprl.datasets import imported
from icprl.deploy.bandit import behavior_regret, dts_regret, policy_regret
from icprl.models.bandit import BanditPolicy
from icprl.pretrain import checkpoint, losses
from icprl.pretrain.fit import Problem
from icprl.report import plots, tables
from icprl.report.records import Evaluation, RunRecord, StudyReport
from icprl.report.summaries import regret_curves, regret_rows
from icprl.store import io, schema, storage
from icprl.studies.base import Baseline, Context, DataPlan, Say, StudyBase, Trials
from icprl.tasks.teachers import parse

REPORT_STEPS = (10, 50, 100, 200)
"""The horizons whose weak regret each evaluation run logs as a metric."""


def problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    bc = cfg.bandit
    if algo not in ("icpo", "dpt"):
        raise ValueError(f"dueling bandits train icpo or dpt, not {algo!r}")
    core = BanditPolicy(bc.n_arms, bc.horizon, bc.model).to(device)

    def loss(policy: nn.Module, b: Any, training: bool) -> torch.Tensor:
        n_queries = bc.train.icpo_queries if training else 0
        return losses.bandit(policy, core, b, algo, bc.train, bc.dpt_queries, n_queries)

    spec = {"n_arms": bc.n_arms, "horizon": bc.horizon}
    train_data, val_data = bdata.open_split(dataset, "train"), bdata.open_split(dataset, "val")
    return Problem(STUDY.name, core, spec, train_data, val_data, loss, bc.train)


def load_policy(ckpt_dir: str) -> BanditPolicy:
    """A dueling-bandit fit's policy, in eval mode."""
    ckpt = checkpoint.read(ckpt_dir, "dueling_bandit")
    policy = BanditPolicy(**ckpt["spec"], cfg=from_dict(ModelConfig, ckpt["config"]["bandit"]["model"]))
    policy.load_state_dict(ckpt["state_dict"])
    return policy.eval()


def evaluate_dts(dataset: str, alpha: float, seed: int) -> dict[str, np.ndarray]:
    """DTS's weak-regret curves ``(B, H)`` on each held-out context kind."""
    out = {}
    for kind in bdata.kinds_of(dataset):
        b, thetas, phi = bdata.load(dataset, "test", kind)
        out[kind] = dts_regret(b, thetas, phi, alpha, seed)
    return out


class DuelingBandit(StudyBase):
    name, title, env, setting = "dueling_bandit", "dueling bandits", "dueling_bandit", "iprl"
    algo_field, train_field = "bandit.algos", "bandit.train"
    teacher_scale = True
    sections = ("bandit",)

    def rows(self, cfg: ExperimentConfig) -> dict[str, dict[str, int]]:
        bc = cfg.bandit
        return {"bandit": {"train": bc.n_train, "val": bc.n_val, "test": bc.n_test * len(bdata.KINDS)}}

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        bc = cfg.bandit
        stage = {a: estimate.iprl_stage(a, bc.model, bc.train, bc.horizon, bc.dpt_queries, bc.n_val) for a in bc.algos}
        trials = tuple(estimate.TrialCost(a, s, (stage[a],), 5) for a in bc.algos for s in cfg.seeds)
        # DTS runs once per seed after the trials, on every held-out problem and context kind
        dts = len(cfg.seeds) * bc.n_test * len(bdata.KINDS) * bc.horizon / 20_000
        return estimate.StudyCost(5 + bc.n_train / 2000, (), 0, trials, 5 + dts)

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        bc = cfg.bandit
        say(
            f"data: {bc.n_train} uniform pretraining contexts, {bc.n_test} held-out problems "
            f"x {len(bdata.KINDS)} kinds (H = {bc.horizon}, |A| = {bc.n_arms}, d = {bc.dim})"
        )
        p = bdata.plan(bc, cfg.data.teacher, cfg.eval.teacher)
        return DataPlan(p.digest, {"bandit": list(p.shards)}, p.table, p.manifest, p)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        bc = cfg.bandit
        teacher = parse(cfg.data.teacher)  # the pretraining labels (fits do not depend on eval.teacher)
        noisy = () if teacher.is_default else (teacher.name,)
        tags = {a: config_hash(one_fit(cfg, self.algo_field, a).bandit, *noisy) for a in bc.algos}
        return Trials(bc.train, {(a, s): f"{self.env}-{a}-s{s}-{tags[a]}" for a in bc.algos for s in cfg.seeds})

    problem = staticmethod(problem)

    def layout(self, cfg: ExperimentConfig, folder: Path) -> imported.Layout:
        """Comparisons (``bandit``) on linear problems whose arms' features are ``arms.json``."""
        bc = cfg.bandit
        arms = f"arms are 0..{bc.n_arms - 1} (bandit.n_arms = {bc.n_arms})"
        checks = (
            *(imported.Check(c, "range", 0, bc.n_arms, why=arms) for c in ("first", "second", "optimal_arm")),
            imported.Check("label", "preference", why="1: first preferred, 0: second, 0.5: a tie, NaN: not labelled"),
            imported.Check("task", "finite"),
        )
        horizon = f"contexts are bandit.horizon = {bc.horizon} comparisons (--set bandit.horizon=N for yours)"
        hints = {"first": horizon, "second": horizon, "label": horizon,
                 "task": f"theta has bandit.dim = {bc.dim} entries (--set bandit.dim=N)"}  # fmt: skip
        tables = {"bandit": bdata.bandit_schema(bc.horizon, bc.dim)}
        return imported.Layout(self.name, tables, {"bandit": checks}, extra_files=("arms.json",), hints=hints)

    def check_imported(self, cfg: ExperimentConfig, brought: imported.Brought) -> dict[str, Any]:
        bc = cfg.bandit
        file = brought.folder / "arms.json"
        raw = imported.read_json(brought, "arms.json")
        try:
            phi = np.asarray(raw["phi"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise io.DatasetError(
                f'{file}: expected {{"phi": [[...], ...]}}, one row of bandit.dim features per arm'
            ) from None
        if phi.shape != (bc.n_arms, bc.dim) or not np.isfinite(phi).all():
            raise io.DatasetError(
                f"{file}: field 'phi' has shape {phi.shape}, expected (bandit.n_arms, bandit.dim) = "
                f"({bc.n_arms}, {bc.dim}) of finite numbers (--set bandit.n_arms=K bandit.dim=D for yours)"
            )
        tab = brought.tables["bandit"]
        best = (schema.column_numpy(tab, "task").astype(np.float64) @ phi.T).argmax(1)
        wrong = np.flatnonzero(best != schema.column_numpy(tab, "optimal_arm"))
        if wrong.size:
            i = int(wrong[0])
            raise io.DatasetError(
                f"{brought.where('bandit', i)}: optimal_arm {int(schema.column_numpy(tab, 'optimal_arm')[i])}, but "
                f"arm {int(best[i])} has the highest utility phi . theta (arms.json's phi, the row's task)"
            )
        test = tab
        kinds = test.filter(test.column("split").to_numpy(zero_copy_only=False) == "test").column("kind")
        return {"bandit": to_dict(bc), "phi": phi.tolist(), "kinds": sorted(set(kinds.to_pylist()))}

    def evaluate(
        self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int, split: str = "test"
    ) -> Evaluation:
        """Weak-regret curves ``(B, H)`` of one pretrained policy on each held-out context kind, stacked
        (``group`` is the kind, ``task_id`` the problem)."""
        policy = load_policy(ckpt_dir)
        t0 = time.perf_counter()
        curves, problems, kinds = [], [], []
        for kind in bdata.kinds_of(dataset) if split == "test" else (None,):  # pretraining splits: every row
            b, thetas, phi = bdata.load(dataset, split, kind)
            curves.append(policy_regret(policy, b, thetas, phi, seed=20_000 + seed))
            problems.append(np.arange(len(b)))
            kinds.append(np.full(len(b), kind or split))
        values = np.concatenate(curves)
        return Evaluation(
            values, np.concatenate(problems), np.concatenate(kinds), time.perf_counter() - t0, len(values)
        )

    def baselines(self, cfg: ExperimentConfig, dataset: str) -> tuple[Baseline, ...]:
        return tuple(Baseline(("dts", s), evaluate_dts, (dataset, cfg.bandit.dts_alpha, s)) for s in cfg.seeds)

    def kinds(self, ctx: Context) -> tuple[str, ...]:
        """The table's and figure's columns: the held-out context kinds."""
        return bdata.kinds_of(ctx.dataset)

    def behavior(self, ctx: Context) -> dict[str, np.ndarray]:
        """Per kind, the weak regret ``(B, H)`` of the comparisons that made the held-out contexts."""
        out = {}
        for kind in self.kinds(ctx):
            b, thetas, phi = bdata.load(ctx.dataset, "test", kind)
            out[kind] = behavior_regret(b, thetas, phi)
        return out

    def report(self, ctx: Context) -> StudyReport:
        cfg = ctx.cfg
        kinds = self.kinds(ctx)
        per_seed: dict[tuple[str, int], dict[str, np.ndarray]] = {
            job: {kind: ev.values[ev.group == kind] for kind in kinds} for job, ev in ctx.evals.items()
        }
        per_seed.update(ctx.baselines)
        per_unit: dict[tuple[str, str], list[np.ndarray]] = {}
        for (algo, _), res in per_seed.items():
            for kind, reg in res.items():
                per_unit.setdefault((algo, kind), []).append(reg)
        for kind, reg in self.behavior(ctx).items():
            per_unit[("behavior", kind)] = [reg]
        curves = regret_curves(per_unit)
        rows = regret_rows(self.name, ctx.variant, self.env, self.setting, curves)
        runs = []
        for (algo, seed), res in per_seed.items():
            for kind, reg in res.items():
                curve = reg.mean(0)
                runs.append(
                    RunRecord(
                        f"eval-{algo}-{kind}-s{seed}",
                        {"kind": "eval", "algo": algo, "context": kind, "seed": str(seed)},
                        {f"weak_regret_h{h}": float(curve[h - 1]) for h in REPORT_STEPS if h <= len(curve)},
                        {"algo": algo, "seed": str(seed)},
                        tuple({"step": h + 1, "weak_regret": float(v)} for h, v in enumerate(curve)),
                        train_job=(algo, seed),
                    )
                )
        for c in curves:
            history = tuple(
                {"step": h + 1, "weak_regret": float(m)}
                | ({"weak_regret_ci_low": float(lo), "weak_regret_ci_high": float(hi)} if np.isfinite(lo) else {})
                for h, (m, lo, hi) in enumerate(zip(c.mean, c.ci_low, c.ci_high, strict=True))
            )
            tags = {"kind": "summary", "algo": c.algo, "context": c.kind, "seed": "all"}
            runs.append(
                RunRecord(
                    f"summary-{c.algo}-{c.kind}", tags, {"n_units": c.n}, {"algo": c.algo, "seed": "all"}, history
                )
            )
        long = ["algo,context,h,weak_regret_mean,weak_regret_ci_low,weak_regret_ci_high,n"]  # CI: NaN off ci_horizons
        long += [
            f"{c.algo},{c.kind},{h + 1},{c.mean[h]!r},{c.ci_low[h]!r},{c.ci_high[h]!r},{c.n}"
            for c in curves
            for h in range(len(c.mean))
        ]
        manifest = ctx.out / "manifest.json"
        manifest.write_text(json.dumps(ctx.manifest, indent=2))
        return StudyReport(
            self.name, self.env, self.setting, f"{self.env}-{cfg.preset}", storage.name(ctx.dataset), tuple(rows),
            ctx.checkpoints, tuple(runs),
            {"results.md": tables.paper_tables(rows, {self.name: self.shown_title(ctx.cfg)}) + "\n",
             "results.csv": tables.csv_text(rows), "weak_regret.csv": "\n".join(long) + "\n"},
            (self.figure(ctx, curves),), {"dataset": (manifest,)},
            curves={(c.algo, c.kind): (c.mean, c.ci_low, c.ci_high) for c in curves},
        )  # fmt: skip

    def figure(self, ctx: Context, curves: list[Any]) -> Path:
        return plots.regret_curves(
            ctx.out / "weak_regret.png",
            f"{self.shown_title(ctx.cfg)} ({ctx.cfg.preset})",
            self.kinds(ctx),
            {(c.algo, c.kind): (c.mean, c.ci_low, c.ci_high) for c in curves},
        )


STUDY = DuelingBandit()
