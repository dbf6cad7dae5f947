"""The rollout stages of the benchmark (``python -m icprl.app.bench``): DarkRoom environment steps
(vectorised against a plain Python loop), I-PRL data generation through Ray Data on 1 and 2 workers,
and deployment (batched over tasks against one task, and one episode, at a time)."""

from __future__ import annotations

import dataclasses
import functools
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from icprl.config import preset
from icprl.datasets import build
from icprl.datasets.loader import ContextBatch
from icprl.deploy.darkroom import deploy_offline
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.runtime import cluster
from icprl.runtime import data as ray_data
from icprl.tasks import darkroom as dr


def best_seconds(fn: Callable[[], Any], min_seconds: float = 0.5, repeats: int = 3) -> float:
    """Best seconds per call over ``repeats`` rounds of at least ``min_seconds`` each."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_seconds:
                break
        best = min(best, dt / n)
    return best


# ---------------------------------------------------------------------------------- environment
def plain_python_step(states: list[list[int]], actions: list[int], goals: list[list[int]], size: int) -> float:
    """The same DarkRoom dynamics one episode at a time, in plain Python (the reference loop)."""
    moves = ((1, 0), (-1, 0), (0, 1), (0, -1), (0, 0))
    total = 0.0
    for s, a, g in zip(states, actions, goals, strict=True):
        dx, dy = moves[a]
        s[0] = min(max(s[0] + dx, 0), size - 1)
        s[1] = min(max(s[1] + dy, 0), size - 1)
        total += 1.0 if (s[0] == g[0] and s[1] == g[1]) else 0.0
    return total


def bench_env(sizes: tuple[int, ...], min_seconds: float) -> list[dict[str, Any]]:
    rows = []
    rng = np.random.default_rng(0)
    for n in sizes:
        goals = rng.integers(0, 10, (n, 2))
        states = rng.integers(0, 10, (n, 2))
        actions = rng.integers(0, 5, n)

        env = dr.VecDarkRoom(goals, 10)
        env.reset(states)

        def vec(env=env, actions=actions) -> None:
            env.step(actions)

        py_states, py_actions, py_goals = states.tolist(), actions.tolist(), goals.tolist()
        t_vec = best_seconds(vec, min_seconds)
        t_py = best_seconds(functools.partial(plain_python_step, py_states, py_actions, py_goals, 10), min_seconds)
        rows.append(
            {
                "episodes": n,
                "vectorised_steps_per_s": n / t_vec,
                "python_steps_per_s": n / t_py,
                "speedup": t_py / t_vec,
            }
        )
    return rows


# -------------------------------------------------------------------------------- data generation
def bench_data(contexts_per_task: int, n_shards: int) -> dict[str, Any]:
    """I-PRL pretraining contexts per second through Ray Data on 1 and 2 workers, on the laptop's
    goals with ``contexts_per_task`` and ``n_shards`` (the paper preset's by default: 1000, 16)."""
    cfg = preset("laptop")
    data = dataclasses.replace(
        cfg.data, contexts_per_task=contexts_per_task, n_shards=n_shards, calibration_episodes=500
    )
    plan = build.plan(cfg.env, data)
    specs = [s for s in plan.specs if s.table == "iprl" and s.split == "train"]
    n_contexts = sum(len(s.task_ids) for s in specs) * contexts_per_task
    cluster.init_ray(num_cpus=2)
    with tempfile.TemporaryDirectory() as root:  # warm-up: start Ray Data and its worker processes
        ray_data.build_tables(
            plan.digest, root, {"iprl": specs[:2]}, lambda s: build.run_spec(plan, s), plan.manifest, workers=2
        )
    rates = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as root:
            t0 = time.perf_counter()
            ray_data.build_tables(
                plan.digest, root, {"iprl": specs}, lambda s: build.run_spec(plan, s), plan.manifest, workers=workers
            )
            rates[workers] = n_contexts / (time.perf_counter() - t0)
    one_process = n_contexts / best_seconds(lambda: [build.run_spec(plan, s) for s in specs], 0.0, 1)
    return {
        "contexts": n_contexts,
        "contexts_per_s_1_worker": rates[1],
        "contexts_per_s_2_workers": rates[2],
        "contexts_per_s_in_process": one_process,
        "scaling_efficiency": rates[2] / (2 * rates[1]),
    }


# ------------------------------------------------------------------------------------ deployment
def bench_deploy(n_tasks: int, contexts: int, episodes: int) -> dict[str, Any]:

    torch.manual_seed(0)
    policy = DiscretePolicy(PolicySpec("iprl", 10, 5, 100), preset("laptop").model).eval()
    rng = np.random.default_rng(0)
    n = n_tasks * contexts
    b = ContextBatch(
        obs=torch.from_numpy(rng.integers(0, 10, (n, 100, 2))).float(),
        next_obs=torch.from_numpy(rng.integers(0, 10, (n, 100, 2))).float(),
        query_obs=torch.zeros(n, 1, 2),
        query_action=torch.zeros(n, 1, dtype=torch.long),
        action_a=torch.from_numpy(rng.integers(0, 5, (n, 100))),
        action_b=torch.from_numpy(rng.integers(0, 5, (n, 100))),
        label=torch.from_numpy(rng.integers(0, 2, (n, 100))).float(),
    )
    goals = np.repeat(rng.integers(0, 10, (n_tasks, 2)), contexts, axis=0)
    t0 = time.perf_counter()
    deploy_offline(policy, b, goals, episodes, "random", "greedy", seed=0)
    t_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    for t in range(n_tasks):
        rows = torch.arange(t * contexts, (t + 1) * contexts)
        deploy_offline(policy, b.select(rows), goals[rows.numpy()], episodes, "random", "greedy", seed=0)
    t_single = time.perf_counter() - t0
    # one episode at a time, on the first task's contexts only (the unbatched reference loop)
    t0 = time.perf_counter()
    for c in range(contexts):
        for e in range(episodes):
            deploy_offline(policy, b.select(torch.tensor([c])), goals[[c]], 1, "random", "greedy", seed=e)
    per_episode = (time.perf_counter() - t0) / (contexts * episodes)
    total = n * episodes
    return {
        "episodes": total,
        "batched_episodes_per_s": total / t_batched,
        "one_task_at_a_time_episodes_per_s": total / t_single,
        "speedup": t_single / t_batched,
        "one_episode_at_a_time_episodes_per_s": 1 / per_episode,
        "speedup_vs_one_episode": per_episode * total / t_batched,
    }
