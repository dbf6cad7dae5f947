"""Every trial of a sweep in one Ray Tune run: a TorchTrainer fit, then its evaluation on an
evaluation actor, recorded under ``<storage>/trials/<run name>`` so a ``--resume`` skips it."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import ray
from ray import tune
from ray.tune.integration.ray_train import TuneReportCallback

from icprl.config import ExperimentConfig, fit_train, from_dict
from icprl.pretrain.fit import TIMING_KEYS
from icprl.report.records import Evaluation, Job, TrialTiming
from icprl.runtime import evaluate as evaluation
from icprl.runtime.cluster import cluster_cpus
from icprl.runtime.evaluate import EvaluatorPool
from icprl.runtime.fit import FitJob, finished_checkpoint, fit_jobs
from icprl.runtime.pack import EarlyDeployments
from icprl.runtime.progress import (
    PlainDisplay,
    TrialsFailed,
    TrialView,
    _Progress,
    first_error_line,
    study_label,
    trial_label,
)
from icprl.runtime.trial_records import TRIAL_RESULT, deployment_key, read_trial, trial_dir, write_trial
from icprl.store import storage
from icprl.studies.base import Study

TRIAL_MEMORY = 256 * 2**20
"""Bytes of Ray's ``memory`` resource one trial's driver books (it holds one evaluation record)."""


class TrialBatch(NamedTuple):
    """One study's (algorithm, seed) trials over its dataset, as the study hands them to the sweep."""

    cfg_dict: dict[str, Any]
    jobs: list[Job]
    dataset: str
    """The dataset's ref (:mod:`icprl.store.storage`): a path, or a URI every node reads its own copy of."""
    device: str
    study: Study
    train: Any
    """The study's TrainConfig: ``num_workers`` Train workers of ``cpus_per_worker`` CPUs per fit."""
    names: Mapping[Job, str]
    """Each job's run name (its checkpoint folder and trial record)."""
    progress: Callable[[str], None]
    resume: bool = False
    provenance: Mapping[str, str] = {}
    """Tags written into each fit's checkpoint."""


class Outcome(NamedTuple):
    """A batch's checkpoints, evaluations and trial timings, per job."""

    checkpoints: dict[Job, str]
    evals: dict[Job, Evaluation]
    timings: dict[Job, TrialTiming]


class _TrialSpec(NamedTuple):
    """What a trial needs of its batch (picklable: no progress callbacks)."""

    cfg_dict: dict[str, Any]
    dataset: str
    device: str
    study: Study
    workers: int
    worker_cpus: float
    resume: bool
    provenance: Mapping[str, str]


def _trial(
    config: dict[str, Any],
    specs: list[_TrialSpec],
    crash_after_fit: tuple[str, ...] = (),
    fail_trial: tuple[str, ...] = (),
) -> None:
    """One Tune trial: fit its jobs (one (algorithm, seed) of one study, or a pack of several, in turn)
    on one TorchTrainer, evaluate each on the trial's evaluation actors, record each under
    ``<storage>/trials/<run name>`` and report the evaluations' scalars to Tune.

    A retried trial (Tune's ``FailureConfig``) or a ``--resume``d one takes the checkpoint a job's fit
    already left in storage instead of training it again. ``crash_after_fit`` names runs whose first
    attempt kills its own process after the fit (the fault-tolerance test); ``fail_trial`` names
    runs every attempt of which raises before its fit (the failure-report test)."""
    pack = config["job"]["pack"]
    cfgs = {j["batch"]: from_dict(ExperimentConfig, specs[j["batch"]].cfg_dict) for j in pack}  # parsed once
    todo: list[tuple[dict[str, Any], str]] = []
    done: dict[str, str] = {}
    for j in pack:
        spec = specs[j["batch"]]
        name, study = j["run_name"], spec.study.name
        if name in fail_trial:
            raise RuntimeError(f"ICPRL_FAIL_TRIAL: {study} {j['algo']} seed {j['seed']} fails on purpose")
        store = cfgs[j["batch"]].storage
        marker = storage.join(trial_dir(store, name), "fit_done")
        ckpt = finished_checkpoint(store, name) if (spec.resume or storage.exists(marker)) else None
        if ckpt is not None:
            print(f"[{study} {j['algo']} seed {j['seed']}] reusing the finished fit {ckpt}", flush=True)
            done[name] = ckpt
        else:
            todo.append((j, marker))
    timing: dict[str, tuple[float | None, dict[str, Any]]] = {}
    # each job's evaluation goes to the trial's evaluation actors, dealt round-robin (a pack's deployments
    # run side by side): a fit found in storage at once, a packed job's as its fit ends (EarlyDeployments)
    actors = config["job"]["evaluators"]
    pending: dict[int, tuple[Any, str | None, str]] = {}  # k -> (result ref, actor, the checkpoint deployed)

    def submit(k: int, ckpt: str) -> None:
        j = pack[k]
        spec, cfg = specs[j["batch"]], cfgs[j["batch"]]
        evaluation.use_actor(actors[k % len(actors)])
        try:
            args = (cfg, ckpt, spec.dataset, int(j["seed"]), *evaluation.split_args(cfg.eval.split))
            pending[k] = (evaluation.evaluate(spec.study.evaluate, *args), evaluation.evaluated_on(), ckpt)
        finally:
            evaluation.use_actor(None)

    for k, j in enumerate(pack):
        if j["run_name"] in done:
            submit(k, done[j["run_name"]])
    if todo:
        first = specs[todo[0][0]["batch"]]
        indices = [pack.index(j) for j, _ in todo] if len(pack) > 1 else None
        jobs = [
            FitJob(cfgs[j["batch"]], specs[j["batch"]].study, j["algo"], int(j["seed"]), specs[j["batch"]].dataset,
                   dict(specs[j["batch"]].provenance), j["run_name"], marker if indices is not None else None)
            for j, marker in todo
        ]  # fmt: skip
        t0 = time.perf_counter()
        with EarlyDeployments([(pack.index(j), m) for j, m in todo] if indices is not None else [], submit):
            fitted = fit_jobs(
                jobs, first.device, first.workers, config["job"]["run_name"], [TuneReportCallback()],
                first.worker_cpus, indices=indices,
            )  # fmt: skip
        wall = time.perf_counter() - t0
        # Train's start-up and end, paid once by a pack, shared evenly by its jobs
        own = [float(m.get("seconds") or 0.0) for _, m in fitted]
        overhead = max(0.0, wall - sum(own)) / len(fitted)
        for ((j, marker), (ckpt, metrics)), s in zip(zip(todo, fitted, strict=True), own, strict=True):
            done[j["run_name"]] = ckpt
            fit_seconds = wall if indices is None else s + overhead
            timing[j["run_name"]] = (fit_seconds, {key: metrics.get(key) for key in TIMING_KEYS})
            if indices is None or not storage.exists(marker):  # a packed job's: written by its Train worker
                storage.write_bytes(marker, ckpt.encode())
        crashing = [j for j, marker in todo if j["run_name"] in crash_after_fit]
        if crashing:
            j = crashing[0]
            print(f"[{specs[j['batch']].study.name} {j['algo']} seed {j['seed']}] crash_after_fit: killing the "
                  "trial process", flush=True)  # fmt: skip
            os._exit(1)
    # the rest (all of an unpacked trial's; a job Train fitted again after a worker failed), then each
    # record as it comes back
    for k, j in enumerate(pack):
        if k not in pending or pending[k][2] != done[j["run_name"]]:
            submit(k, done[j["run_name"]])
    scalars: dict[str, Any] = {}
    for k, j in enumerate(pack):
        (ref, evaluated_on, _), spec, cfg, name = pending[k], specs[j["batch"]], cfgs[j["batch"]], j["run_name"]
        ev = ray.get(ref)
        fit_seconds, worker = timing.get(name, (None, dict.fromkeys(TIMING_KEYS)))
        record = {
            "job": (j["algo"], int(j["seed"])), "checkpoint": done[name], "eval": ev, "evaluated_on": evaluated_on,
            "timing": TrialTiming(fit_seconds, ev.seconds, *(worker[key] for key in TIMING_KEYS)),
            "deployed_as": deployment_key(spec.study.name, spec.dataset, spec.cfg_dict),
        }  # fmt: skip
        write_trial(cfg.storage, name, record)
        scalars = ev.scalars() if len(pack) == 1 else scalars
    tune.report({"evaluated": len(pack), **scalars})


def packs(grid: list[dict[str, Any]], pack: bool) -> list[list[dict[str, Any]]]:
    """The trials of a sweep: one job each, or with ``pack`` (``ExperimentConfig.pack_fits``) every job
    in one trial, in order, so the sweep starts one TorchTrainer for all of its fits."""
    if not pack or len(grid) <= 1:
        return [[g] for g in grid]
    return [list(grid)]


def longest_first(
    grid: list[dict[str, Any]], batches: list[TrialBatch], seconds: dict[str, float] | None = None
) -> list[dict[str, Any]]:
    """``grid``'s jobs by their study's estimated trial time (:meth:`Study.cost`) in whole minutes,
    longest first; ties (the estimate is no finer than that) keep the sweep's order. Tune starts trials
    in grid order as slots free up, so the long fits (ICRG's three stages) start first and the short
    ones fill in beside them, instead of the last long fit running alone at the end: the schedule
    :func:`icprl.estimate.sweep_seconds` assumes. ``seconds``: :func:`planned_seconds`, if at hand."""
    seconds = planned_seconds(batches) if seconds is None else seconds
    return sorted(grid, key=lambda g: -round(seconds.get(g["run_name"], 0.0) / 60))


def planned_seconds(batches: list[TrialBatch]) -> dict[str, float]:
    """Every job's estimated seconds (:meth:`Study.cost`, the estimate's model), by run name."""
    out: dict[str, float] = {}
    for b in batches:
        cost = {(t.algo, int(t.seed)): t.seconds for t in b.study.cost(from_dict(ExperimentConfig, b.cfg_dict)).trials}
        out.update({b.names[j]: cost[(j[0], int(j[1]))] for j in b.jobs if (j[0], int(j[1])) in cost})
    return out


def run_trials(
    batches: list[TrialBatch],
    view: TrialView | None = None,
    pool: EvaluatorPool | None = None,
    early: Callable[[list[str]], None] | None = None,
) -> list[Outcome]:
    """Run every job of every batch as a trial of **one** Ray Tune run (:func:`_trial`: a
    TorchTrainer fit, then its evaluation on a one-CPU task); return each batch's checkpoints and
    evaluations.

    A trial's driver books no CPU; a fit books ``num_workers x cpus_per_worker`` CPUs and an
    evaluation one, so at most ``cluster CPUs // that`` trials run at once: Train workers,
    evaluation and Ray Data never wait on each other (no deadlock on 2 cores), and on a cluster the
    trials of every study and variant of a sweep run side by side. Failed trials are retried twice.
    With ``resume``, trials that finished before (their record is in storage) are not run again, and
    a fit that finished before its evaluation is reused.

    ``view`` says how to show the trials (default: plain lines through the first batch's progress
    printer). A trial that fails after its retries ends the run with :class:`TrialsFailed`, naming
    it, its error and the file with its traceback.

    Fault injection for the tests, read in the driver's environment: ``ICPRL_CRASH_AFTER_FIT=
    <study>/<algo>/<seed>`` makes that trial's first attempt kill its own process right after its
    fit; ``ICPRL_FAIL_TRIAL=<study>/<algo>/<seed>`` makes every attempt of it raise before its fit.

    The evaluation actors come from ``pool`` (its owner keeps them for the work after the trials) or
    from a pool of this call's own. When the trials leave trial slots free (fewer trials than slots: one
    pack), ``early`` is called with the actors those slots would use, before the trials start, so the
    caller can put work that needs no fit there (a sweep's baselines)."""
    if not batches:
        return []
    for b in batches:
        if b.train.num_workers < 1:
            raise ValueError(
                f"{b.study.name}: train.num_workers = {b.train.num_workers}; a sweep's fits need at least one Ray "
                "Train worker (Train's local mode, 0, does not run inside a Tune trial)"
            )
    slots = cluster_cpus()
    fit_cost = max(b.train.num_workers * b.train.cpus_per_worker for b in batches)
    if fit_cost > slots:
        raise ValueError(f"a fit's Train workers book {fit_cost} CPUs, more than the cluster's {slots}")
    crash, fail = os.environ.get("ICPRL_CRASH_AFTER_FIT", ""), os.environ.get("ICPRL_FAIL_TRIAL", "")
    view = view or TrialView(PlainDisplay(batches[0].progress), [""] * len(batches), {})
    display, labels = view.display, view.labels
    outcomes: list[Outcome] = []
    grid, crash_after_fit, fail_trial = [], [], []
    names: dict[str, str] = {}
    steps: dict[str, tuple[int, tuple[str, ...]]] = {}
    jobs_of: dict[str, list[tuple[str, int, tuple[str, ...]]]] = {}
    pack_fits = all(bool(b.cfg_dict.get("pack_fits")) for b in batches)
    for i, b in enumerate(batches):
        store = storage.root(b.cfg_dict["storage"])
        batch_cfg = from_dict(ExperimentConfig, b.cfg_dict)
        checkpoints: dict[Job, str] = {}
        evals: dict[Job, Any] = {}
        timings: dict[Job, TrialTiming] = {}
        reused = []
        for job in b.jobs:
            name = b.names[job]
            rec = read_trial(store, name) if b.resume else None
            if rec is not None and rec.get("deployed_as") == deployment_key(b.study.name, str(b.dataset), b.cfg_dict):
                checkpoints[job], evals[job] = rec["checkpoint"], rec["eval"]
                timings[job] = TrialTiming(None, 0.0)  # not run in this sweep
                reused.append(f"{job[0]} seed {job[1]}")
                continue
            if not b.resume:
                storage.delete(trial_dir(store, name))
            grid.append({"batch": i, "algo": job[0], "seed": job[1], "run_name": name})
            names[name] = trial_label(b.study.name, labels[i], job)
            own_steps = fit_train(batch_cfg, b.study.train_field, job[0]).max_steps
            steps[name] = (own_steps, view.stages.get((i, job[0]), ()))
            key = f"{b.study.name}/{job[0]}/{job[1]}"
            if crash == key:
                crash_after_fit.append(name)
            if fail == key:
                fail_trial.append(name)
        if reused:
            display.line(
                f"{study_label(b.study.name, labels[i])}: {len(reused)} trial(s) finished before, not run again: "
                + ", ".join(reused)
            )
        outcomes.append(Outcome(checkpoints, evals, timings))
    if grid:
        concurrent = max(1, int(slots // fit_cost))
        # once, for the trial order and the console's ETA: the start line's prices where it has them
        priced = {n: view.priced.get(n, s * view.scale) for n, s in planned_seconds(batches).items()}
        if not pack_fits:
            grid = longest_first(grid, batches, priced)
        if pack_fits and len({(b.device, b.train.num_workers, b.train.cpus_per_worker) for b in batches}) > 1:
            raise ValueError(
                "pack_fits packs every study's fits onto the same Train workers: the studies of this sweep ask "
                "for different train.device, train.num_workers or train.cpus_per_worker"
            )
        trials = []
        for p in packs(grid, pack_fits):
            # a pack's Ray results folder: its first job's name, marked (no lone fit of that job clashes)
            run_name = p[0]["run_name"] if len(p) == 1 else f"{p[0]['run_name']}-pack{len(p)}"
            trials.append({"pack": p, "run_name": run_name})
            jobs_of[run_name] = [(names[g["run_name"]], *steps[g["run_name"]]) for g in p]
        n_eval = min(concurrent, len(grid))
        own = pool is None
        pool = pool if pool is not None else EvaluatorPool()
        actor_names = pool.ensure(n_eval)[:n_eval]
        for k, t in enumerate(trials):  # trials launched one after another get different evaluators
            t["evaluators"] = actor_names if len(trials) == 1 else [actor_names[k % n_eval]]
        specs = [
            _TrialSpec(b.cfg_dict, str(b.dataset), b.device, b.study, b.train.num_workers, b.train.cpus_per_worker,
                       b.resume, dict(b.provenance))
            for b in batches
        ]  # fmt: skip
        store = storage.root(batches[0].cfg_dict["storage"])
        trainable = tune.with_resources(
            tune.with_parameters(
                _trial, specs=specs, crash_after_fit=tuple(crash_after_fit), fail_trial=tuple(fail_trial)
            ),
            # no CPU (the fit's Train workers and the evaluation task hold those); Tune refuses an
            # all-zero request, so the driver books the memory it needs for evaluation records
            {"CPU": 0, "memory": TRIAL_MEMORY},
        )
        studies = "-".join(dict.fromkeys(b.study.name for b in batches))
        tuner = tune.Tuner(
            trainable,
            param_space={"job": tune.grid_search(trials)},
            tune_config=tune.TuneConfig(max_concurrent_trials=concurrent, reuse_actors=True),
            run_config=tune.RunConfig(
                name=f"{studies}-{time.strftime('%Y%m%d-%H%M%S')}",
                storage_path=storage.join(store, "tune"),
                failure_config=tune.FailureConfig(max_failures=2),
                callbacks=[_Progress(display, jobs_of)],
                verbose=0,
            ),
        )
        # the model's estimate priced every job; under --resume only the grid's run, so it is scaled by their
        # share (the start line's prices, where it has them, price the reused ones at their evaluation already)
        planned = {names[g["run_name"]]: priced[g["run_name"]] for g in grid if g["run_name"] in priced}
        every = sum(priced.values())
        share = 1.0 if view.priced or every <= 0 else sum(planned.values()) / every
        display.trials_planned(len(grid), view.estimate * share, planned)
        if early is not None and len(trials) < concurrent:
            # the slots no trial takes, at most as many as the trials' own actors: a lone pack evaluates
            # only once all its fits are done, so its second actor (and on) is free while it fits;
            # unpacked trials with slots to spare get that many new actors
            spare = min(concurrent - len(trials), n_eval)
            early(pool.ensure(len(trials) + spare)[len(trials) : len(trials) + spare])
        try:
            results = tuner.fit()
        finally:
            if own:
                pool.close()
        missing = []
        for g in grid:
            b = batches[g["batch"]]
            job = (g["algo"], g["seed"])
            rec = read_trial(b.cfg_dict["storage"], g["run_name"])
            if rec is None:
                missing.append(g["run_name"])
                continue
            out = outcomes[g["batch"]]
            out.checkpoints[job], out.evals[job] = rec["checkpoint"], rec["eval"]
            out.timings[job] = rec.get("timing") or TrialTiming(None, 0.0)
        if missing:
            packed = {r: "pack of " + ", ".join(lab for lab, *_ in js) for r, js in jobs_of.items() if len(js) > 1}
            raise TrialsFailed(_failure(results, missing, {**names, **packed}, store))
    return outcomes


def _failure(results: Any, missing: list[str], names: dict[str, str], store: str) -> str:
    """One line: the first trial that failed, its error and its traceback file, and how many did not finish."""
    failed = [r for r in results if r.error is not None]
    others = f" ({len(missing)} of {len(names)} trials did not finish)" if len(missing) > 1 else ""
    if failed:
        r = failed[0]
        run = (r.config or {}).get("job", {}).get("run_name", "")
        where = storage.join(r.path, "error.txt") if r.path else "the Tune run folder"
        return f"trial {names.get(run, run)} failed: {first_error_line(r.error)} (traceback: {where}){others}"
    # every trial ended without an error but left no record: the records went elsewhere
    first = missing[0]
    return (
        f"trial {names[first]} ended without writing its record {storage.join(trial_dir(store, first), TRIAL_RESULT)}"
        f"{others}"
    )
