"""Pretraining on Ray Train: one TorchTrainer fit per trial, running the study's ``fit`` hook of each of
the trial's jobs in turn (one job, or a pack of them: ``ExperimentConfig.pack_fits``)."""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import ray.train
import ray.train.torch
import ray.util
import torch
from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
from ray.train.torch import TorchTrainer

from icprl.config import ExperimentConfig, from_dict, to_dict
from icprl.pretrain import checkpoint
from icprl.runtime.progress import PACK_JOB
from icprl.store import io, storage
from icprl.studies.base import Study

PLACEMENT_GROUP = "placement_group"
"""The key of every report that names the fit's placement group (hex id)."""


class FitJob(NamedTuple):
    """One (study, algorithm, seed) to train in a TorchTrainer fit, on its dataset, with its config."""

    cfg: ExperimentConfig
    study: Study
    algo: str
    seed: int
    dataset: str
    provenance: Mapping[str, str] = {}
    run_name: str | None = None
    """Where a packed fit moves this job's checkpoint: ``ray_results/<run_name>/``, as a lone fit of the
    job would have left it (so ``--resume``, the store's ``ls`` and ``gc`` see no difference)."""
    marker: str | None = None
    """A file the Train worker writes, in a packed fit, with the job's checkpoint ref once the checkpoint
    is in its own folder, while the pack's later jobs still train (:mod:`icprl.runtime.pack`)."""


def _train_loop(config: dict[str, Any]) -> None:
    """Ray Train worker: each job's ``fit`` in turn (the study's, :mod:`icprl.pretrain`), its reports and
    checkpoint to Ray. A packed fit's jobs tag every report with their index in the pack (:data:`PACK_JOB`)."""
    logging.getLogger("ray.train").setLevel(logging.WARNING)  # our own progress lines say enough
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    device = ray.train.torch.get_device() if config["device"] == "cuda" else torch.device("cpu")
    group = ray.util.get_current_placement_group()
    # which placement group holds this fit's workers: a Tune trial stopped early (ASHA) dies without the
    # Train controller removing it, and on a local Ray (no dashboard, so no State API for Train's own
    # cleaner) the search's callback removes it by this id (``icprl.runtime.search``)
    extra = {PLACEMENT_GROUP: group.id.hex()} if group is not None else {}
    for job in config["jobs"]:
        cfg = from_dict(ExperimentConfig, job["cfg"])
        torch.set_num_threads(cfg.train.torch_threads)
        study: Study = job["study"]
        tag = f"[{study.name} {job['algo']} seed {job['seed']}]"
        tags = extra if job["index"] is None else {**extra, PACK_JOB: job["index"]}

        reported: list[Any] = []  # rank 0: the checkpoint this job reported, as Train persisted it

        def report(metrics: dict[str, float], ckpt: dict[str, Any] | None, tag=tag, tags=tags, job=job,
                   reported=reported) -> None:  # fmt: skip
            metrics = {**metrics, **tags}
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
                    kept = {"provenance": job["provenance"], "dataset": job["dataset"]}
                    checkpoint.save({**ckpt, **kept}, Path(d))
                ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(d) if rank == 0 else None)
            if rank == 0:
                reported.append(ray.train.get_checkpoint())  # a synchronous report: persisted by now

        wrap = ray.train.torch.prepare_model if world > 1 else None
        dataset = storage.local(job["dataset"], last=io.MANIFEST)
        study.fit(cfg, job["algo"], job["seed"], dataset, device, report, rank, wrap)
        if rank == 0 and job["own"] is not None and reported:
            # a packed job's checkpoint goes to its own folder now, and says so, so that its deployment
            # starts beside the pack's next fits (Train keeps only the path, which nothing reads again)
            ref = _ref(config["store"], reported[-1].path)
            ref = storage.move_tree(ref, storage.join(job["own"], storage.name(ref)))
            if job["marker"] is not None:
                storage.write_bytes(job["marker"], ref.encode())


def _ref(store: str, path: str) -> str:
    # an object store's checkpoint path comes without its scheme (``bucket/key``)
    return f"{storage.root(store).split('://')[0]}://{path}" if storage.is_uri(store) else path


def fit_jobs(
    jobs: Sequence[FitJob],
    device: str,
    workers: int,
    run_name: str,
    callbacks: list[Any] | None = None,
    worker_cpus: float = 1.0,
    max_failures: int = 1,
    indices: Sequence[int] | None = None,
) -> list[tuple[str, dict[str, Any]]]:
    """One TorchTrainer fit that trains ``jobs`` one after another on the same worker group (so Train's
    start-up and end are paid once); returns each job's checkpoint ref and the metrics of its last
    report (its summary: steps, timing figures, best validation loss). Checkpoints and Ray results go
    under the first job's storage; a packed job's checkpoint moves to its own ``run_name`` as the job
    ends, and its ``marker`` (if any) is written then.

    Inside a Tune trial, pass ``[TuneReportCallback()]`` so every report reaches Tune as a result.
    ``indices`` (a pack's fit: each job's index in its pack) tag every report of a job (:data:`PACK_JOB`);
    without them a fit trains one job."""
    if not jobs:
        raise ValueError("a fit needs at least one job")
    if indices is None and len(jobs) > 1:
        raise ValueError("a fit of several jobs needs their indices, which tag their reports")
    if indices is not None and (len(indices) != len(jobs) or len(set(indices)) != len(jobs)):
        raise ValueError(f"indices {list(indices)} must name the {len(jobs)} jobs once each")
    store = jobs[0].cfg.storage
    results = storage.join(storage.root(store), "ray_results")
    packed = indices is not None
    loop_config = {
        "device": device,
        "store": str(store),
        "jobs": [
            {"cfg": to_dict(j.cfg), "study": j.study, "algo": j.algo, "seed": j.seed, "dataset": str(j.dataset),
             "provenance": dict(j.provenance), "index": int(indices[i]) if packed else None,
             "own": storage.join(results, j.run_name) if packed and j.run_name is not None else None,
             "marker": j.marker if packed else None}
            for i, j in enumerate(jobs)
        ],
    }  # fmt: skip
    trainer = TorchTrainer(
        _train_loop,
        train_loop_config=loop_config,
        scaling_config=ScalingConfig(
            num_workers=workers, use_gpu=device == "cuda", resources_per_worker={"CPU": worker_cpus}
        ),
        run_config=RunConfig(
            name=run_name,
            storage_path=results,
            failure_config=FailureConfig(max_failures=max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=None),  # every job's checkpoint stays
            callbacks=callbacks or [],
        ),
    )
    result = trainer.fit()
    if indices is None:
        if result.checkpoint is None:
            raise RuntimeError(f"training run {run_name} reported no checkpoint")
        return [(_ref(store, result.checkpoint.path), dict(result.metrics or {}))]
    found: dict[int, tuple[str, dict[str, Any]]] = {}
    for ck, metrics in result.best_checkpoints or []:  # in report order: a retried job's last one wins
        if ck is not None and PACK_JOB in (metrics or {}):
            found[int(metrics[PACK_JOB])] = (_ref(store, ck.path), dict(metrics))
    missing = [f"{j.study.name} {j.algo} seed {j.seed}" for i, j in zip(indices, jobs, strict=True) if i not in found]
    if missing:
        raise RuntimeError(f"training run {run_name} reported no checkpoint for {', '.join(missing)}")
    out = []
    for i, j in zip(indices, jobs, strict=True):
        ref, metrics = found[int(i)]
        if j.run_name is not None:  # the worker moved it as the job ended; if not, it moves now
            dest = storage.join(results, j.run_name, storage.name(ref))
            ref = dest if storage.exists(dest) else storage.move_tree(ref, dest)
        out.append((ref, metrics))
    if all(j.run_name is not None for j in jobs):  # the pack's own folder: Ray's state of a finished run
        storage.delete(storage.join(results, run_name))
    return out


def fit_run(
    cfg: ExperimentConfig,
    study: Study,
    algo: str,
    seed: int,
    dataset: str | Path,
    device: str,
    workers: int,
    run_name: str,
    callbacks: list[Any] | None = None,
    worker_cpus: float = 1.0,
    provenance: Mapping[str, str] | None = None,
    max_failures: int = 1,
) -> tuple[str, dict[str, Any]]:
    """One TorchTrainer fit of one job (:func:`fit_jobs`); returns the ref of its checkpoint folder and
    the metrics of its last report."""
    job = FitJob(cfg, study, algo, seed, str(dataset), dict(provenance or {}))
    return fit_jobs([job], device, workers, run_name, callbacks, worker_cpus, max_failures)[0]


def fit_policy(*args: Any, **kwargs: Any) -> str:
    """:func:`fit_run`'s checkpoint ref alone."""
    return fit_run(*args, **kwargs)[0]


def finished_checkpoint(store: str | Path, run_name: str) -> str | None:
    """The checkpoint a completed fit of ``run_name`` left in storage, or None.

    Training reports a checkpoint only once, at its end, so any readable one is a finished fit's.
    """
    base = storage.join(storage.root(store), "ray_results", run_name)
    for d in sorted((d for d in storage.subdirs(base) if d.startswith("checkpoint_")), reverse=True):
        try:
            storage.torch_load(
                storage.join(base, d, checkpoint.CHECKPOINT_FILE), map_location="cpu", weights_only=False
            )
        except Exception:  # noqa: BLE001 - a half-copied file of a killed run, or none
            continue
        return storage.join(base, d)
    return None
