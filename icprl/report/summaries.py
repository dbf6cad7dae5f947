"""From evaluations to figures over held-out tasks x pretraining seeds: mean and 95% CI per method
and context quality (a held-out task of one seed is one unit), beside the references.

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
from icprl.report.stats import Summary, mean_ci95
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
                per_seed[(algo, seed, q)] = (mean_ci95(tasks), float(e.context_return[m].mean()))
                units.append(tasks)
                ctx.append(e.context_return[m].mean())
            results.append(QualityResult(algo, q, mean_ci95(np.concatenate(units)), float(np.mean(ctx))))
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
    from icprl.behavior import sac_experts  # here: it imports SB3 and Meta-World, which a fit's workers don't need

    return json.loads((storage.local(expert) / sac_experts.HISTORY_FILE).read_text())


def metaworld_references(
    m: MetaWorldConfig, meta: Any, experts: Sequence[Mapping[str, Any]], splits: Mapping[str, list[int]]
) -> dict[str, Any]:
    """Behavior, context, expert and SAC-from-scratch figures on the held-out tasks. ``meta`` is any
    per-context record with ``task_id``, ``quality``, ``context_return``, ``behavior_return`` and
    ``behavior_success``."""
    test = splits["test"]
    out: dict[str, Any] = {"behavior": {}, "behavior_success": {}, "context": {}}
    for q in QUALITIES:
        sel = meta.quality == q
        out["behavior"][q] = mean_ci95(per_task(meta.behavior_return[sel], meta.task_id[sel]))
        out["behavior_success"][q] = mean_ci95(per_task(meta.behavior_success[sel], meta.task_id[sel]))
        out["context"][q] = float(meta.context_return[sel].mean())
    by_id = {e["task_id"]: e for e in experts}
    out["expert"] = mean_ci95(np.array([by_id[t]["converged_return"] for t in test]))
    from icprl.behavior import sac_experts

    budget = m.sac_scratch_episodes * m.horizon
    scratch = [sac_experts.scratch_baseline(expert_history(e["path"]), budget) for e in (by_id[t] for t in test)]
    out["sac_scratch"] = mean_ci95(np.array([s["return"] for s in scratch]))
    out["sac_scratch_success"] = mean_ci95(np.array([s["success"] for s in scratch]))
    return out


def metaworld_rows(
    m: MetaWorldConfig,
    evals: Mapping[Job, Evaluation],
    algos: Sequence[str],
    seeds: Sequence[int],
    meta: Any,
    experts: Sequence[Mapping[str, Any]],
    splits: Mapping[str, list[int]],
) -> list[MetaWorldRow]:
    """Rows per algorithm and quality, then the behavior's and SAC from scratch's."""
    ref = metaworld_references(m, meta, experts, splits)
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
                    algo, q, mean_ci95(np.concatenate(rets)), mean_ci95(np.concatenate(succs)),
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
    """Weak regret at every h of one method on one context kind, over (problem, seed) units."""

    algo: str
    kind: str
    mean: np.ndarray
    ci95: np.ndarray
    n: int


def regret_curves(per_unit: Mapping[tuple[str, str], list[np.ndarray]]) -> list[Curve]:
    """Mean and 95% CI at every h over all (problem, seed) units of each (algo, kind)."""
    curves = []
    for (algo, kind), parts in per_unit.items():
        x = np.concatenate(parts)  # (units, H)
        stats = [mean_ci95(x[:, h]) for h in range(x.shape[1])]
        curves.append(Curve(algo, kind, np.array([s.mean for s in stats]), np.array([s.ci95 for s in stats]), len(x)))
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
                    float(c.ci95[h - 1]), c.n, float(beh[h - 1]) if beh is not None else math.nan, 0.0,
                )
            )  # fmt: skip
    return rows


# ------------------------------------------------------------------------------------------- T-PRL
REWARD_METRICS = ("pref_accuracy", "pref_accuracy_all", "reward_pearson", "reward_pearson_dit")


def reward_summaries(evals: Mapping[Job, Evaluation], seeds: Iterable[int], algos: Sequence[str]) -> dict[str, Summary]:
    """ICRG's reward-estimator metrics on held-out pairs, mean and 95% CI over seeds (empty without ICRG)."""
    if "icrg" not in algos:
        return {}
    seeds = list(seeds)
    return {k: mean_ci95(np.array([evals[("icrg", s)].metrics[k] for s in seeds])) for k in REWARD_METRICS}
