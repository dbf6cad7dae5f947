"""The Ray cluster: connect or start one, its CPUs, and the training device chosen once from config."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import ray
import torch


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
    env = {"PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1", "RAY_TRAIN_ENABLE_PRINT_PATCH": "0"}
    # RAY_TRAIN_HEALTH_CHECK_INTERVAL_S: a Train controller polls its workers every 2 s by default and
    # a finishing fit waits several polls (report seen, workers done, group shut down): 7 s of each
    # fit's end at 2 s, 1 s at 0.25 s (docs/architecture.md "What a fit costs to start and end")
    env["RAY_TRAIN_HEALTH_CHECK_INTERVAL_S"] = os.environ.get("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.25")
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=True)
        return
    # One machine has no node that can be drained: Train's preemption watcher (an actor process
    # per fit, polling for node drains) only costs start-up CPU here. Clusters keep it.
    env["RAY_TRAIN_ENABLE_PREEMPTION_WATCHER"] = "0"
    # Idle workers: Ray keeps as many as there are free CPUs, so while the SAC experts' actors hold
    # both CPUs of a laptop it killed the Ray Data workers of the DarkRoom data, and the Meta-World
    # data started two new ones (a process start and its imports: about 6 s of CPU each). Up to
    # one idle worker per CPU stays, to be reused (docs/architecture.md).
    idle = {"num_workers_soft_limit": int(num_cpus or os.cpu_count() or 1)}
    # A local Ray's processes are this one's children and inherit its environment, so the variables
    # are set for its start only, not as a runtime_env: with one, every worker process starts through
    # Ray's runtime-env setup, 1.6 s of CPU and 2.0 s per worker where 0.8 s and 0.9 s without
    # (docs/architecture.md). A sweep starts about 20 of them.
    with _environment(env):
        # "local": a new Ray of our own, even where `ray start` left a cluster running on this machine
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=True, _system_config=idle)


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``values`` in this process's environment for the block, the previous values (or none) after it."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def cluster_cpus() -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))
