"""The one place MLflow runs are made from results: a study's report (its run, a train run per fit,
its evaluation, summary and expert runs, tables, figures) and the sweep's run around them.

Everything is logged from the driver process or, for a sweep's study reports, from its report logger
(:mod:`icprl.tracking.background`), one at a time (results come back from Ray first), so many workers
never write one SQLite file at once. Nesting across processes uses the ``mlflow.parentRunId`` tag.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from icprl.config import TrackingConfig, flatten
from icprl.pretrain import checkpoint
from icprl.report import figures, tables
from icprl.report.records import Job, ResultRow, StudyReport
from icprl.store import storage
from icprl.tasks import teachers
from icprl.tracking.mlflow_store import Tracker


def teacher_tags(cfg: Any) -> dict[str, str]:
    """``teacher`` (who labelled the pretraining pairs) and ``eval_teacher`` (the deployment contexts), as
    canonical teacher specs (:mod:`icprl.tasks.teachers`), and ``eval_split`` (``test``: the held-out
    tasks; ``val``: the validation ones)."""
    pre = teachers.parse(cfg.data.teacher, "data.teacher")
    dep = teachers.parse(cfg.eval.teacher, "eval.teacher") if cfg.eval.teacher else pre
    return {"teacher": pre.name, "eval_teacher": dep.name, "eval_split": cfg.eval.split}


def log_report(
    report: StudyReport, cfg: Any, tags: Mapping[str, str], parent: str | None = None, seconds: float | None = None
) -> str:
    """Log ``report`` under a new study run (nested under ``parent``, the sweep's run) of the
    experiment ``cfg.tracking`` names; every run gets the flattened config ``cfg`` as params and the
    study's tags plus ``tags``. Returns the study run's id; a failure marks it FAILED."""
    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    params = flatten(cfg)
    base = {
        "study": report.study,
        "env": report.env,
        "setting": report.setting,
        "preset": cfg.preset,
        "dataset_hash": report.dataset_hash,
        **teacher_tags(cfg),
        **tags,
    }
    run = tr.start(report.run_name, {**base, "kind": "study"}, params, parent)
    try:
        with tempfile.TemporaryDirectory(prefix="icprl-report-") as tmp:
            out = Path(tmp)
            for folder, files in report.artifacts.items():
                for f in files:
                    tr.artifact(run, f, folder)
            train_ids = _train_runs(tr, run, base, params, report.checkpoints)
            for r in report.runs:
                run_tags = {**base, **r.tags}
                if r.train_job is not None and r.train_job in train_ids:
                    run_tags["train_run_id"] = train_ids[r.train_job]
                tr.record(r.name, run_tags, {**params, **r.params}, r.metrics, r.history, run)
            for name, text in report.tables.items():
                (out / name).write_text(text)
                tr.artifact(run, out / name)
            for fig in report.figures:
                tr.artifact(run, fig)
            tr.metrics(run, report.metrics)
            if seconds is not None:
                tr.metrics(run, {"study_seconds": seconds})
        tr.finish(run)
    except BaseException:
        tr.finish(run, "FAILED")
        raise
    return run


def _train_runs(
    tr: Tracker, parent: str, tags: Mapping[str, str], params: Mapping[str, str], checkpoints: Mapping[Job, str]
) -> dict[Job, str]:
    """One child run per (algo, seed) fit: loss curves, best-step metrics, the checkpoint folder."""
    ids = {}
    for (algo, seed), ck in checkpoints.items():
        local_ck = storage.local(ck)  # an object-store checkpoint: this node's copy
        ckpt = checkpoint.read(local_ck)
        figures = {
            "best_val_loss": ckpt["best_val_loss"],
            "best_step": ckpt["best_step"],
            "train_seconds": ckpt["seconds"],
        }
        # a fit's mean optimizer-step time, its Train worker's peak memory and whether it ran in bf16
        # (``train.precision``; checkpoints of older icprl lack them)
        figures |= {k: ckpt[k] for k in ("step_seconds", "peak_rss_mb", "bf16") if k in ckpt}
        rid = tr.record(
            f"train-{algo}-s{seed}",
            {**tags, "kind": "train", "algo": algo, "seed": str(seed), "checkpoint": str(ck)},
            {**params, "algo": algo, "seed": str(seed)},
            figures,
            ckpt["history"],
            parent,
            [(Path(local_ck), "checkpoint")],
        )
        ids[(algo, seed)] = rid
    return ids


def sweep_key(spec: Mapping[str, Any]) -> str:
    """Identifies "the same sweep" for ``--resume``: a hash of what the command asked for."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def open_sweep(cfg: TrackingConfig, experiment: str, name: str, key: str, tags: Mapping[str, str], resume: bool) -> str:
    """Start the sweep's parent run. On ``--resume`` an earlier unfinished run of the same sweep (a
    killed driver leaves it RUNNING) is marked KILLED and tagged with the run that takes over."""
    tr = Tracker(cfg, experiment)
    run_id = tr.start(name, {**tags, "kind": "sweep", "sweep_key": key})
    if resume:
        old = tr.client.search_runs(
            [tr.experiment_id], f"tags.kind = 'sweep' AND tags.sweep_key = '{key}' AND attributes.status != 'FINISHED'"
        )
        for r in old:
            if r.info.run_id != run_id:
                tr.tags(r.info.run_id, {"resumed_by": run_id})
                if r.info.status == "RUNNING":
                    tr.finish(r.info.run_id, "KILLED")
                tr.tags(run_id, {"resumes": r.info.run_id})
    return run_id


def log_reevaluation(
    cfg: Any,
    parent: str | None,
    tags: Mapping[str, str],
    rows: Sequence[ResultRow],
    params: Mapping[str, str],
    seconds: float,
) -> str:
    """``jobs/evaluate.py``'s result: one ``eval`` run (nested under ``parent`` when given) with the
    fits' config and the evaluation's own params, a metric per (method, quality) and the tables."""
    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    run = tr.start(
        f"eval-{params['split']}",
        {**tags, **teacher_tags(cfg), "kind": "eval", "reevaluation": "true"},
        {**flatten(cfg), **params},
        parent,
    )
    try:
        metrics = {f"{r.algo}.{r.quality}.{r.metric}".replace("@", "_"): r.mean for r in rows}
        tr.metrics(run, {**metrics, "seconds": seconds})
        with tempfile.TemporaryDirectory(prefix="icprl-eval-") as tmp:
            for f in tables.write_tables(rows, Path(tmp)):
                tr.artifact(run, f)
        tr.finish(run)
    except BaseException:
        tr.finish(run, "FAILED")
        raise
    return run


def log_search(
    cfg: Any, tags: Mapping[str, str], spec: Any, result: Mapping[str, Any], out: Path, seconds: float
) -> str:
    """``--tune``'s run: the base config and the space as params, the best score, the best config and
    every trial's table as artifacts."""
    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    params = {**flatten(cfg), "search.space": json.dumps(dict(spec.space)), "search.metric": spec.metric,
              "search.num_samples": str(len(result["trials"]))}  # fmt: skip
    run = tr.start(f"search-{spec.study}-{spec.algo}", dict(tags), params)
    tr.metrics(run, {f"best_{spec.metric}": float(result["score"]), "search_seconds": seconds})
    for name in ("best_config.json", "trials.csv"):
        tr.artifact(run, out / name)
    tr.finish(run)
    return run


def log_file(cfg: TrackingConfig, experiment: str, run_id: str, path: Path, folder: str) -> None:
    """One file as an artifact of a run (the sweep's ``git.diff`` under ``provenance``)."""
    Tracker(cfg, experiment).artifact(run_id, path, folder)


def close_sweep(
    cfg: TrackingConfig,
    experiment: str,
    run_id: str,
    rows: Sequence[ResultRow],
    reports: Sequence[StudyReport],
    titles: Mapping[str, str],
    out: Path,
    preset: str,
    metrics: Mapping[str, float],
    status: str = "FINISHED",
    log_file: Path | None = None,
    extra_files: Sequence[Path] = (),
) -> list[Path]:
    """Log the combined table and the figures (written under ``out``), ``extra_files`` (the profile) and
    the sweep's log file to the sweep run, and end it with ``status``."""
    tr = Tracker(cfg, experiment)
    files: list[Path] = []
    try:
        if rows:
            curves = [r.curves for r in reports if r.curves]
            asked = [(r.study, r.query_curves) for r in reports if r.query_curves]
            files = tables.write_tables(rows, out) + figures.figures(
                rows, titles, curves, out / "figures", preset, asked
            )
            for f in files:
                tr.artifact(run_id, f, "figures" if f.parent.name == "figures" else None)
        for f in extra_files:
            if f.is_file():
                tr.artifact(run_id, f, None)
                files.append(f)
        tr.metrics(run_id, metrics)
        if log_file is not None and log_file.is_file():
            tr.artifact(run_id, log_file, "logs")
    finally:
        tr.finish(run_id, status)
    return files
