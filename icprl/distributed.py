"""Ray at the edges: dataset generation through Ray Data, pretraining on Ray Train, evaluation tasks.

Every function here wraps a plain-Python stage (``icprl.data.build``, ``icprl.train``,
``icprl.deploy``) and adds only scheduling, resources and storage.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import ray
import torch

from icprl.config import ExperimentConfig, from_dict, to_dict
from icprl.data import build, io, schema


def resolve_device(preference: str) -> str:
    """Pick the device once, from config: ``auto`` takes CUDA when this machine has it."""
    if preference == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if preference == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device is 'cuda' but torch sees no CUDA device")
    if preference not in ("cpu", "cuda"):
        raise ValueError(f"train.device must be auto, cpu or cuda, got {preference!r}")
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
        ray.init(num_cpus=num_cpus, runtime_env=env, include_dashboard=False, log_to_driver=True)


# --------------------------------------------------------------------------------------------- data
def build_dataset(plan: build.DatasetPlan, root: str | Path, workers: int = 2) -> Path:
    """Generate the planned dataset with Ray Data (one block per shard) and commit it atomically.

    A complete dataset of the same hash is reused as is.
    """
    final = io.final_dir(root, plan.digest)
    if io.is_complete(final):
        return final
    t0 = time.perf_counter()
    tmp = io.new_tmp_dir(root, plan.digest)
    counts: dict[str, int] = {}
    for table in schema.TABLES:
        specs = [s for s in plan.specs if s.table == table]

        def generate(batch: pa.Table, specs=specs) -> pa.Table:
            return pa.concat_tables([build.run_spec(plan, specs[i]) for i in batch.column("shard").to_pylist()])

        shards = ray.data.from_items([{"shard": i} for i in range(len(specs))], override_num_blocks=len(specs))
        rows = shards.map_batches(
            generate, batch_size=1, batch_format="pyarrow", num_cpus=1, compute=ray.data.TaskPoolStrategy(size=workers)
        )
        rows.write_parquet(str(tmp / table))
        counts[table] = sum(pq.ParquetFile(f).metadata.num_rows for f in (tmp / table).glob("*.parquet"))
    return io.commit(tmp, final, plan.manifest(counts, time.perf_counter() - t0))


# ------------------------------------------------------------------------------------------- train
def _train_loop(config: dict[str, Any]) -> None:
    """Ray Train worker: run :func:`icprl.train.train_policy`, report metrics and checkpoints."""
    import ray.train
    import ray.train.torch

    from icprl import train

    cfg = from_dict(ExperimentConfig, config["cfg"])
    torch.set_num_threads(cfg.train.torch_threads)
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    device = ray.train.torch.get_device() if config["device"] == "cuda" else torch.device("cpu")
    tag = f"[{config['algo']} seed {config['seed']}]"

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
    train.train_policy(cfg, config["algo"], config["seed"], Path(config["dataset"]), device, report, rank, wrap)


def fit_policy(cfg: ExperimentConfig, algo: str, seed: int, dataset: Path, device: str, run_name: str) -> Path:
    """One TorchTrainer fit; returns the directory of its best (last reported) checkpoint."""
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    trainer = TorchTrainer(
        _train_loop,
        train_loop_config={"cfg": to_dict(cfg), "algo": algo, "seed": seed, "dataset": str(dataset), "device": device},
        scaling_config=ScalingConfig(
            num_workers=cfg.train.num_workers, use_gpu=device == "cuda", resources_per_worker={"CPU": 1}
        ),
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


@ray.remote(num_cpus=0)
def fit_policy_task(cfg_dict: dict[str, Any], algo: str, seed: int, dataset: str, device: str, run_name: str) -> str:
    """A zero-CPU driver task around one fit, so several fits can run side by side."""
    return str(fit_policy(from_dict(ExperimentConfig, cfg_dict), algo, seed, Path(dataset), device, run_name))


# -------------------------------------------------------------------------------------------- eval
@ray.remote(num_cpus=1)
def evaluate_task(checkpoint: str, dataset: str, cfg_dict: dict[str, Any], seed: int) -> dict[str, Any]:
    """Evaluation actor work: deploy one checkpoint on every held-out context (batched over tasks)."""
    from icprl import study

    torch.set_num_threads(1)
    cfg = from_dict(ExperimentConfig, cfg_dict)
    return study.evaluate_checkpoint(Path(checkpoint), Path(dataset), cfg, seed)
