"""Ray at the edges: dataset generation through Ray Data, pretraining on Ray Train, evaluation tasks.

Every function here wraps a plain-Python stage (``icprl.data.build``, ``icprl.train``,
``icprl.deploy``, ``icprl.bandit_study``) and adds only scheduling, resources and storage.
"""

from __future__ import annotations

import logging
import os
import pickle
import tempfile
import time
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import pyarrow as pa
import pyarrow.parquet as pq
import ray
import torch
from ray.tune import Callback as TuneCallback

from icprl import storage
from icprl.config import ExperimentConfig, from_dict, to_dict
from icprl.data import build, io, schema

Job = tuple[str, int]
"""(algorithm, pretraining seed)."""


def resolve_device(preference: str) -> str:
    """Pick the training device once, from config, for the Train workers (not for this driver).

    ``auto`` takes CUDA when the connected Ray cluster has GPUs now, or this machine does. On a
    cluster whose GPU workers scale from zero, say ``cuda``: the fits then wait for GPU nodes.
    """
    if preference not in ("auto", "cpu", "cuda"):
        raise ValueError(f"train.device must be auto, cpu or cuda, got {preference!r}")
    if preference == "auto":
        cluster_gpus = ray.cluster_resources().get("GPU", 0) if ray.is_initialized() else 0
        return "cuda" if cluster_gpus > 0 or torch.cuda.is_available() else "cpu"
    return preference


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Connect to ``address`` (a cluster, or ``auto`` inside ``ray job submit``) or start a local Ray."""
    if ray.is_initialized():
        return
    # Tune's automatic TensorBoard/CSV/JSON loggers write files nobody reads (results come back as
    # trial records) and print a TensorBoard hint; the driver reads this when Tune starts
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
    # RAY_TRAIN_ENABLE_PRINT_PATCH: Train V2 reroutes print() in its workers to a logger that prints
    # it again, so every line of a worker came out twice
    env = {"env_vars": {"PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1", "RAY_TRAIN_ENABLE_PRINT_PATCH": "0"}}
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, runtime_env=env, log_to_driver=True)
    else:
        # One machine has no node that can be drained: Train's preemption watcher (an actor process
        # per fit, polling for node drains) only costs start-up CPU here. Clusters keep it.
        env["env_vars"]["RAY_TRAIN_ENABLE_PREEMPTION_WATCHER"] = "0"
        # "local": a new Ray of our own, even where `ray start` left a cluster running on this machine
        ray.init(address="local", num_cpus=num_cpus, runtime_env=env, include_dashboard=False, log_to_driver=True)


def cluster_cpus() -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


# --------------------------------------------------------------------------------------------- data
def build_tables(
    digest: str,
    root: str | Path,
    tables: dict[str, list[Any]],
    make_table: Callable[[Any], pa.Table],
    manifest: Callable[[dict[str, int], float], dict[str, Any]],
    workers: int = 2,
) -> str:
    """Generate each table's shards with Ray Data (one block per shard), write them as Parquet and
    commit the dataset atomically; return its ref (:mod:`icprl.storage`). A complete dataset of the
    same hash is reused as is. On an object store the write tasks upload their shards themselves."""

    def write(tmp: Path | str) -> dict[str, int]:
        counts: dict[str, int] = {}
        # Ray Data reserves half of the CPUs for each operator by default; with 2 CPUs that left the
        # generator one task at a time while the cheap Parquet writer held the other CPU idle
        ray.data.DataContext.get_current().op_resource_reservation_enabled = False
        for table, specs in tables.items():

            def generate(batch: pa.Table, specs: list[Any] = specs) -> pa.Table:
                return pa.concat_tables([make_table(specs[i]) for i in batch.column("shard").to_pylist()])

            shards = ray.data.from_items([{"shard": i} for i in range(len(specs))], override_num_blocks=len(specs))
            rows = shards.map_batches(
                generate,
                batch_size=1,
                batch_format="pyarrow",
                num_cpus=1,
                compute=ray.data.TaskPoolStrategy(size=workers),
            )
            rows.write_parquet(storage.join(tmp, table))
            counts[table] = 0
            for f in storage.files(storage.join(tmp, table), ".parquet"):
                fs, path = storage.filesystem(f)
                counts[table] += pq.read_metadata(path, filesystem=fs).num_rows
        return counts

    return str(io.write_atomically(root, digest, write, manifest, remote_staging=True))


def build_study_table(store: str, table: str, plan: Any, make_table: Callable[[Any], pa.Table] | None = None) -> str:
    """A study's one-table dataset under ``<store>/datasets``: ``plan`` has ``digest``, ``shards``,
    ``manifest`` and (unless ``make_table`` is given) ``table``; one generation task per cluster CPU."""
    return build_tables(
        plan.digest,
        storage.join(store, "datasets"),
        {table: list(plan.shards)},
        make_table or plan.table,
        plan.manifest,
        cluster_cpus(),
    )


def build_dataset(plan: build.DatasetPlan, root: str | Path, workers: int = 2) -> str:
    """The DarkRoom context dataset of ``plan`` (tables ``iprl`` and ``dpt``)."""
    tables = {t: [s for s in plan.specs if s.table == t] for t in schema.TABLES}
    return build_tables(plan.digest, root, tables, lambda spec: build.run_spec(plan, spec), plan.manifest, workers)


# ----------------------------------------------------------------------------------------- experts
@ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)
class ExpertActor:
    """Trains SAC experts one task at a time. A killed actor is restarted and its task retried; the
    dead attempt's staging folder is never read (and is cleaned up by the next writer)."""

    def train(self, m_dict: dict[str, Any], task_id: int, task: list[float], root: str) -> tuple[int, str]:
        import numpy as np

        from icprl.behavior import sac_experts
        from icprl.config import MetaWorldConfig

        torch.set_num_threads(1)
        m = from_dict(MetaWorldConfig, m_dict)
        path = sac_experts.train_expert(m, task_id, np.asarray(task), root, lambda s: print(s, flush=True))
        return task_id, str(path)


def train_experts(m: Any, tasks: Any, root: str | Path, progress: Callable[[str], None]) -> dict[int, str]:
    """Every task's expert folder: cached ones as they are, the others trained by parallel actors
    (``sac.max_actors`` of them, default one per cluster CPU), each asking for 1 CPU and
    ``sac.gpus_per_expert`` GPUs."""
    from ray.util import ActorPool

    from icprl.behavior import sac_experts

    paths: dict[int, str] = {}
    todo = []
    for t, task in enumerate(tasks):
        final = io.final_dir(root, sac_experts.expert_digest(m, task))
        if io.is_complete(final):
            paths[t] = str(final)
        else:
            todo.append(t)
    progress(f"experts: {len(paths)} cached, {len(todo)} to train under {root}")
    if not todo:
        return paths
    n_actors = min(len(todo), m.sac.max_actors or cluster_cpus())
    opts = {"num_cpus": 1, "num_gpus": m.sac.gpus_per_expert} if m.sac.gpus_per_expert else {"num_cpus": 1}
    actors = [ExpertActor.options(**opts).remote() for _ in range(n_actors)]  # type: ignore[attr-defined]
    pool = ActorPool(actors)
    m_dict = to_dict(m)
    for t, path in pool.map_unordered(
        lambda a, t: a.train.remote(m_dict, t, [float(x) for x in tasks[t]], str(root)), todo
    ):
        paths[t] = path
        e = io.read_manifest(path)
        progress(
            f"experts: task {t} done ({len(paths)}/{len(tasks)}): {e['steps']} steps in {e['train_seconds']:.0f}s, "
            f"converged return {e['converged_return']:.1f}, success {e['converged_success']:.2f}"
        )
    for a in actors:
        ray.kill(a)
    return paths


# ------------------------------------------------------------------------------------------- train
def _train_loop(config: dict[str, Any]) -> None:
    """Ray Train worker: run :func:`icprl.train.train_policy`, report metrics and checkpoints."""
    import ray.train
    import ray.train.torch

    from icprl import train

    cfg = from_dict(ExperimentConfig, config["cfg"])
    torch.set_num_threads(cfg.train.torch_threads)
    logging.getLogger("ray.train").setLevel(logging.WARNING)  # our own progress lines say enough
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    device = ray.train.torch.get_device() if config["device"] == "cuda" else torch.device("cpu")
    tag = f"[{config['study']} {config['algo']} seed {config['seed']}]"

    def report(metrics: dict[str, float], ckpt: dict[str, Any] | None) -> None:
        if rank == 0 and "val_loss" in metrics:
            print(
                f"{tag} step {int(metrics['step'])} train {metrics['train_loss']:.4f} "
                f"val {metrics['val_loss']:.4f} ({metrics['seconds']:.0f}s)",
                flush=True,
            )
        if ckpt is None:
            ray.train.report(metrics)
            return
        with tempfile.TemporaryDirectory() as d:
            if rank == 0:
                train.save_checkpoint(ckpt, Path(d))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(d) if rank == 0 else None)

    wrap = ray.train.torch.prepare_model if world > 1 else None
    train.train_policy(
        cfg,
        config["algo"],
        config["seed"],
        storage.local(config["dataset"], last=io.MANIFEST),
        device,
        report,
        rank,
        wrap,
        config["study"],
    )


def fit_policy(
    cfg: ExperimentConfig,
    study: str,
    algo: str,
    seed: int,
    dataset: str | Path,
    device: str,
    workers: int,
    run_name: str,
    callbacks: list[Any] | None = None,
    worker_cpus: float = 1.0,
) -> str:
    """One TorchTrainer fit; returns the ref of its best (last reported) checkpoint folder.

    Inside a Tune trial, pass ``[TuneReportCallback()]`` so every report reaches Tune as a result."""
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    loop_config = {
        "cfg": to_dict(cfg),
        "study": study,
        "algo": algo,
        "seed": seed,
        "dataset": str(dataset),
        "device": device,
    }
    trainer = TorchTrainer(
        _train_loop,
        train_loop_config=loop_config,
        scaling_config=ScalingConfig(
            num_workers=workers, use_gpu=device == "cuda", resources_per_worker={"CPU": worker_cpus}
        ),
        run_config=RunConfig(
            name=run_name,
            storage_path=storage.join(storage.root(cfg.storage), "ray_results"),
            failure_config=FailureConfig(max_failures=1),
            callbacks=callbacks or [],
        ),
    )
    result = trainer.fit()
    if result.checkpoint is None:
        raise RuntimeError(f"training run {run_name} reported no checkpoint")
    path = result.checkpoint.path
    # an object store's checkpoint path comes without its scheme (``bucket/key``)
    return f"{storage.root(cfg.storage).split('://')[0]}://{path}" if storage.is_uri(cfg.storage) else path


def finished_checkpoint(store: str | Path, run_name: str) -> str | None:
    """The checkpoint a completed fit of ``run_name`` left in storage, or None.

    Training reports a checkpoint only once, at its end, so any readable one is a finished fit's.
    """
    from icprl import train

    base = storage.join(storage.root(store), "ray_results", run_name)
    for d in sorted((d for d in storage.subdirs(base) if d.startswith("checkpoint_")), reverse=True):
        try:
            storage.torch_load(storage.join(base, d, train.CHECKPOINT_FILE), map_location="cpu", weights_only=False)
        except Exception:  # noqa: BLE001 - a half-copied file of a killed run, or none
            continue
        return storage.join(base, d)
    return None


@ray.remote(num_cpus=1, scheduling_strategy="DEFAULT")
def call_remote(fn: Callable[..., Any], *args: Any) -> Any:
    """Evaluation work on one CPU (one torch thread): deployment, baselines. Launched from a Tune
    trial it must not join the trial's placement group (which books no CPU): hence ``DEFAULT``."""
    torch.set_num_threads(1)
    return fn(*args)


_eval_actor: str | None = None
"""Name of the evaluation actor of the trial running in this process (set by :func:`_trial`)."""
_evaluated_on: str | None = None
"""Where :func:`evaluate` last sent work: an evaluation actor's name, or ``task`` (for the record)."""


@ray.remote(num_cpus=0, max_restarts=1, scheduling_strategy="DEFAULT")
class Evaluator:
    """A sweep's evaluation actor: one per concurrent trial, alive for the whole Tune run, so the
    process that deploys a checkpoint (torch and the study modules imported) serves every trial
    instead of a new one-CPU task process per trial (about 5 s of start-up CPU each, measured on the
    smoke sweep on 2 cores). It books no CPU: a trial evaluates after its fit has released its
    Train worker's, and the next fit's may start meanwhile (two fits and an evaluation share 2
    cores for the evaluation's seconds; nothing waits on anything)."""

    def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        torch.set_num_threads(1)
        return fn(*args)


def evaluate(fn: Callable[..., Any], *args: Any) -> ray.ObjectRef:
    """``fn(*args)`` on this trial's evaluation actor, or on a one-CPU task outside a sweep (or
    when that actor is gone): evaluation and baselines."""
    global _evaluated_on
    if _eval_actor is not None:
        try:
            ref = ray.get_actor(_eval_actor).run.remote(fn, *args)
            _evaluated_on = _eval_actor
            return ref
        except ValueError:  # no such actor (not started by this sweep, or killed)
            pass
    _evaluated_on = "task"
    return call_remote.remote(fn, *args)


# -------------------------------------------------------------------------------------------- tune
TRIAL_RESULT = "trial.pkl"
"""A finished trial's checkpoint path and evaluation, under ``<storage>/trials/<run name>/``."""


TRIAL_MEMORY = 256 * 2**20
"""Bytes of Ray's ``memory`` resource one trial's driver books (it holds one evaluation record)."""


def trial_dir(store: str | Path, run_name: str) -> str:
    return storage.join(storage.root(store), "trials", run_name)


def read_trial(store: str | Path, run_name: str) -> dict[str, Any] | None:
    """A finished trial's record, or None (missing, or cut short by a kill before its rename)."""
    f = storage.join(trial_dir(store, run_name), TRIAL_RESULT)
    try:
        return pickle.loads(storage.read_bytes(f))
    except Exception:  # noqa: BLE001 - missing or unreadable: the trial runs again
        return None


def _write_trial(store: str | Path, run_name: str, record: dict[str, Any]) -> None:
    storage.write_bytes(storage.join(trial_dir(store, run_name), TRIAL_RESULT), pickle.dumps(record))


class TrialBatch(NamedTuple):
    """One study's (algorithm, seed) trials over its dataset, as the study hands them to the sweep."""

    cfg_dict: dict[str, Any]
    jobs: list[Job]
    dataset: str
    """The dataset's ref (:mod:`icprl.storage`): a path, or a URI every node reads its own copy of."""
    device: str
    study: str
    train: Any
    """The study's TrainConfig: ``num_workers`` Train workers of ``cpus_per_worker`` CPUs per fit."""
    launch_eval: Callable[[Job, str], ray.ObjectRef]
    run_name: Callable[[Job], str]
    progress: Callable[[str], None]
    resume: bool = False


Outcome = tuple[dict[Job, str], dict[Job, Any]]
"""Checkpoints and evaluations per job."""


class _TrialSpec(NamedTuple):
    """What a trial needs of its batch (picklable: no progress callbacks)."""

    cfg_dict: dict[str, Any]
    dataset: str
    device: str
    study: str
    workers: int
    worker_cpus: float
    launch_eval: Callable[[Job, str], ray.ObjectRef]
    resume: bool


def _trial(
    config: dict[str, Any],
    specs: list[_TrialSpec],
    crash_after_fit: tuple[str, ...] = (),
    fail_trial: tuple[str, ...] = (),
) -> None:
    """One Tune trial: fit one (algorithm, seed) of one study on a TorchTrainer, evaluate it on a
    one-CPU task, record both under ``<storage>/trials/<run name>`` and report the evaluation's
    scalars to Tune.

    A retried trial (Tune's ``FailureConfig``) or a ``--resume``d one takes the checkpoint its fit
    already left in storage instead of training again. ``crash_after_fit`` names runs whose first
    attempt kills its own process after the fit (the fault-tolerance test); ``fail_trial`` names
    runs every attempt of which raises before its fit (the failure-report test)."""
    from ray import tune
    from ray.tune.integration.ray_train import TuneReportCallback

    spec = specs[config["job"]["batch"]]
    cfg = from_dict(ExperimentConfig, spec.cfg_dict)
    job: Job = (config["job"]["algo"], int(config["job"]["seed"]))
    name, study = config["job"]["run_name"], spec.study
    if name in fail_trial:
        raise RuntimeError(f"ICPRL_FAIL_TRIAL: {study} {job[0]} seed {job[1]} fails on purpose")
    marker = storage.join(trial_dir(cfg.storage, name), "fit_done")
    retried = storage.exists(marker)
    ckpt = finished_checkpoint(cfg.storage, name) if (spec.resume or retried) else None
    if ckpt is not None:
        print(f"[{study} {job[0]} seed {job[1]}] reusing the finished fit {ckpt}", flush=True)
    else:
        fitted = fit_policy(
            cfg,
            study,
            job[0],
            job[1],
            spec.dataset,
            spec.device,
            spec.workers,
            name,
            [TuneReportCallback()],
            spec.worker_cpus,
        )
        ckpt = fitted
        storage.write_bytes(marker, ckpt.encode())
        if name in crash_after_fit and not retried:
            print(f"[{study} {job[0]} seed {job[1]}] crash_after_fit: killing the trial process", flush=True)
            os._exit(1)
    global _eval_actor
    _eval_actor = config["job"].get("evaluator")
    try:
        ev = ray.get(spec.launch_eval(job, ckpt))
    finally:
        _eval_actor = None
    _write_trial(cfg.storage, name, {"job": job, "checkpoint": ckpt, "eval": ev, "evaluated_on": _evaluated_on})
    tune.report({"evaluated": 1, **_scalars(ev)})


def _scalars(ev: Any) -> dict[str, float]:
    """The plain numbers of an evaluation record, for Tune's result table."""
    out: dict[str, float] = {}
    items = ev.items() if isinstance(ev, dict) else []
    for k, v in items:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = float(v)
        elif isinstance(v, dict):
            out.update({f"{k}.{kk}": float(vv) for kk, vv in v.items() if isinstance(vv, (int, float))})
    return out


class TrialsFailed(RuntimeError):
    """Trials of a sweep that did not finish; the message is one line: which trial, why, and where
    its full traceback is."""


class Display(Protocol):
    """What the sweep tells about its trials (:class:`icprl.console.Console` in the job)."""

    def trials_planned(self, total: int, estimate: float) -> None: ...
    def trial_started(self, name: str, max_steps: int, stages: tuple[str, ...]) -> None: ...
    def trial_result(self, name: str, step: int, val_loss: float | None, stage: str = "") -> None: ...
    def trial_finished(self, name: str, text: str = "") -> None: ...
    def trial_failed(self, name: str, text: str) -> None: ...
    def line(self, text: str) -> None: ...


class PlainDisplay:
    """A :class:`Display` of plain lines through each batch's own progress printer (a study run
    alone, outside ``jobs/full_sweep.py``)."""

    def __init__(self, say: Callable[[str], None] = print):
        self.say = say

    def trials_planned(self, total: int, estimate: float) -> None:
        self.say(f"trials: {total} to run")

    def trial_started(self, name: str, max_steps: int, stages: tuple[str, ...]) -> None:
        self.say(f"trial started: {name}")

    def trial_result(self, name: str, step: int, val_loss: float | None, stage: str = "") -> None:
        pass

    def trial_finished(self, name: str, text: str = "") -> None:
        self.say(f"trial finished: {name}" + (f" ({text})" if text else ""))

    def trial_failed(self, name: str, text: str) -> None:
        self.say(f"trial FAILED: {name} ({text})")

    def line(self, text: str) -> None:
        self.say(text)


def study_label(study: str, variant: str) -> str:
    """How the console names a study run: ``darkroom_iprl``, a grid's variant in brackets."""
    return study if variant in ("", "default") else f"{study}[{variant}]"


def trial_label(study: str, variant: str, job: Job) -> str:
    """How the console names a trial: ``darkroom_iprl icpo seed 0``."""
    return f"{study_label(study, variant)} {job[0]} seed {job[1]}"


def first_error_line(error: BaseException | str | None) -> str:
    """``ValueError: message`` of a trial's error (the cause of a Ray task error, not its wrapper)."""
    if error is None:
        return "no error was recorded"
    cause = getattr(error, "cause", None) or error
    if isinstance(cause, BaseException):
        text = f"{type(cause).__name__}: {cause}"
    else:
        text = str(cause)
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    # a remote traceback's text ends with the exception line
    tail = [ln for ln in lines if not ln.startswith(("File ", "Traceback", "^", "~"))]
    return (tail[-1] if tail else (lines[-1] if lines else text))[:300]


class _Progress(TuneCallback):
    """Tune callback (runs in the driver): each trial's start, progress (every validation report),
    end, failure and retry, to the sweep's display."""

    def __init__(self, display: Display, names: dict[str, str], steps: dict[str, tuple[int, tuple[str, ...]]]):
        self.display, self.names, self.steps = display, names, steps
        self.best: dict[str, float] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Tune pickles its callbacks into the run's state (for Tuner.restore); the display (a live
        # console with a terminal and threads) stays in this process
        return {**self.__dict__, "display": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.display = self.display or PlainDisplay()

    def _name(self, trial: Any) -> str:
        return self.names[trial.config["job"]["run_name"]]

    def on_trial_start(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        max_steps, stages = self.steps[trial.config["job"]["run_name"]]
        self.display.trial_started(self._name(trial), max_steps, stages)

    def on_trial_result(self, iteration: int, trials: list[Any], trial: Any, result: dict, **info: Any) -> None:
        if "val_loss" in result and "step" in result:
            stage = result.get("stage", "")
            self.display.trial_result(self._name(trial), int(result["step"]), float(result["val_loss"]), str(stage))
        if "best_val_loss" in result:  # the fit's summary (ICRG: its policy stage's)
            self.best[self._name(trial)] = float(result["best_val_loss"])

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        best = self.best.get(self._name(trial))
        self.display.trial_finished(self._name(trial), f"best val loss {best:.4f}" if best is not None else "")

    def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        where = getattr(trial, "error_file", None) or trial.path
        self.display.trial_failed(self._name(trial), f"{first_error_line(_trial_error(trial))}; traceback: {where}")

    def on_trial_recover(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self.display.line(f"trial {self._name(trial)}: retrying after a failure")


def _trial_error(trial: Any) -> Any:
    try:
        return trial.get_pickled_error() or trial.get_error()
    except Exception:  # noqa: BLE001 - an unreadable error file: say so rather than fail the sweep
        return "the error could not be read back"


class TrialView(NamedTuple):
    """How a sweep shows its trials: the display that hears of every trial's start, progress, end
    and failure; the batches' grid variants (``labels``); the names of the models each (batch index,
    algorithm) trains in turn (``stages``: ICRG's three); the planned seconds of the trials (the ETA)."""

    display: Display
    labels: list[str]
    stages: dict[tuple[int, str], tuple[str, ...]]
    estimate: float = 0.0


def run_trials(batches: list[TrialBatch], view: TrialView | None = None) -> list[Outcome]:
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
    fit; ``ICPRL_FAIL_TRIAL=<study>/<algo>/<seed>`` makes every attempt of it raise before its fit."""
    from ray import tune

    if not batches:
        return []
    for b in batches:
        if b.train.num_workers < 1:
            raise ValueError(
                f"{b.study}: train.num_workers = {b.train.num_workers}; a sweep's fits need at least one Ray "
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
    for i, b in enumerate(batches):
        store = storage.root(b.cfg_dict["storage"])
        checkpoints: dict[Job, str] = {}
        evals: dict[Job, Any] = {}
        reused = []
        for job in b.jobs:
            name = b.run_name(job)
            rec = read_trial(store, name) if b.resume else None
            if rec is not None:
                checkpoints[job], evals[job] = rec["checkpoint"], rec["eval"]
                reused.append(f"{job[0]} seed {job[1]}")
                continue
            if not b.resume:
                storage.delete(trial_dir(store, name))
            grid.append({"batch": i, "algo": job[0], "seed": job[1], "run_name": name})
            names[name] = trial_label(b.study, labels[i], job)
            steps[name] = (b.train.max_steps, view.stages.get((i, job[0]), ()))
            key = f"{b.study}/{job[0]}/{job[1]}"
            if crash == key:
                crash_after_fit.append(name)
            if fail == key:
                fail_trial.append(name)
        if reused:
            display.line(
                f"{study_label(b.study, labels[i])}: {len(reused)} trial(s) finished before, not run again: "
                + ", ".join(reused)
            )
        outcomes.append((checkpoints, evals))
    if grid:
        concurrent = max(1, int(slots // fit_cost))
        actor_names = [f"icprl-evaluator-{os.getpid()}-{time.time_ns()}-{i}" for i in range(concurrent)]
        evaluators = [Evaluator.options(name=n).remote() for n in actor_names]
        for k, g in enumerate(grid):  # trials launched one after another get different evaluators
            g["evaluator"] = actor_names[k % concurrent]
        specs = [
            _TrialSpec(b.cfg_dict, str(b.dataset), b.device, b.study, b.train.num_workers, b.train.cpus_per_worker,
                       b.launch_eval, b.resume)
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
        studies = "-".join(dict.fromkeys(b.study for b in batches))
        tuner = tune.Tuner(
            trainable,
            param_space={"job": tune.grid_search(grid)},
            tune_config=tune.TuneConfig(max_concurrent_trials=concurrent, reuse_actors=True),
            run_config=tune.RunConfig(
                name=f"{studies}-{time.strftime('%Y%m%d-%H%M%S')}",
                storage_path=storage.join(store, "tune"),
                failure_config=tune.FailureConfig(max_failures=2),
                callbacks=[_Progress(display, names, steps)],
                verbose=0,
            ),
        )
        display.trials_planned(len(grid), view.estimate)
        try:
            results = tuner.fit()
        finally:
            for e in evaluators:
                ray.kill(e)
        missing = []
        for g in grid:
            b = batches[g["batch"]]
            job = (g["algo"], g["seed"])
            rec = read_trial(b.cfg_dict["storage"], g["run_name"])
            if rec is None:
                missing.append(g["run_name"])
                continue
            outcomes[g["batch"]][0][job], outcomes[g["batch"]][1][job] = rec["checkpoint"], rec["eval"]
        if missing:
            raise TrialsFailed(_failure(results, missing, names, store))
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


StudySteps = Generator[TrialBatch, Outcome, Any]
"""A study's ``steps``: data first, then it yields its :class:`TrialBatch`, receives the outcome,
logs to MLflow and returns its result."""


def drive(steps: StudySteps) -> Any:
    """Run one study's steps with its trials in a Tune run of their own."""
    return drive_all([steps])[0]


def drive_all(
    studies: list[StudySteps], view: TrialView | None = None, on_stage: Callable[[int, str], None] | None = None
) -> list[Any]:
    """Run several studies as one sweep: each builds its data in turn, then the trials of **all** of
    them run in one Tune run (shown through ``view``: :func:`run_trials`), then each logs its results
    (from this process only) in turn. ``on_stage(i, stage)`` hears when study ``i`` enters ``data``,
    ``trials``, ``logging``, ``done``."""
    stage = on_stage or (lambda i, s: None)
    batches = []
    for i, s in enumerate(studies):
        stage(i, "data")
        batches.append(next(s))
    for i in range(len(studies)):
        stage(i, "trials")
    outcomes = run_trials(batches, view)
    results = []
    for i, (s, outcome) in enumerate(zip(studies, outcomes, strict=True)):
        stage(i, "logging")
        try:
            s.send(outcome)
        except StopIteration as done:
            results.append(done.value)
            stage(i, "done")
        else:
            raise RuntimeError("a study's steps yielded more than one TrialBatch")
    return results
