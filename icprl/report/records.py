"""The typed records that cross module boundaries after pretraining: what an evaluation returns, one
line of the long-format results table, a child run to log, and a whole study's report.

A study's ``evaluate`` returns an :class:`Evaluation` (in an evaluation actor); its ``report`` turns
the trials' evaluations into a :class:`StudyReport`; :func:`icprl.tracking.log.log_report` logs any
report to MLflow, and the sweep concatenates the reports' :class:`ResultRow` s into ``results.csv``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

Job = tuple[str, int]
"""(algorithm, pretraining seed)."""


@dataclass(frozen=True)
class Evaluation:
    """One fit (or baseline) deployed on every held-out context.

    ``values`` holds a row per context: true returns ``(N, episodes)`` (DarkRoom), one return
    ``(N,)`` (Meta-World) or a weak-regret curve ``(N, H)`` (bandits). ``task_id`` and ``group``
    (the context quality, or a bandit's context kind) say which held-out task and which context
    each row is; ``success`` and ``context_return`` are per-row where the study measures them."""

    values: np.ndarray
    task_id: np.ndarray
    group: np.ndarray
    seconds: float
    episodes: int
    success: np.ndarray | None = None
    context_return: np.ndarray | None = None
    metrics: Mapping[str, float] = field(default_factory=dict)
    """Scalar figures of the whole fit (ICRG's reward estimator on held-out pairs)."""
    points: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Samples for a figure (ICRG's true vs estimated rewards)."""
    peak_rss_mb: float = 0.0
    """Peak resident memory (MiB) of the process that deployed it, when the runtime measured it."""

    def __post_init__(self) -> None:
        n = len(self.values)
        for name in ("task_id", "group", "success", "context_return"):
            x = getattr(self, name)
            if x is not None and len(x) != n:
                raise ValueError(f"Evaluation.{name} has {len(x)} rows, values has {n}")

    def scalars(self) -> dict[str, float]:
        """The plain numbers of the record (Tune's result table)."""
        out = {"seconds": float(self.seconds), "episodes": float(self.episodes)}
        return out | {f"metrics.{k}": float(v) for k, v in self.metrics.items()}


@dataclass(frozen=True)
class TrialTiming:
    """Where a trial's wall time went: as its Tune trial saw it, and as its fit's worker measured it
    (its final report). The fit's figures are None where the trial reused a finished fit
    (``--resume``, a retry) or did not run in this sweep."""

    fit_seconds: float | None
    """``TorchTrainer.fit()`` from call to return: Train's start-up and end, then the worker's fit."""
    eval_seconds: float
    """The evaluation's own seconds, as the study's ``evaluate`` measured them on its evaluation actor."""
    worker_seconds: float | None = None
    """The worker's own fit: opening its data, building the model, steps and validation."""
    steps_seconds: float | None = None
    val_seconds: float | None = None


@dataclass(frozen=True)
class ResultRow:
    """One line of the long-format results table. ``quality`` is the context kind for bandits;
    ``metric`` is ``return``, ``success``, ``weak_regret@h<H>`` or a reward-estimator figure;
    ``optimum`` is the expert's return on Meta-World; ``variant`` names a search-space grid's point."""

    study: str
    variant: str
    env: str
    setting: str
    algo: str
    quality: str
    metric: str
    mean: float
    ci_low: float
    """95% stratified-bootstrap interval of the mean (:mod:`icprl.report.stats`)."""
    ci_high: float
    iqm: float
    n: int
    behavior: float
    optimum: float


RESULT_FIELDS = tuple(f.name for f in fields(ResultRow))


@dataclass(frozen=True)
class RunRecord:
    """A child run of a study's MLflow run: experts, evaluations per (algo, seed, quality), summaries."""

    name: str
    tags: Mapping[str, str]
    """Besides the study's own tags (``kind``, ``algo``, ``seed``, ``quality`` / ``context``, ...)."""
    metrics: Mapping[str, float]
    params: Mapping[str, str] = field(default_factory=dict)
    """Besides the study's config (``algo``, ``seed``, ``task_id``)."""
    history: tuple[Mapping[str, float], ...] = ()
    """Per-step metrics (each with a ``step``)."""
    train_job: Job | None = None
    """The fit this run evaluates: it gets that fit's run id as tag ``train_run_id``."""


@dataclass(frozen=True)
class StudyReport:
    """Everything a study has to say once its trials are done, in one record."""

    study: str
    env: str
    setting: str
    run_name: str
    dataset_hash: str
    rows: tuple[ResultRow, ...]
    checkpoints: Mapping[Job, str]
    """Each fit's checkpoint folder: one train run each (history, best step, the folder)."""
    runs: tuple[RunRecord, ...] = ()
    tables: Mapping[str, str] = field(default_factory=dict)
    """File name -> text, logged as the study run's artifacts (``results.md``, ...)."""
    figures: tuple[Path, ...] = ()
    artifacts: Mapping[str, tuple[Path, ...]] = field(default_factory=dict)
    """Artifact folder -> files (the dataset's manifest under ``dataset``)."""
    metrics: Mapping[str, float] = field(default_factory=dict)
    """The study run's own metrics."""
    curves: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """(algo, context) -> per-step mean and 95% CI (the bandit regret figure)."""
    query_curves: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )
    """Online studies: (variant, algo) -> queries asked by the end of each episode and the evaluation
    episodes' return there, mean and 95% CI (the sweep's return-against-queries figure)."""
