"""Meta-World ML1 reach (metaworld 3.x, ``reach-v3``) with the goal hidden from the policies.

A task is ML1's ``rand_vec`` (object position, then goal position): the environment is rebuilt from
it anywhere (a Ray worker, a test) without pickling environments. ML1 sets ``partially_observable``,
which zeroes the goal's three observation entries (:data:`GOAL`). The SAC experts train that way. The
datasets and deployments record the goal (``goal_visible``) so that ``metaworld.policy_obs`` decides
what an in-context policy sees: by default not the goal, which it must infer from its context.
Episodes are cut at ``horizon`` steps (Meta-World's own limit is 500). Given its task, reach-v3 is
deterministic: a deterministic policy's return is measured by one episode.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Sequence
from functools import cache, lru_cache
from importlib.metadata import version
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from icprl.store import storage

# Meta-World (with MuJoCo and its GL bindings: 1.1 s of import) loads at the first environment or
# goal drawn, not with this module: every process that loads the studies imports it, and most (the
# Train controller, a DarkRoom trial's workers) never build an environment

ML1_TASKS = 50
"""ML1 draws 50 training goals per environment; our tasks are taken from them."""


@lru_cache(maxsize=4)
def task_vectors(env_name: str, n_tasks: int, split_seed: int) -> np.ndarray:
    """``(n_tasks, 6)`` task parameters (object xyz, goal xyz), fixed by ``split_seed``."""
    if not 0 < n_tasks <= ML1_TASKS:
        raise ValueError(f"metaworld.n_tasks must be in 1..{ML1_TASKS} (ML1's goals), got {n_tasks}")
    return ml1_goals(env_name, split_seed)[:n_tasks]


def ml1_goals(env_name: str, split_seed: int, cache: Path | None = None) -> np.ndarray:
    """ML1's 50 training goals of ``env_name`` in the split's order (a ``split_seed`` permutation).

    ML1 draws them by resetting its environment 100 times, 1.7 s of CPU in every process that asks (the
    driver's estimate, each expert actor, Ray Data worker, evaluation actor and Train worker), so each
    machine keeps them in its cache folder (``$ICPRL_CACHE/metaworld``), named by Meta-World's version;
    an unreadable file is drawn again and rewritten."""
    cache = cache or storage.cache_dir() / "metaworld"
    f = cache / f"{env_name}-split{split_seed}-metaworld{version('metaworld')}.npy"
    try:
        kept = np.load(f)
        if kept.shape[0] == ML1_TASKS and kept.ndim == 2:
            return kept
    except (OSError, ValueError, EOFError):
        pass
    import metaworld

    ml1 = metaworld.ML1(env_name, seed=split_seed)
    vecs = np.array([pickle.loads(t.data)["rand_vec"] for t in ml1.train_tasks], dtype=np.float64)
    out = vecs[np.random.default_rng(split_seed).permutation(len(vecs))]
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{f.name}.{os.getpid()}.tmp"  # another process may be writing the same file
    with open(tmp, "wb") as fh:
        np.save(fh, out)
    os.replace(tmp, f)
    return out


def task_split(n_tasks: int, n_test: int, n_val: int) -> dict[str, list[int]]:
    """Task ids of the fixed split: the last ``n_test`` are held out, the ``n_val`` before them
    validate pretraining, the rest pretrain. (Task order is already a seeded permutation.)"""
    if not 0 < n_test < n_tasks or n_val < 0 or n_test + n_val >= n_tasks:
        raise ValueError(
            f"metaworld: n_tasks={n_tasks} cannot hold n_test_tasks={n_test} and n_val_tasks={n_val} "
            "and still leave a pretraining task"
        )
    ids = list(range(n_tasks))
    n_train = n_tasks - n_test - n_val
    return {"train": ids[:n_train], "val": ids[n_train : n_train + n_val], "test": ids[n_train + n_val :]}


def make_env(env_name: str, task: np.ndarray, horizon: int, goal_visible: bool = False) -> gym.Env:
    """The environment of one task, cut at ``horizon`` steps, its goal's observation entries zeroed
    (ML1's partial observability) unless ``goal_visible``."""
    return _set_up(_new(env_name), env_name, task, horizon, goal_visible)


def _new_class(env_name: str) -> type:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if env_name not in ALL_V3_ENVIRONMENTS:
        raise ValueError(f"unknown Meta-World environment {env_name!r}")
    return ALL_V3_ENVIRONMENTS[env_name]


def _new(env_name: str) -> Any:
    return _new_class(env_name)()


def _set_up(env: Any, env_name: str, task: np.ndarray, horizon: int, goal_visible: bool) -> gym.Env:
    import metaworld

    data = {
        "rand_vec": np.asarray(task, dtype=np.float64),
        "env_cls": _new_class(env_name),
        "partially_observable": not goal_visible,
    }
    env.set_task(metaworld.Task(env_name=env_name, data=pickle.dumps(data)))
    return gym.wrappers.TimeLimit(env, max_episode_steps=horizon)


POOL_LIMIT = 32
"""Environments :func:`give_back` keeps per process and environment kind for the next caller
(each holds about 22 MB: MuJoCo's model and data)."""
_POOL: dict[type, list[Any]] = {}


def take_envs(env_name: str, tasks: Sequence[np.ndarray], horizon: int, goal_visible: bool = False) -> list[gym.Env]:
    """:func:`make_env` of each of ``tasks``, built from environments an earlier caller in this
    process gave back (:func:`give_back`) where there are any.

    Building a reach-v3 environment parses its MuJoCo model, 0.13-0.2 s of CPU, and a Meta-World
    shard or deployment chunk builds 32; ``set_task`` on a used one takes 70 us, and its episodes
    from ``reset`` equal a new one's to the bit (``tests/test_metaworld.py``). Every caller resets
    before stepping. Taken environments are the caller's alone until given back; one never given
    back (an exception on the way) is simply not reused."""
    free = _POOL.setdefault(_new_class(env_name), [])
    return [_set_up(free.pop() if free else _new(env_name), env_name, t, horizon, goal_visible) for t in tasks]


def give_back(envs: Sequence[gym.Env]) -> None:
    """Return environments of :func:`take_envs` for reuse in this process (beyond :data:`POOL_LIMIT`
    of one kind: closed). The caller must not use them afterwards."""
    for env in envs:
        raw = env.unwrapped
        free = _POOL.setdefault(type(raw), [])
        if len(free) < POOL_LIMIT:
            free.append(raw)
        else:
            env.close()


def episodes(act: Callable[[np.ndarray], np.ndarray], envs: Sequence[gym.Env]) -> tuple[np.ndarray, np.ndarray]:
    """Return and success (1 if the task was solved at any step) ``(N,)`` of one lock-step episode in
    each of ``envs`` (all cut at the same horizon), acting with ``act(obs (N, o)) -> (N, d)``."""
    obs = np.stack([e.reset(seed=0)[0] for e in envs])
    returns, success = np.zeros(len(envs)), np.zeros(len(envs))
    done = False
    while not done:
        actions = act(obs.astype(np.float32))
        out = []
        for i, env in enumerate(envs):
            o, r, term, trunc, info = env.step(actions[i])
            returns[i] += float(r)
            success[i] = max(success[i], float(info.get("success", 0.0)))
            done = done or term or trunc
            out.append(o)
        obs = np.stack(out)
    return returns, success


@cache
def spaces(env_name: str) -> tuple[int, int]:
    """(observation size, action size), read from the environment (once per process)."""
    envs = take_envs(env_name, task_vectors(env_name, 1, 0)[:1], 1)
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]  # type: ignore[index]
    give_back(envs)
    return int(obs_dim), int(act_dim)


def goal(task: np.ndarray) -> np.ndarray:
    return np.asarray(task)[3:6]


def goal_distance(env: gym.Env) -> float:
    """The distance from the gripper's centre to the goal, in metres: what reach-v3's reward and its
    success (within 0.05) are computed from (the observation's hand position, ``obs[:3]``, sits about
    4.5 cm from that centre)."""
    raw: Any = env.unwrapped
    return float(np.linalg.norm(raw.tcp_center - raw._target_pos))


ARM = slice(0, 3)
"""The action's entries that move the hand (xyz). The fourth opens or closes the gripper, which reach's
reward and success do not read: closing it instead of opening it, under the same 150 random xyz
actions, moved the gripper's centre by at most 5.6 mm on three tasks (``goal_distance``)."""


PROPRIO = (0, 1, 2, 3, 18, 19, 20, 21)
"""Observation entries of the hand (xyz, gripper opening) in the current and the previous frame;
the others are the (irrelevant to reach) object's pose, a second object's zeros, and the goal."""
GOAL = (36, 37, 38)
"""Observation entries of the goal's xyz (zero where the goal is hidden)."""
POLICY_OBS = ("proprio", "all", "goal_visible")


def hide_goal(obs: np.ndarray) -> np.ndarray:
    """``obs (..., 39)`` with the goal's entries zeroed: what the goal-hidden SAC experts trained on."""
    out = np.array(obs, dtype=np.float32, copy=True)
    out[..., list(GOAL)] = 0.0
    return out


def policy_obs_mask(obs_dim: int, which: str) -> np.ndarray:
    """1 for the observation entries an in-context policy sees: ``proprio`` (:data:`PROPRIO`, the
    default), ``all`` (every entry but the goal: ML1's partially observable observation) or
    ``goal_visible`` (every entry, the goal's too: appendix D's observation, an ablation)."""
    if which not in POLICY_OBS:
        raise ValueError(f"metaworld.policy_obs must be one of {', '.join(POLICY_OBS)}, got {which!r}")
    if which == "goal_visible":
        return np.ones(obs_dim)
    if obs_dim != 39:
        raise ValueError(f"metaworld.policy_obs={which} expects Meta-World's 39-d observation, got {obs_dim}")
    if which == "proprio":
        mask = np.zeros(obs_dim)
        mask[list(PROPRIO)] = 1
        return mask
    mask = np.ones(obs_dim)
    mask[list(GOAL)] = 0
    return mask
