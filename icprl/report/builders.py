"""Study reports of the two environment families that have two studies each (I-PRL and T-PRL):
DarkRoom (returns against the optimum) and Meta-World (returns and success against the SAC expert
and SAC from scratch). Each builds the whole :class:`~icprl.report.records.StudyReport`: result
rows, MLflow child runs, tables and figures; the study hands in what is its own (the setting, extra
metrics, extra figures, T-PRL's reward-estimator rows)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icprl.config import QUALITIES, MetaWorldConfig
from icprl.report import plots, tables
from icprl.report.records import Evaluation, Job, ResultRow, RunRecord, StudyReport
from icprl.report.stats import Summary, summarize, summarize_curves
from icprl.report.summaries import MetaWorldRow, darkroom_returns, expert_history, per_task, runs_by_tasks


@dataclass(frozen=True)
class Common:
    """What every report needs from its study and its run."""

    study: str
    title: str
    env: str
    setting: str
    variant: str
    preset: str
    run_name: str
    dataset_hash: str
    manifest: Mapping[str, Any]
    checkpoints: Mapping[Job, str]
    out: Path
    figures: tuple[Path, ...] = ()
    """Figures of the study's own (ICRG's reward estimates)."""
    metrics: Mapping[str, float] = field(default_factory=dict)
    """The study run's own metrics beyond the returns (ICRG's reward-estimator means)."""
    extra_rows: tuple[ResultRow, ...] = ()


def fit_rows(
    c: Common, summaries: Mapping[str, Mapping[str, Summary]], optimum: float = math.nan
) -> tuple[ResultRow, ...]:  # fmt: skip
    """Figures of whole fits over seeds, per method (``summaries``: algorithm -> metric -> summary), as
    rows of quality ``all``: ICRG's reward estimator on held-out pairs (``optimum`` 1, an accuracy), and
    Meta-World I-PRL's mean actions against the expert's at the query states and on the policies' own
    episodes (:mod:`icprl.deploy.metaworld`)."""
    return tuple(
        ResultRow(c.study, c.variant, c.env, c.setting, algo, "all", k, *s, math.nan, optimum)
        for algo, by_metric in summaries.items()
        for k, s in by_metric.items()
    )


def _manifest(c: Common) -> dict[str, tuple[Path, ...]]:
    path = c.out / "manifest.json"
    path.write_text(json.dumps(c.manifest, indent=2))
    return {"dataset": (path,)}


def _ci(name: str, s: Summary, mean: bool = True) -> dict[str, float]:
    """A summary's figures as MLflow metrics: ``<name>_mean`` (where ``mean``), ``_ci_low``,
    ``_ci_high``, ``_iqm``."""
    out = {f"{name}_ci_low": s.ci_low, f"{name}_ci_high": s.ci_high, f"{name}_iqm": s.iqm}
    return ({f"{name}_mean": s.mean} if mean else {}) | out


def _params(algo: str, seed: int | str) -> dict[str, str]:
    return {"algo": algo, "seed": str(seed)}


def _results_tables(c: Common, rows: Sequence[ResultRow], extra: str = "") -> dict[str, str]:
    md = tables.paper_tables(rows, {c.study: c.title})
    return {"results.md": md + "\n" + extra, "results.csv": tables.csv_text(rows)}


def darkroom(
    c: Common,
    evals: Mapping[Job, Evaluation],
    algos: Sequence[str],
    seeds: Sequence[int],
    behavior: Mapping[str, Summary],
    optimum: Summary,
) -> StudyReport:
    """DarkRoom returns per (algo, quality) over held-out goals x seeds, beside the calibrated behavior
    and the optimum; an eval run per (algo, seed, quality), a summary run per (algo, quality)."""
    results, per_seed = darkroom_returns(evals, algos, seeds)
    qualities = tuple(dict.fromkeys(r.quality for r in results))  # a brought dataset's may be its own
    rows = tuple(
        ResultRow(c.study, c.variant, c.env, c.setting, r.algo, r.quality, "return", *r.summary,
                  behavior[r.quality].mean, optimum.mean)
        for r in results
    ) + c.extra_rows  # fmt: skip
    runs = []
    for (algo, seed, q), (s, ctx_ret) in per_seed.items():
        e = evals[(algo, seed)]
        metrics = {
            **_ci("return", s), "n_tasks": s.n, "behavior_return_mean": behavior[q].mean,
            "optimal_return_mean": optimum.mean, "context_return_mean": ctx_ret,
            "deploy_episodes_per_s": e.episodes / e.seconds, **e.metrics,
        }  # fmt: skip
        tags = {"kind": "eval", "algo": algo, "quality": q, "seed": str(seed)}
        runs.append(RunRecord(f"eval-{algo}-{q}-s{seed}", tags, metrics, _params(algo, seed), train_job=(algo, seed)))
    for r in results:
        metrics = {
            **_ci("return", r.summary), "n_units": r.summary.n,
            "behavior_return_mean": behavior[r.quality].mean, "optimal_return_mean": optimum.mean,
            "context_return_mean": r.context_return, "fraction_of_optimum": r.summary.mean / optimum.mean,
        }  # fmt: skip
        tags = {"kind": "summary", "algo": r.algo, "quality": r.quality, "seed": "all"}
        runs.append(RunRecord(f"summary-{r.algo}-{r.quality}", tags, metrics, _params(r.algo, "all")))
    figure = plots.returns_by_quality(
        c.out / "returns_by_quality.png",
        f"DarkRoom {c.setting.upper()} ({c.preset})",
        qualities,
        algos,
        {(r.algo, r.quality): r.summary for r in results},
        {q: behavior[q].mean for q in qualities},
        optimum.mean,
    )
    metrics = {f"return_mean.{r.algo}.{r.quality}": r.summary.mean for r in results}
    return StudyReport(
        c.study, c.env, c.setting, c.run_name, c.dataset_hash, rows, c.checkpoints, tuple(runs),
        _results_tables(c, rows), (figure, *c.figures), _manifest(c), {**metrics, **c.metrics},
    )  # fmt: skip


def online_episodes(k: int) -> tuple[int, ...]:
    """The episodes an online table shows (1-based): the first, a quarter, half way and the last."""
    return tuple(sorted({1, max(1, k // 4), max(1, k // 2), k}))


def darkroom_online(
    c: Common,
    evals: Mapping[Job, Evaluation],
    algos: Sequence[str],
    seeds: Sequence[int],
    optimum: Summary,
    episodes: int,
    query: str,
) -> StudyReport:
    """DarkRoom online (:mod:`icprl.studies.darkroom_iprl_online`, ``darkroom_tprl_online``): per method
    the return of the evaluation episode after each steered one (``eval``) and of the steered one
    (``steered``), over held-out goals x seeds at a few episodes (rows) and at every episode (the figure's
    bands). ``query`` names what the agent asks (its MLflow tag)."""
    rows, runs, curves = [], [], {}
    k_all = episodes
    for algo in algos:
        for kind in ("eval", "steered"):
            per_seed = []
            for seed in seeds:
                e = evals[(algo, seed)]
                v = e.values if kind == "eval" else np.asarray(e.points["steered"])
                per_seed.append(np.stack([per_task(v[:, j], e.task_id) for j in range(k_all)], -1))  # (goals, K)
            x = runs_by_tasks(per_seed)  # (seeds, goals, K)
            curves[(algo, kind)] = summarize_curves(x, np.arange(k_all))
            for k in online_episodes(k_all):
                s = summarize(x[:, :, k - 1])
                rows.append(ResultRow(c.study, c.variant, c.env, c.setting, algo, kind, f"return@ep{k}", *s,
                                      math.nan, optimum.mean))  # fmt: skip
        for seed in seeds:
            e = evals[(algo, seed)]
            last = summarize(per_task(e.values[:, -1], e.task_id))
            metrics = {
                **_ci(f"return_ep{k_all}", last), "optimal_return_mean": optimum.mean, **e.metrics,
                "deploy_episodes_per_s": e.episodes / e.seconds,
            }  # fmt: skip
            tags = {"kind": "eval", "algo": algo, "quality": "online", "seed": str(seed), "query": query}
            runs.append(
                RunRecord(f"eval-{algo}-online-s{seed}", tags, metrics, _params(algo, seed), train_job=(algo, seed))
            )
    figure = plots.online_curves(
        c.out / "online_returns.png", f"{c.title} ({c.preset}, query {query})", curves,
        optimum.mean,
    )  # fmt: skip
    asked = {a: np.asarray(evals[(a, seeds[0])].points.get("queries", np.zeros((1, k_all))))[0] for a in algos}
    query_curves = {(c.variant, a): (asked[a], *curves[(a, "eval")]) for a in algos if asked[a].any()}
    metrics = {f"return_ep{k_all}_mean.{r.algo}.{r.quality}": r.mean for r in rows if r.metric == f"return@ep{k_all}"}
    return StudyReport(
        c.study, c.env, c.setting, c.run_name, c.dataset_hash, tuple(rows), c.checkpoints, tuple(runs),
        _results_tables(c, rows), (figure, *c.figures), _manifest(c), {**metrics, **c.metrics},
        query_curves=query_curves,
    )  # fmt: skip


def metaworld(
    c: Common,
    m: MetaWorldConfig,
    evals: Mapping[Job, Evaluation],
    rows_mw: Sequence[MetaWorldRow],
    experts: Sequence[Mapping[str, Any]],
    splits: Mapping[str, list[int]],
    algos: Sequence[str],
) -> StudyReport:
    """Meta-World return and success per (algo, quality) beside the behavior, the converged SAC
    expert and SAC from scratch; an expert run per task, eval runs per (algo, seed, quality)."""
    rows = []
    for r in rows_mw:
        rows.append(ResultRow(c.study, c.variant, c.env, c.setting, r.algo, r.quality, "return", *r.return_,
                              r.behavior_return, r.expert_return))  # fmt: skip
        rows.append(ResultRow(c.study, c.variant, c.env, c.setting, r.algo, r.quality, "success", *r.success,
                              r.behavior_success, 1.0))  # fmt: skip
    rows += c.extra_rows
    from icprl.behavior.sac_experts import kept_step  # here, as in summaries: it loads pandas

    runs = []
    for e in experts:
        metrics = {
            "converged_return": e["converged_return"], "converged_success": e["converged_success"],
            "train_seconds": e["train_seconds"], "steps_total": e["steps"], "kept_step": kept_step(e),
            **{f"checkpoint_return.{f}": ck["return"] for f, ck in e["checkpoints"].items()},
        }  # fmt: skip
        tags = {"kind": "expert", "task_id": str(e["task_id"]), "expert_hash": e["hash"]}
        history = tuple(expert_history(e["path"]))
        runs.append(RunRecord(f"expert-task{e['task_id']}", tags, metrics, {"task_id": str(e["task_id"])}, history))
    for (algo, seed), ev in evals.items():
        assert ev.success is not None
        for q in QUALITIES:
            sel = ev.group == q
            ret = summarize(per_task(ev.values[sel], ev.task_id[sel]))
            suc = summarize(per_task(ev.success[sel], ev.task_id[sel]))
            metrics = {
                **_ci("return", ret), "success_rate": suc.mean,
                **_ci("success_rate", suc, mean=False), "n_tasks": ret.n,
                "deploy_episodes_per_s": ev.episodes / ev.seconds, **ev.metrics,
            }  # fmt: skip
            tags = {"kind": "eval", "algo": algo, "quality": q, "seed": str(seed)}
            runs.append(
                RunRecord(f"eval-{algo}-{q}-s{seed}", tags, metrics, _params(algo, seed), train_job=(algo, seed))
            )
    for r in rows_mw:
        metrics = {
            **_ci("return", r.return_), "success_rate": r.success.mean,
            **_ci("success_rate", r.success, mean=False), "n_units": r.return_.n,
            "behavior_return_mean": r.behavior_return,
            "context_return_mean": r.context_return, "expert_return_mean": r.expert_return,
            "sac_scratch_return_mean": r.sac_scratch_return,
        }  # fmt: skip
        tags = {"kind": "summary", "algo": r.algo, "quality": r.quality, "seed": "all"}
        runs.append(RunRecord(f"summary-{r.algo}-{r.quality}", tags, metrics, _params(r.algo, "all")))
    results = {(r.algo, r.quality): r.return_ for r in rows_mw}
    first = rows_mw[0]
    figure = plots.returns_by_quality(
        c.out / "returns_by_quality.png",
        f"Meta-World {m.env_name} {c.setting.upper().replace('PRL', '-PRL')} ({c.preset})",
        QUALITIES,
        algos,
        results,
        {q: results[("behavior", q)].mean for q in QUALITIES},
        first.expert_return,
        {f"SAC from scratch ({m.sac_scratch_episodes} episodes)": first.sac_scratch_return},
        optimum_label="SAC expert (converged)",
    )
    metrics = {f"return_mean.{r.algo}.{r.quality}": r.return_.mean for r in rows_mw if r.quality != "-"}
    experts_md = "\nExperts\n\n" + format_experts(experts, splits) + "\n"
    return StudyReport(
        c.study, c.env, c.setting, c.run_name, c.dataset_hash, tuple(rows), c.checkpoints, tuple(runs),
        _results_tables(c, rows, experts_md), (figure, *c.figures), _manifest(c), {**metrics, **c.metrics},
    )  # fmt: skip


def _steps_kept(e: Mapping[str, Any]) -> str:
    """``30000 (12000)`` where a run that never converged kept its best window's networks."""
    from icprl.behavior.sac_experts import kept_step  # here, as in summaries: it loads pandas

    kept = kept_step(e)
    return f"{e['steps']}" if kept == e["steps"] else f"{e['steps']} ({kept})"


def format_experts(experts: Sequence[Mapping[str, Any]], splits: Mapping[str, list[int]]) -> str:
    """A line per SAC expert: its split, steps, seconds, converged return and checkpoints."""
    split_of = {t: s for s, ids in splits.items() for t in ids}
    fr = sorted(experts[0]["checkpoints"], key=float) if experts else []
    head = " | ".join(f"{f} ckpt (step: return)" for f in fr)
    lines = [
        f"| task | split | steps (kept) | seconds | converged return | converged success | {head} |",
        "|" + "---|" * (6 + len(fr)),
    ]
    for e in experts:
        ck = " | ".join(f"{e['checkpoints'][f]['step']}: {e['checkpoints'][f]['return']:.0f}" for f in fr)
        lines.append(
            f"| {e['task_id']} | {split_of.get(e['task_id'], '?')} | {_steps_kept(e)} | {e['train_seconds']:.0f} | "
            f"{e['converged_return']:.1f} | {e['converged_success']:.2f} | {ck} |"
        )
    return "\n".join(lines)
