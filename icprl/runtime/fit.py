"""Pretraining on Ray Train: one TorchTrainer fit per trial, running the study's ``fit`` hook."""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ray.train
import ray.train.torch
import ray.util
import torch
from ray.train import FailureConfig, RunConfig, ScalingConfig
from ray.train.torch import TorchTrainer

from icprl.config import ExperimentConfig, from_dict, to_dict
from icprl.pretrain import checkpoint
from icprl.store import io, storage
from icprl.studies.base import Study

PLACEMENT_GROUP = "placement_group"
"""The key of every report that names the fit's placement group (hex id)."""


def _train_loop(config: dict[str, Any]) -> None:
    """Ray Train worker: the study's ``fit`` (:mod:`icprl.pretrain`), its reports and checkpoint to Ray."""
    cfg = from_dict(ExperimentConfig, config["cfg"])
    torch.set_num_threads(cfg.train.torch_threads)
    logging.getLogger("ray.train").setLevel(logging.WARNING)  # our own progress lines say enough
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    device = ray.train.torch.get_device() if config["device"] == "cuda" else torch.device("cpu")
    study: Study = config["study"]
    tag = f"[{study.name} {config['algo']} seed {config['seed']}]"

    group = ray.util.get_current_placement_group()
    # which placement group holds this fit's workers: a Tune trial stopped early (ASHA) dies without the
    # Train controller removing it, and on a local Ray (no dashboard, so no State API for Train's own
    # cleaner) the search's callback removes it by this id (``icprl.runtime.search``)
    extra = {PLACEMENT_GROUP: group.id.hex()} if group is not None else {}

    def report(metrics: dict[str, float], ckpt: dict[str, Any] | None) -> None:
        metrics = {**metrics, **extra}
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
                kept = {"provenance": config.get("provenance", {}), "dataset": config["dataset"]}
                checkpoint.save({**ckpt, **kept}, Path(d))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(d) if rank == 0 else None)

    wrap = ray.train.torch.prepare_model if world > 1 else None
    dataset = storage.local(config["dataset"], last=io.MANIFEST)
    study.fit(cfg, config["algo"], config["seed"], dataset, device, report, rank, wrap)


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
    """One TorchTrainer fit; returns the ref of its best (last reported) checkpoint folder and the
    metrics of its last report (the fit's summary: steps, timing figures, best validation loss).

    Inside a Tune trial, pass ``[TuneReportCallback()]`` so every report reaches Tune as a result."""
    loop_config = {
        "cfg": to_dict(cfg),
        "study": study,
        "algo": algo,
        "seed": seed,
        "dataset": str(dataset),
        "device": device,
        "provenance": dict(provenance or {}),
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
            failure_config=FailureConfig(max_failures=max_failures),
            callbacks=callbacks or [],
        ),
    )
    result = trainer.fit()
    if result.checkpoint is None:
        raise RuntimeError(f"training run {run_name} reported no checkpoint")
    path = result.checkpoint.path
    # an object store's checkpoint path comes without its scheme (``bucket/key``)
    ref = f"{storage.root(cfg.storage).split('://')[0]}://{path}" if storage.is_uri(cfg.storage) else path
    return ref, dict(result.metrics or {})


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
