"""Pure generators of DarkRoom context datasets (appendix F). No Ray here: :mod:`icprl.runtime.data`
runs :func:`generate_shard` in parallel and writes the tables through Ray Data.

I-PRL context (eq. 2): at each step one action from the calibrated mixture and one from the uniform
policy, y ~ Bradley-Terry on A*(s, a) - A*(s, a') (eq. 3) at the step's time-to-go, and the next state
follows the preferred action; a share of the pretraining contexts (``data.online_share``, default none)
may instead look like an online deployment's own (:func:`online_rollout`). DPT context: a trajectory of
the same mixture with its rewards. Every row also carries query states with optimal-action labels (for
DPT and DP²T).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from icprl.behavior import darkroom as beh
from icprl.store import schema
from icprl.tasks import darkroom as dr
from icprl.tasks import teachers


@dataclass(frozen=True)
class ShardSpec:
    """One unit of parallel generation: some tasks of one split, one table."""

    table: str
    split: str
    """``train`` / ``val`` (pretraining tasks, mixed qualities) or ``test`` (held-out, per quality)."""
    task_ids: tuple[int, ...]
    goals: tuple[tuple[int, int], ...]
    qualities: tuple[str, ...]
    """Qualities to cycle through, context by context."""
    ps: tuple[float, ...]
    """Calibrated mixing probability of each quality."""
    contexts_per_quality: int
    """For test: contexts per (task, quality). For train/val: contexts per task (qualities cycle)."""
    seed: tuple[int, ...]
    """Entropy of this shard's SeedSequence (data seed, table, split, shard index)."""
    teacher: str = teachers.DEFAULT
    """Who labels this shard's pairs (``data.teacher``; ``eval.teacher`` for the held-out split)."""
    scale: teachers.Scale | None = None
    """The utility scale equal/skip are relative to (measured on the pretraining pairs)."""
    online_share: float = 0.0
    """Share of each pretraining task's I-PRL contexts made by :func:`online_rollout` (``data.online_share``)."""


def _labelled_steps(
    goals: np.ndarray, p: np.ndarray, horizon: int, episodes: int, second: str, size: int, start: str,
    temperature: float, rng: np.random.Generator, teacher: teachers.Teacher, scale: teachers.Scale | None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """``episodes`` consecutive episodes of N labelled pairs, each from a new start state: a mixture action
    against a uniform one (``second = "uniform"``, eq. 2) or a second mixture draw (``"mixture"``), the step
    taking the action the teacher preferred (the behavior's own on a tie or a skip: :func:`teachers.executed`).
    Returns obs/next_obs ``(N, T, 2)`` and action_a/b, label, utility_a/b (A* of each action), reward
    ``(N, T)``, T = ``episodes * horizon``."""
    n, total = len(goals), episodes * horizon
    rows = np.arange(n)
    cols = {
        "obs": np.empty((n, total, 2), np.int64), "next_obs": np.empty((n, total, 2), np.int64),
        "action_a": np.empty((n, total), np.int64), "action_b": np.empty((n, total), np.int64),
        "label": np.empty((n, total), np.float32), "utility_a": np.empty((n, total), np.float64),
        "utility_b": np.empty((n, total), np.float64), "reward": np.empty((n, total), np.float32),
    }  # fmt: skip
    for t in range(total):
        if t % horizon == 0:
            s = dr.start_states(n, size, start, rng)
        a = beh.mixed_actions(s, goals, p, rng)
        b = rng.integers(0, dr.N_ACTIONS, n) if second == "uniform" else beh.mixed_actions(s, goals, p, rng)
        adv = dr.optimal_advantage(s, goals, horizon - t % horizon, size)  # (N, 5)
        ua, ub = adv[rows, a], adv[rows, b]
        y = teachers.labels(teacher, ua, ub, rng, temperature, scale)
        nxt = dr.step_states(s, teachers.executed(y, a, b), size)
        for k, v in zip(("obs", "next_obs", "action_a", "action_b", "label", "utility_a", "utility_b"),
                        (s, nxt, a, b, y, ua, ub), strict=True):  # fmt: skip
            cols[k][:, t] = v
        cols["reward"][:, t] = dr.rewards(nxt, goals)
        s = nxt
    return cols


def _contexts(steps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The I-PRL table's columns of labelled steps: their clean labels, and the rewards summed per row."""
    out = {k: v for k, v in steps.items() if k != "reward"}
    out["clean_label"] = teachers.clean_labels(steps["utility_a"], steps["utility_b"])
    out["context_return"] = steps["reward"].sum(1)
    return out


def iprl_rollout(
    goals: np.ndarray,
    p: np.ndarray,
    horizon: int,
    size: int,
    start: str,
    temperature: float,
    rng: np.random.Generator,
    teacher: teachers.Teacher = teachers.PAPER,
    scale: teachers.Scale | None = None,
) -> dict[str, np.ndarray]:
    """N I-PRL contexts at once (eq. 2, one episode each); returns obs/next_obs ``(N, H, 2)``, action_a/b,
    label, clean_label and the pair's true utilities (``utility_a/b``: A* of each action) ``(N, H)``, and
    each context's return."""
    args = (size, start, temperature, rng, teacher, scale)
    return _contexts(_labelled_steps(goals, p, horizon, 1, "uniform", *args))


def online_rollout(
    goals: np.ndarray,
    p: np.ndarray,
    horizon: int,
    size: int,
    start: str,
    temperature: float,
    rng: np.random.Generator,
    teacher: teachers.Teacher = teachers.PAPER,
    scale: teachers.Scale | None = None,
) -> dict[str, np.ndarray]:
    """N I-PRL contexts the way an online deployment with ``sample2`` queries makes its own
    (``data.online_share``): both actions of a pair drawn from the mixture, the preferred one taken, for
    two consecutive episodes (the second from a new start state); each context is the ``horizon`` steps
    from a uniform offset in ``[0, horizon)``, so all but offset 0 cross the reset, as the online window
    does. The columns of :func:`iprl_rollout`; ``next_obs`` is each step's own next state (not the reset's
    start) and ``context_return`` the window's rewards."""
    steps = _labelled_steps(goals, p, horizon, 2, "mixture", size, start, temperature, rng, teacher, scale)
    window = rng.integers(0, horizon, len(goals))[:, None] + np.arange(horizon)  # (N, H)
    cut = {k: np.take_along_axis(x, window.reshape(window.shape + (1,) * (x.ndim - 2)), axis=1)
           for k, x in steps.items()}  # fmt: skip
    return _contexts(cut)


def _interleave(
    on: np.ndarray, off_cols: dict[str, np.ndarray], on_cols: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Columns of N rows from the rows where ``on`` is False (``off_cols``) and True (``on_cols``), in order."""
    out = {}
    for k, x in off_cols.items():
        y = on_cols[k]
        col = np.empty((len(on),) + x.shape[1:], np.result_type(x, y))
        col[~on], col[on] = x, y
        out[k] = col
    return out


def dpt_rollout(
    goals: np.ndarray, p: np.ndarray, horizon: int, size: int, start: str, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """N reward-annotated behavior trajectories of the mixture (the DPT context)."""
    ro = beh.rollout_mixed(goals, p, horizon, size, start, rng)
    return {
        "obs": ro.states,
        "next_obs": ro.next_states,
        "action": ro.actions,
        "reward": ro.rewards,
        "context_return": ro.rewards.sum(1),
    }


def queries(goals: np.ndarray, n_queries: int, size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Uniform query cells ``(N, Q, 2)`` and their optimal actions ``(N, Q)``."""
    n = len(goals)
    q = rng.integers(0, size, size=(n, n_queries, 2))
    a = dr.optimal_action(q.reshape(-1, 2), np.repeat(goals, n_queries, axis=0)).reshape(n, n_queries)
    return {"query_obs": q, "query_action": a}


def generate_shard(
    spec: ShardSpec, horizon: int, size: int, start: str, temperature: float, n_queries: int
) -> pa.Table:
    """All rows of one shard as an Arrow table of the ``spec.table`` schema."""
    rng = np.random.default_rng(np.random.SeedSequence(list(spec.seed)))
    n_q = len(spec.qualities)
    per_task = spec.contexts_per_quality * (n_q if spec.split == "test" else 1)
    ctx = np.tile(np.arange(per_task), len(spec.task_ids))  # (N,)
    task_ids = np.repeat(np.asarray(spec.task_ids, np.int32), per_task)
    goals = np.repeat(np.asarray(spec.goals, np.int64).reshape(-1, 2), per_task, axis=0)  # (N, 2)
    if spec.split == "test":
        q_idx = ctx // spec.contexts_per_quality  # contexts_per_quality in a row for each quality
    else:
        q_idx = ctx % n_q
    p = np.asarray(spec.ps, np.float64)[q_idx]
    k = round(spec.online_share * per_task) if spec.split != "test" else 0  # held-out: always eq. 2's
    if spec.table == "iprl" and k > 0:
        teacher, on = teachers.parse(spec.teacher), ctx < k  # the first k contexts of each task (qualities cycle)
        args = (horizon, size, start, temperature, rng, teacher, spec.scale)
        cols = _interleave(on, iprl_rollout(goals[~on], p[~on], *args), online_rollout(goals[on], p[on], *args))
    elif spec.table == "iprl":
        teacher = teachers.parse(spec.teacher)
        cols = iprl_rollout(goals, p, horizon, size, start, temperature, rng, teacher, spec.scale)
    else:
        cols = dpt_rollout(goals, p, horizon, size, start, rng)
    cols.update(queries(goals, n_queries, size, rng))
    n = len(goals)
    cols.update(
        split=np.full(n, spec.split),
        task_id=task_ids,
        task=goals.astype(np.float32),
        context_idx=ctx.astype(np.int32),
        quality=np.asarray(spec.qualities)[q_idx],
        p=p.astype(np.float32),
    )
    cols["obs"], cols["next_obs"] = cols["obs"].astype(np.float32), cols["next_obs"].astype(np.float32)
    cols["query_obs"] = cols["query_obs"].astype(np.float32)
    dims = schema.Dims(horizon=horizon, n_queries=n_queries, obs_dim=2, task_dim=2)
    tab = schema.to_arrow(cols, schema.schema(spec.table, dims))
    return schema.with_clean_labels(tab, cols["clean_label"]) if spec.table == "iprl" else tab


def utility_scale(
    goals: np.ndarray, ps: tuple[float, ...], horizon: int, size: int, start: str, temperature: float, seed: int,
    contexts: int = 240,
) -> teachers.Scale:  # fmt: skip
    """The I-PRL pretraining pairs' utility scale (:class:`teachers.Scale`), from ``contexts`` clean contexts
    of the pretraining goals (qualities cycling), seeded apart from every shard."""
    rng = np.random.default_rng([seed, 424242])
    idx = np.arange(contexts)
    g = np.asarray(goals, np.int64)[idx % len(goals)]
    p = np.asarray(ps, np.float64)[idx % len(ps)]
    cols = iprl_rollout(g, p, horizon, size, start, temperature, rng)
    return teachers.Scale.of(cols["utility_a"], cols["utility_b"])
