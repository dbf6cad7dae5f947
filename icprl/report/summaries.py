"""From evaluations to figures over held-out tasks x pretraining seeds: mean, 95% stratified-bootstrap
CI and IQM per method and context quality (:mod:`icprl.report.stats`: seeds are the runs, held-out
tasks the strata), beside the references.

DarkRoom (:func:`darkroom_returns`), Meta-World (:func:`metaworld_rows`, with success rates, the
experts and SAC from scratch), bandits (:func:`regret_curves`) and ICRG's reward estimator
(:func:`reward_summaries`); each study turns them into :class:`~icprl.report.records.ResultRow` s.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icprl.config import QUALITIES, MetaWorldConfig
from icprl.report.records import Evaluation, Job, ResultRow
from icprl.report.stats import Summary, summarize, summarize_curves
from icprl.report.tables import REGRET_AT
from icprl.store import storage


def per_task(values: np.ndarray, task_id: np.ndarray) -> np.ndarray:
    """Mean of ``values`` ``(N, ...)`` per task, in ascending task order: ``(n_tasks,)``."""
    flat = values.reshape(len(values), -1).mean(1)
    return np.array([flat[task_id == t].mean() for t in np.unique(task_id)])


@dataclass(frozen=True)
class QualityResult:
    """A method at one context quality over held-out tasks x seeds (with its contexts' own return)."""

    algo: str
    quality: str
    summary: Summary
    context_return: float


def runs_by_tasks(per_seed: Sequence[np.ndarray]) -> np.ndarray:
    """The seeds' per-task figures as rliable's ``(runs, tasks, ...)`` matrix; every seed must have
    been deployed on the same held-out tasks."""
    shapes = {x.shape for x in per_seed}
    if len(shapes) != 1:
        raise ValueError(f"the seeds were evaluated on different numbers of held-out tasks: {sorted(shapes)}")
    return np.stack(per_seed)


def ordered_qualities(groups: Iterable[Any]) -> tuple[str, ...]:
    """The context qualities present, the paper's three first (low, medium, high), then any other
    (a brought dataset's own labels) in sorted order."""
    present = {str(g) for g in groups}
    return tuple(q for q in QUALITIES if q in present) + tuple(sorted(present - set(QUALITIES)))


def darkroom_returns(
    evals: Mapping[Job, Evaluation], algos: Sequence[str], seeds: Sequence[int]
) -> tuple[list[QualityResult], dict[tuple[str, int, str], tuple[Summary, float]]]:
    """Per (algo, quality) over held-out goals x seeds, and per (algo, seed, quality) alone."""
    results, per_seed = [], {}
    qualities = ordered_qualities(g for e in evals.values() for g in e.group)
    for algo in algos:
        for q in qualities:
            units, ctx = [], []
            for seed in seeds:
                e = evals[(algo, seed)]
                m = e.group == q
                assert e.context_return is not None
                tasks = per_task(e.values[m], e.task_id[m])
                per_seed[(algo, seed, q)] = (summarize(tasks), float(e.context_return[m].mean()))
                units.append(tasks)
                ctx.append(e.context_return[m].mean())
            results.append(QualityResult(algo, q, summarize(runs_by_tasks(units)), float(np.mean(ctx))))
    return results, per_seed


# -------------------------------------------------------------------------------------- Meta-World
@dataclass(frozen=True)
class MetaWorldRow:
    """A method (or reference) at one context quality, over held-out tasks (and seeds)."""

    algo: str
    quality: str
    return_: Summary
    success: Summary
    behavior_return: float
    behavior_success: float
    context_return: float
    expert_return: float
    sac_scratch_return: float


def expert_history(expert: str) -> list[dict[str, float]]:
    """An expert's SAC evaluation history (read from this node's copy of an object-store expert)."""
    from icprl.behavior.expert import HISTORY_FILE  # here: it imports Meta-World, which a fit's workers don't need

    return json.loads((storage.local(expert) / HISTORY_FILE).read_text())


def metaworld_references(
    m: MetaWorldConfig, meta: Any, experts: Sequence[Mapping[str, Any]], deployed: Sequence[int]
) -> dict[str, Any]:
    """Behavior, context, expert and SAC-from-scratch figures on the ``deployed`` tasks (the held-out
    or the validation ones). ``meta`` is any per-context record with ``task_id``, ``quality``,
    ``context_return``, ``behavior_return`` and ``behavior_success``."""
    test = list(deployed)
    out: dict[str, Any] = {"behavior": {}, "behavior_success": {}, "context": {}}
    for q in QUALITIES:
        sel = meta.quality == q
        out["behavior"][q] = summarize(per_task(meta.behavior_return[sel], meta.task_id[sel]))
        out["behavior_success"][q] = summarize(per_task(meta.behavior_success[sel], meta.task_id[sel]))
        out["context"][q] = float(meta.context_return[sel].mean())
    by_id = {e["task_id"]: e for e in experts}
    out["expert"] = summarize(np.array([by_id[t]["converged_return"] for t in test]))
    from icprl.behavior import sac_experts

    budget = m.sac_scratch_episodes * m.horizon
    firsts = [str(sac_experts.first_attempt(m, dict(by_id[t]))) for t in test]  # a retry's seed 0, not the retry
    scratch = [sac_experts.scratch_baseline(expert_history(p), budget) for p in firsts]
    out["sac_scratch"] = summarize(np.array([s["return"] for s in scratch]))
    out["sac_scratch_success"] = summarize(np.array([s["success"] for s in scratch]))
    return out


def metaworld_rows(
    m: MetaWorldConfig,
    evals: Mapping[Job, Evaluation],
    algos: Sequence[str],
    seeds: Sequence[int],
    meta: Any,
    experts: Sequence[Mapping[str, Any]],
    deployed: Sequence[int],
) -> list[MetaWorldRow]:
    """Rows per algorithm and quality, then the behavior's and SAC from scratch's, on the ``deployed`` tasks."""
    ref = metaworld_references(m, meta, experts, deployed)
    rows = []
    for algo in algos:
        for q in QUALITIES:
            rets, succs = [], []
            for seed in seeds:
                e = evals[(algo, seed)]
                sel = e.group == q
                assert e.success is not None
                rets.append(per_task(e.values[sel], e.task_id[sel]))
                succs.append(per_task(e.success[sel], e.task_id[sel]))
            rows.append(
                MetaWorldRow(
                    algo, q, summarize(runs_by_tasks(rets)), summarize(runs_by_tasks(succs)),
                    ref["behavior"][q].mean, ref["behavior_success"][q].mean, ref["context"][q],
                    ref["expert"].mean, ref["sac_scratch"].mean,
                )
            )  # fmt: skip
    for q in QUALITIES:
        rows.append(
            MetaWorldRow(
                "behavior", q, ref["behavior"][q], ref["behavior_success"][q], ref["behavior"][q].mean,
                ref["behavior_success"][q].mean, ref["context"][q], ref["expert"].mean, ref["sac_scratch"].mean,
            )
        )  # fmt: skip
    rows.append(
        MetaWorldRow(
            "sac_scratch", "-", ref["sac_scratch"], ref["sac_scratch_success"], float("nan"), float("nan"),
            float("nan"), ref["expert"].mean, ref["sac_scratch"].mean,
        )
    )  # fmt: skip
    return rows


# ----------------------------------------------------------------------------------------- bandits
@dataclass(frozen=True)
class Curve:
    """Weak regret at every h of one method on one context kind, over seeds x held-out problems:
    the mean at every h, the 95% stratified-bootstrap interval at :func:`ci_horizons` (NaN between)
    and the IQM at the tabled horizons (NaN elsewhere)."""

    algo: str
    kind: str
    mean: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    iqm: np.ndarray
    n: int


def ci_horizons(horizon: int) -> np.ndarray:
    """The (1-based) h at which a curve's interval is bootstrapped: every h up to 40, then about 40
    spread evenly, and always the tabled ones (one bootstrap of 200 horizons at once costs 3 s, of 40
    under one)."""
    if horizon <= 40:
        return np.arange(1, horizon + 1)
    spread = np.unique(np.linspace(1, horizon, 40).round().astype(int))
    return np.unique(np.concatenate([spread, [h for h in REGRET_AT if h <= horizon], [horizon]]))


def regret_curves(per_unit: Mapping[tuple[str, str], list[np.ndarray]]) -> list[Curve]:
    """Per (algo, kind): the seeds' ``(problems, H)`` curves as ``(seeds, problems, H)`` (problems
    are the strata), summarised by :func:`~icprl.report.stats.summarize_curves`."""
    from rliable import metrics  # here: it imports arch and statsmodels (2 s)

    curves = []
    for (algo, kind), parts in per_unit.items():
        x = runs_by_tasks(parts)  # (seeds, problems, H)
        at = ci_horizons(x.shape[2]) - 1
        mean, low, high = summarize_curves(x, at)
        iqm = np.full_like(mean, np.nan)
        iqm[at] = [metrics.aggregate_iqm(x[:, :, h]) for h in at]
        curves.append(Curve(algo, kind, mean, low, high, iqm, int(x.shape[0] * x.shape[1])))
    return curves


def regret_rows(study: str, variant: str, env: str, setting: str, curves: Sequence[Curve]) -> list[ResultRow]:
    """The long-format rows of the methods' curves at Figure 7's horizons (h = 10, 50, 100 and the
    last), with the behavior's regret (the ``behavior`` curve of the same kind) beside each."""
    behavior = {c.kind: c.mean for c in curves if c.algo == "behavior"}
    rows = []
    for c in curves:
        if c.algo == "behavior":
            continue
        for h in sorted({h for h in REGRET_AT if h < len(c.mean)} | {len(c.mean)}):
            beh = behavior.get(c.kind)
            rows.append(
                ResultRow(
                    study, variant, env, setting, c.algo, c.kind, f"weak_regret@h{h}", float(c.mean[h - 1]),
                    float(c.ci_low[h - 1]), float(c.ci_high[h - 1]), float(c.iqm[h - 1]), c.n,
                    float(beh[h - 1]) if beh is not None else math.nan, 0.0,
                )
            )  # fmt: skip
    return rows


# ------------------------------------------------------------------------------------------- T-PRL
REWARD_METRICS = ("pref_accuracy", "pref_accuracy_all", "reward_pearson", "reward_pearson_dit")


def reward_summaries(evals: Mapping[Job, Evaluation], seeds: Iterable[int], algos: Sequence[str]) -> dict[str, Summary]:
    """ICRG's reward-estimator metrics on held-out pairs, over seeds (empty without ICRG)."""
    if "icrg" not in algos:
        return {}
    seeds = list(seeds)
    return {k: summarize(np.array([evals[("icrg", s)].metrics[k] for s in seeds])) for k in REWARD_METRICS}


# ----------------------------------------------------------------------- fit-level figures
def fit_summaries(
    evals: Mapping[Job, Evaluation], seeds: Iterable[int], algos: Sequence[str], names: Sequence[str]
) -> dict[str, dict[str, Summary]]:
    """Per algorithm, its fits' evaluation metrics ``names`` over seeds (Meta-World I-PRL: the mean
    action at the deployment contexts' query states, ``icprl.deploy.metaworld.query_actions``); an
    algorithm whose evaluations lack one of them for some seed (a resumed sweep's older records) is
    left out."""
    seeds = list(seeds)
    out = {}
    for a in algos:
        got = [evals[(a, s)].metrics for s in seeds if (a, s) in evals]
        if got and len(got) == len(seeds) and all(k in g for g in got for k in names):
            out[a] = {k: summarize(np.array([g[k] for g in got], dtype=float)) for k in names}
    return out
