"""The driver: runs studies through their protocol (:class:`~icprl.studies.base.Study`).

Each study in turn gets its prerequisites (expert actors) and its dataset (Ray Data); then the
trials of **all** of them run in one Ray Tune run; then each runs its baselines (one-CPU tasks),
writes its report and logs it to MLflow (from this process only). It names no study.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from icprl.config import ExperimentConfig, to_dict
from icprl.report.records import Evaluation, Job, StudyReport
from icprl.runtime import data, experts
from icprl.runtime.cluster import resolve_device
from icprl.runtime.evaluate import call_remote
from icprl.runtime.progress import TrialView
from icprl.runtime.trials import TrialBatch, run_trials
from icprl.store import io, storage
from icprl.studies.base import Context, DataPlan, Say, Study
from icprl.tracking.log import log_report


@dataclass(frozen=True)
class StudyRun:
    """One study at one config (a search-space grid's variant) within a sweep."""

    study: Study
    cfg: ExperimentConfig
    variant: str = "default"
    tags: Mapping[str, str] = field(default_factory=dict)
    """Added to every MLflow run of the study; ``sweep_run_id`` also nests its run under the sweep's."""
    say: Say = print
    resume: bool = False


@dataclass(frozen=True)
class StudyResult:
    report: StudyReport
    run_id: str
    """The study's MLflow run."""
    dataset: str
    seconds: float
    checkpoints: Mapping[Job, str] = field(default_factory=dict)
    evals: Mapping[Job, Evaluation] = field(default_factory=dict)
    data_seconds: float = 0.0
    """Prerequisites and dataset, from the study's start."""
    experts: Mapping[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class _Prepared:
    t0: float
    plan: DataPlan
    dataset: str
    manifest: Mapping[str, Any]
    experts: Mapping[int, str]
    batch: TrialBatch
    seconds: float


def _prepare(run: StudyRun) -> _Prepared:
    t0 = time.perf_counter()
    study, cfg = run.study, run.cfg
    need = study.prerequisites(cfg)
    paths: Mapping[int, str] = {}
    if need is not None:
        root = storage.join(storage.root(cfg.storage), "experts")
        paths = experts.train_experts(need.metaworld, need.tasks, root, run.say)
    plan = study.data(cfg, paths, run.say)
    dataset = data.build(plan, cfg.storage)
    manifest = io.read_manifest(dataset)
    run.say(f"data: {dataset} ({manifest['row_counts']} rows)")
    trials = study.trials(cfg, plan)
    device = resolve_device(trials.train.device)
    batch = TrialBatch(
        to_dict(cfg), trials.jobs, dataset, device, study, trials.train, trials.names, run.say, run.resume
    )
    return _Prepared(t0, plan, dataset, manifest, paths, batch, time.perf_counter() - t0)


def run_studies(
    runs: Sequence[StudyRun], view: TrialView | None = None, on_stage: Callable[[int, str], None] | None = None
) -> list[StudyResult]:
    """Run several studies as one sweep (trials shown through ``view``: :func:`run_trials`).
    ``on_stage(i, stage)`` hears when study ``i`` enters ``data``, ``trials``, ``logging``, ``done``."""
    stage = on_stage or (lambda i, s: None)
    prepared = []
    for i, run in enumerate(runs):
        stage(i, "data")
        prepared.append(_prepare(run))
    for i in range(len(runs)):
        stage(i, "trials")
    outcomes = run_trials([p.batch for p in prepared], view)
    results = []
    for i, (run, p, (checkpoints, evals)) in enumerate(zip(runs, prepared, outcomes, strict=True)):
        stage(i, "logging")
        baselines = run.study.baselines(run.cfg, p.dataset)
        refs = {b.key: call_remote.remote(b.fn, *b.args) for b in baselines}
        done = {k: ray.get(r) for k, r in refs.items()}
        if baselines:
            run.say(f"baselines: {len(done)} done")
        with tempfile.TemporaryDirectory(prefix="icprl-report-") as out:
            ctx = Context(
                run.cfg, run.variant, p.plan, p.dataset, p.manifest, p.experts, checkpoints, evals,
                done, Path(out), run.say,
            )  # fmt: skip
            report = run.study.report(ctx)
            seconds = time.perf_counter() - p.t0
            run_id = log_report(report, run.cfg, run.tags, run.tags.get("sweep_run_id"), seconds)
        results.append(StudyResult(report, run_id, p.dataset, seconds, checkpoints, evals, p.seconds, p.experts))
        stage(i, "done")
    return results


def run_study(study: Study, cfg: ExperimentConfig, say: Say = print, resume: bool = False) -> StudyResult:
    """One study alone on the connected Ray cluster (its trials in a Tune run of their own), logged
    to MLflow; ``jobs/full_sweep.py`` pools several studies' trials instead."""
    return run_studies([StudyRun(study, cfg, say=say, resume=resume)])[0]
