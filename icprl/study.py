"""The DarkRoom I-PRL study: data -> pretraining (DPT, DP²T, ICPO x seeds) -> offline deployment on
held-out goals -> results table, figure and MLflow runs.
"""

from __future__ import annotations

import csv
import json
import tempfile
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icprl import deploy, distributed, estimate, plots, storage, train
from icprl.behavior import darkroom as beh
from icprl.config import QUALITIES, ExperimentConfig, config_hash, flatten, to_dict
from icprl.data import build, io, loader
from icprl.envs import registry
from icprl.stats import Summary, mean_ci95
from icprl.tracking import Tracker

ENV, SETTING, STUDY = "darkroom", "iprl", "darkroom_iprl"
Progress = Callable[[str], None]


@dataclass(frozen=True)
class Row:
    """One line of the results table: a method at a context quality over held-out tasks and seeds."""

    env: str
    setting: str
    algo: str
    quality: str
    return_mean: float
    return_ci95: float
    n: int
    behavior_return_mean: float
    context_return_mean: float
    optimal_return_mean: float

    @property
    def fraction(self) -> float:
        return self.return_mean / self.optimal_return_mean


@dataclass(frozen=True)
class StudyResult:
    rows: tuple[Row, ...]
    parent_run_id: str
    dataset: Path
    seconds: float
    artifacts: Path


def evaluate_checkpoint(
    checkpoint: str | Path, dataset: str | Path, cfg: ExperimentConfig, seed: int
) -> dict[str, Any]:
    """Deploy one checkpoint on every held-out context of its table; true returns per context."""
    policy, ckpt = train.load_policy(checkpoint)
    batch, meta = loader.load(dataset, train.CONTEXT_TABLE[ckpt["algo"]], "test")
    goals = np.asarray(io.read_manifest(dataset)["goals"], dtype=np.int64)[meta.task_id]
    t0 = time.perf_counter()
    returns = deploy.deploy_offline(
        policy,
        batch,
        goals,
        cfg.eval.episodes_per_context,
        cfg.env.start,
        cfg.eval.action_selection,
        seed=10_000 + seed,
    )
    return {
        "returns": returns,
        "task_id": meta.task_id,
        "quality": meta.quality,
        "context_return": meta.context_return,
        "seconds": time.perf_counter() - t0,
        "episodes": returns.size,
    }


def per_task(values: np.ndarray, task_id: np.ndarray) -> np.ndarray:
    """Mean of ``values`` ``(N, ...)`` per task, in ascending task order: ``(n_tasks,)``."""
    flat = values.reshape(len(values), -1).mean(1)
    return np.array([flat[task_id == t].mean() for t in np.unique(task_id)])


def reference_returns(
    manifest: dict[str, Any], cfg: ExperimentConfig, episodes_per_task: int = 200
) -> tuple[dict[str, Summary], Summary]:
    """Behavior (calibrated mixture) and optimal returns on the held-out goals."""
    goals = np.asarray(manifest["goals"], dtype=np.int64)[manifest["splits"]["test"]]
    behavior: dict[str, Summary] = {}
    for q in QUALITIES:
        p = manifest["calibration"][q]["p"]
        rng = np.random.default_rng(cfg.data.seed + 17)
        g = np.repeat(goals, episodes_per_task, axis=0)
        ro = beh.rollout_mixed(g, np.full(len(g), p), cfg.env.horizon, cfg.env.size, cfg.env.start, rng)
        behavior[q] = mean_ci95(ro.rewards.sum(1).reshape(len(goals), episodes_per_task).mean(1))
    optimum = mean_ci95(registry.get(cfg.env.name).optimal_return(goals, cfg.env))
    return behavior, optimum


def steps(
    cfg: ExperimentConfig, progress: Progress = print, resume: bool = False, tags: dict[str, str] | None = None
) -> Generator[Any, Any, StudyResult]:
    """The study as a generator: data, then it yields its ``TrialBatch`` and receives the trials'
    checkpoints and evaluations, then logs to MLflow and returns its result."""
    t0 = time.perf_counter()
    stamp = lambda: f"[{time.perf_counter() - t0:6.0f}s]"  # noqa: E731
    device = distributed.resolve_device(cfg.train.device)
    root = storage.root(cfg.storage)

    plan = build.plan(cfg.env, cfg.data)
    calibrated = ", ".join(
        f"{q} p = {c.p:.3f} ({c.measured_fraction:.3f} of optimum, target {c.target})"
        for q, c in zip(QUALITIES, plan.calibration, strict=True)
    )
    progress(f"{stamp()} data: behavior policies calibrated: {calibrated}")
    dataset = distributed.build_dataset(plan, storage.join(root, "datasets"), workers=distributed.cluster_cpus())
    manifest = io.read_manifest(dataset)
    progress(f"{stamp()} data: {dataset} ({manifest['row_counts']} rows, hash {plan.digest})")

    jobs = [(a, s) for a in cfg.algos for s in cfg.seeds]
    tag = config_hash(cfg)
    run_name = lambda job: f"{ENV}-{SETTING}-{job[0]}-s{job[1]}-{tag}"  # noqa: E731
    checkpoints, evals = yield distributed.TrialBatch(
        to_dict(cfg),
        jobs,
        dataset,
        device,
        STUDY,
        cfg.train,
        lambda job, ck: distributed.evaluate(evaluate_checkpoint, ck, dataset, cfg, job[1]),
        run_name,
        progress,
        resume,
    )
    behavior, optimum = reference_returns(manifest, cfg)
    rows, per_seed = _summarise(cfg, evals, behavior, optimum)
    out = Path(tempfile.mkdtemp(prefix="icprl-study-"))
    parent = _log(
        cfg,
        rows,
        per_seed,
        checkpoints,
        evals,
        manifest,
        behavior,
        optimum,
        out,
        dataset,
        time.perf_counter() - t0,
        tags or {},
    )
    return StudyResult(tuple(rows), parent, dataset, time.perf_counter() - t0, out)


def _summarise(cfg, evals, behavior, optimum, algos=None, setting=SETTING):
    """Rows per (algo, quality) over held-out goals x seeds; ``algos`` defaults to ``cfg.algos``."""
    rows, per_seed = [], {}
    for algo in algos or cfg.algos:
        for q in QUALITIES:
            units, ctx = [], []
            for seed in cfg.seeds:
                e = evals[(algo, seed)]
                m = e["quality"] == q
                tasks = per_task(e["returns"][m], e["task_id"][m])
                per_seed[(algo, seed, q)] = (mean_ci95(tasks), float(e["context_return"][m].mean()))
                units.append(tasks)
                ctx.append(e["context_return"][m].mean())
            s = mean_ci95(np.concatenate(units))
            rows.append(
                Row(ENV, setting, algo, q, s.mean, s.ci95, s.n, behavior[q].mean, float(np.mean(ctx)), optimum.mean)
            )
    return rows, per_seed


def format_table(rows: list[Row] | tuple[Row, ...]) -> str:
    """Markdown table of the results (printed in the terminal and logged as an artifact)."""
    lines = [
        "| env | setting | algo | quality | return (mean ± 95% CI) | n | fraction of optimum "
        "| behavior | context | optimum |",
        "|" + "---|" * 10,
    ]
    for r in rows:
        lines.append(
            f"| {r.env} | {r.setting} | {r.algo} | {r.quality} | {r.return_mean:.2f} ± {r.return_ci95:.2f} "
            f"| {r.n} | {r.fraction:.3f} | {r.behavior_return_mean:.2f} | {r.context_return_mean:.2f} "
            f"| {r.optimal_return_mean:.2f} |"
        )
    return "\n".join(lines)


def _log(
    cfg,
    rows,
    per_seed,
    checkpoints,
    evals,
    manifest,
    behavior,
    optimum,
    out: Path,
    dataset: Path,
    seconds: float,
    extra_tags: dict[str, str],
    setting: str = SETTING,
    algos: tuple[str, ...] | None = None,
    eval_extra: dict[tuple[str, int], dict[str, float]] | None = None,
    parent_metrics: dict[str, float] | None = None,
    load_ckpt: Callable[[Path], dict[str, Any]] | None = None,
    figures: list[Path] | None = None,
) -> str:
    """All MLflow logging, from the driver only: parent run, train runs, eval runs, summaries.

    The T-PRL study reuses it with ``setting="tprl"``, its own algorithms, extra eval metrics
    (``pref_accuracy``, ...) and figures."""
    algos = algos or cfg.algos
    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    params = flatten(cfg)
    base = {
        "study": f"{ENV}_{setting}",
        "env": ENV,
        "setting": setting,
        "preset": cfg.preset,
        "dataset_hash": manifest["hash"],
        **extra_tags,
    }
    parent = tr.start(
        f"{ENV}-{setting}-{cfg.preset}", {**base, "kind": "study"}, params, extra_tags.get("sweep_run_id")
    )
    try:
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
        tr.artifact(parent, out / "manifest.json", "dataset")
        train_ids = tr.train_runs(parent, base, params, checkpoints, load_ckpt or (lambda ck: train.load_policy(ck)[1]))
        for (algo, seed, q), (s, ctx_ret) in per_seed.items():
            tags = {
                **base,
                "kind": "eval",
                "algo": algo,
                "quality": q,
                "seed": str(seed),
                "train_run_id": train_ids[(algo, seed)],
            }
            rid = tr.start(f"eval-{algo}-{q}-s{seed}", tags, {**params, "algo": algo, "seed": str(seed)}, parent)
            tr.metrics(
                rid,
                {
                    "return_mean": s.mean,
                    "return_ci95": s.ci95,
                    "n_tasks": s.n,
                    "behavior_return_mean": behavior[q].mean,
                    "optimal_return_mean": optimum.mean,
                    "context_return_mean": ctx_ret,
                    "deploy_episodes_per_s": evals[(algo, seed)]["episodes"] / evals[(algo, seed)]["seconds"],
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
                    "return_mean": r.return_mean,
                    "return_ci95": r.return_ci95,
                    "n_units": r.n,
                    "behavior_return_mean": r.behavior_return_mean,
                    "optimal_return_mean": r.optimal_return_mean,
                    "context_return_mean": r.context_return_mean,
                    "fraction_of_optimum": r.fraction,
                },
            )
            tr.finish(rid)
        table = format_table(rows)
        (out / "results.md").write_text(table + "\n")
        with open(out / "results.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                [
                    "env",
                    "setting",
                    "algo",
                    "quality",
                    "return_mean",
                    "return_ci95",
                    "n",
                    "behavior_return_mean",
                    "context_return_mean",
                    "optimal_return_mean",
                ]
            )
            for r in rows:
                w.writerow(
                    [
                        r.env,
                        r.setting,
                        r.algo,
                        r.quality,
                        r.return_mean,
                        r.return_ci95,
                        r.n,
                        r.behavior_return_mean,
                        r.context_return_mean,
                        r.optimal_return_mean,
                    ]
                )
        results = {(r.algo, r.quality): Summary(r.return_mean, r.return_ci95, r.n) for r in rows}
        plots.returns_by_quality(
            out / "returns_by_quality.png",
            f"DarkRoom {setting.upper()} ({cfg.preset})",
            QUALITIES,
            algos,
            results,
            {q: behavior[q].mean for q in QUALITIES},
            optimum.mean,
        )
        for name in ("results.md", "results.csv", "returns_by_quality.png"):
            tr.artifact(parent, out / name)
        for fig in figures or []:
            tr.artifact(parent, fig)
        tr.metrics(parent, {f"return_mean.{r.algo}.{r.quality}": r.return_mean for r in rows})
        tr.metrics(parent, parent_metrics or {})
        tr.metrics(parent, {"study_seconds": seconds})
        tr.finish(parent)
    except BaseException:
        tr.finish(parent, "FAILED")
        raise
    return parent


def cost(cfg: ExperimentConfig) -> estimate.StudyCost:
    """The study's work, for the sweep's time estimate (:mod:`icprl.estimate`)."""
    h, d = cfg.env.horizon, cfg.data
    tokens = {
        "dpt": h + (d.queries_per_context or h + 1),
        "dp2t": h + (d.queries_per_context or h + 1),
        "icpo": h + (cfg.train.icpo_queries or h),
    }
    episodes = cfg.env.n_test_tasks * d.eval_contexts_per_task * len(QUALITIES) * cfg.eval.episodes_per_context
    trials = tuple(
        estimate.TrialCost(a, s, (estimate.Stage.of(a, cfg.model, cfg.train, tokens.get(a, h)),), 3 + episodes / 400)
        for a in cfg.algos
        for s in cfg.seeds
    )
    return estimate.StudyCost(5 + cfg.env.n_tasks * d.contexts_per_task / 5000, (), 0, trials)
