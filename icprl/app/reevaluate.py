"""``jobs/evaluate.py``: deploy finished fits again, on the held-out or the validation tasks, on some
tasks or context qualities only, or for more episodes, and log the result as an ``eval`` run nested
under the run the fits came from.

The fits' own config (the one in each checkpoint) says which study, dataset and model they are; the
dataset is found in storage (or generated again, deterministically, from that config)."""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mlflow.tracking import MlflowClient

from icprl import studies
from icprl.config import QUALITIES, ExperimentConfig, from_dict, locations, preset
from icprl.datasets import imported
from icprl.pretrain import checkpoint
from icprl.report import tables
from icprl.report.records import Evaluation, Job, ResultRow
from icprl.report.stats import summarize
from icprl.report.summaries import fit_summaries, per_task, runs_by_tasks
from icprl.runtime import cluster, driver
from icprl.runtime import output as runtime_log
from icprl.store import io, storage
from icprl.tasks import registry, teachers
from icprl.tracking.log import log_reevaluation

SPLITS = {"test": "test", "validation": "val"}


class EvaluateError(ValueError):
    """A source that cannot be evaluated (the message is the one line the user sees)."""


@dataclass(frozen=True)
class Source:
    study: str
    cfg: ExperimentConfig
    checkpoints: Mapping[Job, str]
    parent_run: str | None
    """The MLflow run the fits came from (the new eval run is nested under it), if known."""
    brought: str | None = None
    """The store's copy of the brought dataset (``--dataset``) the fits trained on, if they did."""


def parser(doc: str | None = None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="evaluate.py", description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="an MLflow study run (all its fits) or train run (one fit)")
    src.add_argument("--checkpoint", action="append", help="a checkpoint folder (repeatable)")
    ap.add_argument("--split", default="test", choices=sorted(SPLITS), help="held-out (default) or validation tasks")
    ap.add_argument("--tasks", default=None, help="comma-separated task ids of that split (default: all)")
    ap.add_argument("--quality", default=None, help=f"comma-separated context qualities, from {list(QUALITIES)}")
    ap.add_argument("--episodes", type=int, default=None, help="deployment episodes per context (DarkRoom studies)")
    ap.add_argument(
        "--teacher", default=None,
        help="deploy on contexts labelled by this teacher (eval.teacher), e.g. 'mistake(0.2)' (tasks/teachers.py)",
    )  # fmt: skip
    ap.add_argument("--tracking-uri", default=None, help="MLflow store or server (default: ./mlflow.db)")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    ap.add_argument("--num-cpus", type=int, default=None)
    ap.add_argument("--verbose", action="store_true", help="print Ray's own output too (default: to the log file)")
    return ap


def _job_of(ckpt: Mapping[str, Any]) -> Job:
    return (str(ckpt["algo"]), int(ckpt["seed"]))


def from_checkpoints(paths: Sequence[str], tracking_uri: str) -> Source:
    cks, study, cfg, brought = {}, None, None, None
    for p in paths:
        try:
            c = checkpoint.read(storage.local(p))
        except Exception as e:  # noqa: BLE001 - a missing folder or a file of another kind
            raise EvaluateError(f"--checkpoint {p!r}: not a readable icprl checkpoint ({e})") from None
        if study not in (None, c["study"]):
            raise EvaluateError(f"--checkpoint {p!r}: a {c['study']} fit; the others are {study} fits")
        study, cfg = c["study"], from_dict(ExperimentConfig, c["config"])
        cks[_job_of(c)] = p
        data = c.get("dataset")
        if data and storage.exists(storage.join(data, io.MANIFEST)) and imported.is_imported(io.read_manifest(data)):
            brought = data  # a generated dataset is made again from the config (or found by its hash)
    client = MlflowClient(tracking_uri)
    parent = None
    for exp in client.search_experiments():
        hits = client.search_runs([exp.experiment_id], f"tags.checkpoint = '{paths[0]}'", max_results=1)
        if hits:
            parent = hits[0].info.run_id
            break
    assert study is not None and cfg is not None
    return Source(study, cfg, cks, parent, brought)


def from_run(run_id: str, tracking_uri: str) -> Source:
    client = MlflowClient(tracking_uri)
    try:
        run = client.get_run(run_id)
    except Exception as e:  # noqa: BLE001 - MLflow's error for an unknown id
        raise EvaluateError(f"--run {run_id!r}: no such run in {tracking_uri} ({type(e).__name__})") from None
    kind = run.data.tags.get("kind")
    if kind == "train":
        trains = [run]
    elif kind == "study":
        q = f"tags.mlflow.parentRunId = '{run_id}' AND tags.kind = 'train'"
        trains = client.search_runs([run.info.experiment_id], q, max_results=1000)
    else:
        raise EvaluateError(f"--run {run_id!r}: a {kind or 'non-icprl'} run; pass a study run or one of its train runs")
    paths = [r.data.tags["checkpoint"] for r in trains if r.data.tags.get("checkpoint")]
    if not paths:
        raise EvaluateError(f"--run {run_id!r}: its train runs name no checkpoint (logged before icprl recorded them)")
    src = from_checkpoints(paths, tracking_uri)
    return dataclasses.replace(src, parent_run=run_id)


def select(ev: Evaluation, tasks: set[int] | None, qualities: set[str] | None) -> Evaluation:
    """The rows of ``ev`` on ``tasks`` and of ``qualities`` (None: all)."""
    keep = np.ones(len(ev.values), bool)
    if tasks is not None:
        keep &= np.isin(ev.task_id, list(tasks))
    if qualities is not None:
        keep &= np.isin(ev.group.astype(str), list(qualities))
    pick = lambda x: None if x is None else np.asarray(x)[keep]  # noqa: E731
    return dataclasses.replace(
        ev, values=ev.values[keep], task_id=ev.task_id[keep], group=ev.group[keep], success=pick(ev.success),
        context_return=pick(ev.context_return), episodes=int(ev.values[keep].size),
    )  # fmt: skip


def rows(
    study: str, evals: Mapping[Job, Evaluation], manifest: Mapping[str, Any] | None = None,
    cfg: ExperimentConfig | None = None, fit_metrics: bool = True,
) -> list[ResultRow]:  # fmt: skip
    """Mean, 95% stratified-bootstrap CI and IQM per method and context quality (seeds x held-out
    tasks, a task's selected contexts averaged): the return (DarkRoom: the mean of a context's
    episodes), or for bandits the weak regret at the horizon.
    Beside them, where the study has them: the contexts' own mean return (the behavior line) and, on
    DarkRoom goals, the optimal return of the same contexts' goals. With ``fit_metrics``, each
    method's fit-level figures (an evaluation's ``metrics``, measured over all the split's contexts)
    over its seeds, quality ``all``."""
    s = studies.get(study)
    out = []
    nan = float("nan")
    for algo in dict.fromkeys(a for a, _ in evals):
        mine = [e for (a, _), e in evals.items() if a == algo]
        groups = {str(g) for e in mine for g in e.group}
        for g in sorted(groups, key=lambda q: (QUALITIES.index(q) if q in QUALITIES else len(QUALITIES), q)):
            keep = [e.group.astype(str) == g for e in mine]
            parts = [e.values[k] for e, k in zip(mine, keep, strict=True)]
            if s.env == "dueling_bandit":  # offline or online: the weak regret at the horizon
                last, metric = [p[:, -1] for p in parts], f"weak_regret@h{parts[0].shape[-1]}"
            elif g == "online":  # DarkRoom online: the last evaluation episode's return
                last, metric = [p[:, -1] for p in parts], f"return@ep{parts[0].shape[-1]}"
            else:
                last, metric = parts, "return"
            tasks = [per_task(v, e.task_id[k]) for v, e, k in zip(last, mine, keep, strict=True)]
            summary = summarize(runs_by_tasks(tasks))
            behavior = optimum = nan
            if all(e.context_return is not None for e in mine):
                behavior = float(
                    np.concatenate([np.asarray(e.context_return)[k] for e, k in zip(mine, keep, strict=True)]).mean()
                )
            if s.env == "darkroom" and manifest is not None and cfg is not None:
                ids = np.concatenate([e.task_id[k] for e, k in zip(mine, keep, strict=True)])
                goals = np.asarray(manifest["goals"], dtype=np.int64)[ids]
                optimum = float(np.mean(registry.get(cfg.env.name).optimal_return(goals, cfg.env)))
            out.append(ResultRow(study, "reevaluated", s.env, s.setting, algo, g, metric, *summary, behavior, optimum))
        if fit_metrics:  # each fit's own figures over its seeds (ICRG's reward estimator, Meta-World's actions)
            names = [k for k in mine[0].metrics if "." not in k and all(k in e.metrics for e in mine)]
            seeds = [seed for a, seed in evals if a == algo]
            for k, summary in fit_summaries(evals, seeds, [algo], names).get(algo, {}).items():
                out.append(ResultRow(study, "reevaluated", s.env, s.setting, algo, "all", k, *summary, nan, nan))
    return out


def build_source(args: argparse.Namespace) -> tuple[Source, str]:
    """The fits to evaluate and the MLflow store, with the flags checked (raises :class:`EvaluateError`)."""
    uri = args.tracking_uri or locations.resolve(preset("laptop")).tracking.tracking_uri
    src = from_run(args.run, uri) if args.run else from_checkpoints(args.checkpoint, uri)
    cfg = src.cfg
    if args.episodes is not None:
        if not src.study.startswith("darkroom"):
            raise EvaluateError(
                f"--episodes: {src.study} deploys each context once (Meta-World: one episode; bandits: one run)"
            )
        if args.episodes < 1:
            raise EvaluateError(f"--episodes {args.episodes}: must be at least 1")
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, episodes_per_context=args.episodes))
    if args.teacher is not None:
        if src.brought is not None:
            raise EvaluateError("--teacher: these fits trained on a brought dataset, whose labels are its own")
        try:
            teachers.pair(cfg.data.teacher, args.teacher, studies.get(src.study).setting,
                          getattr(studies.get(src.study), "teacher_scale", False))  # fmt: skip
        except teachers.TeacherError as e:
            raise EvaluateError(f"--teacher {args.teacher!r}: {str(e).replace('eval.teacher: ', '')}") from None
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, teacher=args.teacher))
    cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, tracking_uri=uri))
    return dataclasses.replace(src, cfg=cfg), uri


def parse_filters(args: argparse.Namespace, own_labels: bool = False) -> tuple[set[int] | None, set[str] | None]:
    """``--tasks`` and ``--quality`` as sets; qualities are checked against the generated data's names
    unless the fits trained on a brought dataset (``own_labels``: its own names, checked once read)."""
    tasks = None
    if args.tasks:
        try:
            tasks = {int(t) for t in args.tasks.split(",") if t.strip()}
        except ValueError:
            raise EvaluateError(f"--tasks {args.tasks!r}: expected comma-separated task ids, e.g. 80,81") from None
    qualities = None
    if args.quality:
        qualities = {q.strip() for q in args.quality.split(",") if q.strip()}
        bad = qualities - {*QUALITIES, "uniform", "dirichlet", "dts"}
        if bad and not own_labels:
            raise EvaluateError(f"--quality {args.quality!r}: unknown {sorted(bad)}; choose from {list(QUALITIES)}")
    return tasks, qualities


def run(args: argparse.Namespace, say: Any = print) -> int:
    """Deploy, print the table, log the ``eval`` run; returns the exit status."""
    src, uri = build_source(args)
    tasks, qualities = parse_filters(args, src.brought is not None)
    split = SPLITS[args.split]
    study = studies.get(src.study)
    root = storage.root(src.cfg.storage)
    logs = (
        (Path(root) if not storage.is_uri(root) else storage.cache_dir())
        / "logs"
        / time.strftime("evaluate-%Y%m%d-%H%M%S")
    )
    t0 = time.perf_counter()
    with runtime_log.capture(logs / "ray.log", args.verbose) as out:
        line = lambda msg: print(msg, file=out, flush=True)  # noqa: E731
        cluster.init_ray(args.address, args.num_cpus)
        what = f"{len(src.checkpoints)} {study.name} fit(s) on the {args.split} tasks"
        line(f"evaluating {what}; Ray's output: {logs / 'ray.log'}")
        run = driver.StudyRun(study, src.cfg, say=line, dataset=src.brought)
        data, evals = driver.evaluate_checkpoints(run, src.checkpoints, split)
    all_evals = evals
    evals = {job: select(ev, tasks, qualities) for job, ev in evals.items()}
    empty = [job for job, ev in evals.items() if len(ev.values) == 0]
    if empty:
        have = sorted({str(g) for ev in all_evals.values() for g in ev.group})
        raise EvaluateError(
            f"no {args.split} context matches --tasks {args.tasks} --quality {args.quality} (its qualities: {have})"
        )
    # fit-level figures cover every context of the split: shown only where none was left out
    result = rows(src.study, evals, data.manifest, src.cfg, fit_metrics=tasks is None and qualities is None)
    params = {
        "split": args.split, "tasks": args.tasks or "all", "quality": args.quality or "all",
        "episodes_per_context": str(src.cfg.eval.episodes_per_context), "dataset": data.dataset,
        "eval_teacher": src.cfg.eval.teacher or src.cfg.data.teacher,
        "checkpoints": ",".join(sorted(src.checkpoints.values())),
    }  # fmt: skip
    seconds = time.perf_counter() - t0
    text = tables.paper_tables(result, {study.name: f"{study.title}, re-evaluated on {args.split}"})
    run_id = log_reevaluation(src.cfg, src.parent_run, {"study": study.name, "env": study.env}, result, params, seconds)
    where = f"nested under {src.parent_run}" if src.parent_run else "(no source run found: top level)"
    say(f"\n{text}\n\nMLflow eval run {run_id} {where}; {len(src.checkpoints)} fit(s) in {seconds:.0f}s")
    return 0
