"""SAC experts (Meta-World) trained by parallel Ray actors, each cached by content hash."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch
from ray.util import ActorPool

from icprl.behavior import sac_experts
from icprl.config import MetaWorldConfig, from_dict, to_dict
from icprl.runtime.cluster import cluster_cpus
from icprl.store import io


@ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)
class ExpertActor:
    """Trains SAC experts one task at a time. A killed actor is restarted and its task retried; the
    dead attempt's staging folder is never read (and is cleaned up by the next writer)."""

    def train(self, m_dict: dict[str, Any], task_id: int, task: list[float], root: str) -> tuple[int, str]:
        torch.set_num_threads(1)
        m = from_dict(MetaWorldConfig, m_dict)
        path = sac_experts.train_expert(m, task_id, np.asarray(task), root, lambda s: print(s, flush=True))
        return task_id, str(path)


def train_experts(
    m: Any, tasks: Any, root: str | Path, progress: Callable[[str], None], ids: Sequence[int] | None = None
) -> dict[int, str]:
    """Every task's expert folder by task id: cached ones as they are, the others trained by parallel
    actors (``sac.max_actors`` of them, default one per cluster CPU), each asking for 1 CPU and
    ``sac.gpus_per_expert`` GPUs. ``tasks[i]`` is the vector of task ``ids[i]`` (default: ``i``), the id its
    manifest and console lines carry."""
    ids = list(range(len(tasks))) if ids is None else list(ids)
    if len(ids) != len(tasks):
        raise ValueError(f"{len(ids)} task ids for {len(tasks)} tasks")
    vectors = dict(zip(ids, tasks, strict=True))
    paths: dict[int, str] = {}
    todo = []
    for t, task in vectors.items():
        final = sac_experts.cached_expert(m, task, root)
        if final is not None:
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
        lambda a, t: a.train.remote(m_dict, t, [float(x) for x in vectors[t]], str(root)), todo
    ):
        paths[t] = path
        e = io.read_manifest(path)
        progress(f"experts: task {t} done ({len(paths)}/{len(tasks)}): " + done_line(e))
    for a in actors:
        ray.kill(a)
    return paths


def done_line(e: dict[str, Any]) -> str:
    """An expert's manifest in one line. A run with a stopping rule that never met it says so, also where
    its best window ends at its last step (the line once read as converged there)."""
    missed = e.get("sac", {}).get("converge_patience", 0) > 0 and not e.get("converged", True)
    return (
        f"{e['steps']} steps in {e['train_seconds']:.0f}s, "
        + (f"not converged, kept step {sac_experts.kept_step(e)}, " if missed else "")
        + f"converged return {e['converged_return']:.1f}, success {e['converged_success']:.2f}"
    )
