"""The benchmarks of :mod:`icprl.app.bench` that run whole programs: SB3 SAC in one and two Ray actors,
the wall times of finished studies read from an MLflow store, and ``--profile-sweep`` (a sweep run as a
user runs it, its profile.md returned).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import metaworld  # noqa: F401  (registers Meta-World/*)
import numpy as np
import ray
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger

from icprl.runtime import cluster


# ------------------------------------------------------------------------------------------- SAC
def _sac_steps(steps: int, seed: int) -> float:
    torch.set_num_threads(1)
    env = gym.make("Meta-World/MT1", env_name="reach-v3", seed=seed, max_episode_steps=150)
    model = SAC("MlpPolicy", env, seed=seed, learning_starts=100, device="cpu", verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # not an empty /tmp/SB3-<time> folder per learn()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def bench_sac(steps: int) -> dict[str, Any]:

    cluster.init_ray(num_cpus=2)
    task = ray.remote(num_cpus=1)(_sac_steps)
    one = ray.get(task.remote(steps, 0))
    two = ray.get([task.remote(steps, 1), task.remote(steps, 2)])
    return {
        "steps": steps,
        "one_actor_steps_per_s": one,
        "two_actors_steps_per_s_each": float(np.mean(two)),
        "two_actors_total_steps_per_s": float(np.sum(two)),
    }


# ----------------------------------------------------------------------------------- end to end
def e2e_from_mlflow(uri: str) -> list[dict[str, Any]]:
    """Wall time of every finished study parent run in an MLflow store (``kind=study``)."""
    client = MlflowClient(tracking_uri=uri)
    rows = []
    for exp in client.search_experiments():
        for r in client.search_runs([exp.experiment_id], "tags.kind = 'study'", max_results=100):
            if r.info.end_time and r.data.tags.get("preset"):
                rows.append(
                    {
                        "experiment": exp.name,
                        "preset": r.data.tags["preset"],
                        "run_id": r.info.run_id,
                        "driver_logging_seconds": (r.info.end_time - r.info.start_time) / 1000,
                        "study_seconds": r.data.metrics.get("study_seconds", float("nan")),
                    }
                )
    return rows


# ------------------------------------------------------------------------------------ the sweep
def profile_sweep(flags: list[str]) -> dict[str, Any]:
    """Run ``jobs/full_sweep.py FLAGS`` (its console passes through) and return its profile (profile.md)."""
    job = Path(__file__).resolve().parents[2] / "jobs" / "full_sweep.py"
    if not job.is_file():
        raise SystemExit(f"--profile-sweep runs jobs/full_sweep.py of a checkout of icprl; there is none at {job}")
    from icprl.app import cli

    try:
        logs = cli.log_dir(cli.build(flags).cfg, "x").parent  # the folder the sweep's own log folder goes in
    except cli.UsageError as e:
        raise SystemExit(f"--profile-sweep: {e}") from e
    t0 = time.time()
    code = subprocess.call([sys.executable, str(job), *flags])
    found = sorted(
        (p for p in logs.glob("sweep-*/profile.md") if p.stat().st_mtime >= t0), key=lambda p: p.stat().st_mtime
    )
    if code != 0 or not found:
        raise SystemExit(f"the sweep ended with exit code {code}{'' if found else ' and wrote no profile.md'}")
    text = found[-1].read_text()
    print(f"\nprofile of `python jobs/full_sweep.py {' '.join(flags)}` ({found[-1]}):\n\n{text}")
    return {"flags": flags, "file": str(found[-1]), "markdown": text}
