"""Ray at the edges: dataset generation through Ray Data, pretraining on Ray Train, evaluation tasks.

Every function here wraps a plain-Python stage (``icprl.data.build``, ``icprl.train``,
``icprl.deploy``, ``icprl.bandit_study``) and adds only scheduling, resources and storage.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import ray
import torch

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
    env = {"env_vars": {"PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}}
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, runtime_env=env, log_to_driver=True)
    else:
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
) -> Path:
    """Generate each table's shards with Ray Data (one block per shard), write them as Parquet and
    commit the dataset atomically. A complete dataset of the same hash is reused as is."""

    def write(tmp: Path) -> dict[str, int]:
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
            rows.write_parquet(str(tmp / table))
            counts[table] = sum(pq.ParquetFile(f).metadata.num_rows for f in (tmp / table).glob("*.parquet"))
        return counts

    return io.write_atomically(root, digest, write, manifest)


def build_dataset(plan: build.DatasetPlan, root: str | Path, workers: int = 2) -> Path:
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


def train_experts(m: Any, tasks: Any, root: Path, progress: Callable[[str], None]) -> dict[int, str]:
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
        progress(f"experts: task {t} done ({len(paths)}/{len(tasks)}): {path}")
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
        cfg, config["algo"], config["seed"], Path(config["dataset"]), device, report, rank, wrap, config["study"]
    )


def fit_policy(
    cfg: ExperimentConfig, study: str, algo: str, seed: int, dataset: Path, device: str, workers: int, run_name: str
) -> Path:
    """One TorchTrainer fit; returns the directory of its best (last reported) checkpoint."""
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
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=device == "cuda", resources_per_worker={"CPU": 1}),
        run_config=RunConfig(
            name=run_name,
            storage_path=str(Path(cfg.storage, "ray_results").resolve()),
            failure_config=FailureConfig(max_failures=1),
        ),
    )
    result = trainer.fit()
    if result.checkpoint is None:
        raise RuntimeError(f"training run {run_name} reported no checkpoint")
    return Path(result.checkpoint.path)


def finished_checkpoint(storage: str | Path, run_name: str) -> str | None:
    """The checkpoint a completed fit of ``run_name`` left in storage, or None.

    Training reports a checkpoint only once, at its end, so any readable one is a finished fit's.
    """
    from icprl import train

    for ck in sorted(
        Path(storage, "ray_results", run_name).glob(f"checkpoint_*/{train.CHECKPOINT_FILE}"), reverse=True
    ):
        try:
            torch.load(ck, map_location="cpu", weights_only=False)
        except Exception:  # noqa: BLE001 - a half-copied file of a killed run
            continue
        return str(ck.parent)
    return None


@ray.remote(num_cpus=0)
def fit_policy_task(cfg_dict: dict[str, Any], *args: Any) -> str:
    """A zero-CPU driver task around one fit, so several fits can run side by side."""
    return str(fit_policy(from_dict(ExperimentConfig, cfg_dict), *args))


@ray.remote(num_cpus=1)
def call_remote(fn: Callable[..., Any], *args: Any) -> Any:
    """Evaluation work on one CPU (one torch thread): deployment, baselines."""
    torch.set_num_threads(1)
    return fn(*args)


def fit_and_evaluate(
    cfg_dict: dict[str, Any],
    jobs: list[Job],
    dataset: Path,
    device: str,
    study: str,
    workers: int,
    launch_eval: Callable[[Job, str], ray.ObjectRef],
    run_name: Callable[[Job], str],
    progress: Callable[[str], None],
    stamp: Callable[[], str],
    reuse: Callable[[Job], str | None] | None = None,
) -> tuple[dict[Job, str], dict[Job, Any]]:
    """Run one fit per job (a zero-CPU task around a TorchTrainer) and, as each ends, its evaluation
    (``launch_eval(job, checkpoint)``, one CPU), never asking for more CPUs than the cluster has, so
    Train workers and evaluation never wait on each other (no deadlock on 2 cores).

    ``reuse(job)`` may name a finished checkpoint (``--resume``): that job is not trained again."""
    slots = cluster_cpus()
    fit_cost = max(1, workers)
    if fit_cost > slots:
        raise ValueError(f"{workers} Train workers per fit exceed the cluster's {slots} CPUs")
    pending, evals_todo = list(jobs), list[Job]()
    running: dict[ray.ObjectRef, tuple[str, Job, int]] = {}
    checkpoints: dict[Job, str] = {}
    evals: dict[Job, Any] = {}
    for job in list(pending):
        found = reuse(job) if reuse else None
        if found:
            pending.remove(job)
            checkpoints[job] = found
            evals_todo.append(job)
            progress(f"{stamp()} train: reused {study} {job[0]} seed {job[1]} from {found}")
    used = 0
    while pending or evals_todo or running:
        while evals_todo and used + 1 <= slots:
            job = evals_todo.pop(0)
            running[launch_eval(job, checkpoints[job])], used = ("eval", job, 1), used + 1
        while pending and used + fit_cost <= slots:
            job = pending.pop(0)
            ref = fit_policy_task.remote(cfg_dict, study, job[0], job[1], str(dataset), device, workers, run_name(job))
            running[ref], used = ("fit", job, fit_cost), used + fit_cost
            progress(f"{stamp()} train: started {study} {job[0]} seed {job[1]}")
        done, _ = ray.wait(list(running), num_returns=1)
        kind, job, cost = running.pop(done[0])
        used -= cost
        if kind == "fit":
            checkpoints[job] = ray.get(done[0])
            evals_todo.append(job)
            progress(f"{stamp()} train: finished {study} {job[0]} seed {job[1]} ({len(checkpoints)}/{len(jobs)})")
        else:
            evals[job] = ray.get(done[0])
            progress(f"{stamp()} eval: {study} {job[0]} seed {job[1]} done ({len(evals)}/{len(jobs)})")
    return checkpoints, evals
