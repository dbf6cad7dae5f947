"""What a DarkRoom T-PRL context says about its goal: the Bayes-optimal in-context reward estimator.

An upper reference for ``pref_accuracy``. Conditioned on one held-out pair, the exact posterior over
the goal cell combines the pair's Bradley-Terry label (eq. 4 on the returns each goal would give)
with the likelihood of the pair's actions under the behavior mixture (the optimal action with
probability p, else uniform; p unknown, uniform over the calibrated mixtures), from a uniform prior
over every cell (DarkRoom's task distribution). Every other pair of the task is then ranked by the
posterior probability that each trajectory's return is the larger, and scored exactly as
:func:`icprl.deploy.preferences.preference_metrics` scores R_psi. A learned estimator sees the same context,
so this is the figure R_psi would reach if it inferred the goal perfectly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from icprl.datasets.pairs import conditioning_rows
from icprl.tasks import darkroom as dr


def goal_returns(next_obs: np.ndarray, size: int) -> np.ndarray:
    """Return of each trajectory under every goal cell ``(N, size * size)``: the steps whose next
    cell is that goal (DarkRoom's reward). Goal index = x * size + y."""
    cells = next_obs[..., 0].astype(np.int64) * size + next_obs[..., 1].astype(np.int64)
    return np.stack([np.bincount(c, minlength=size * size) for c in cells]).astype(np.float64)


def action_log_likelihood(obs: np.ndarray, action: np.ndarray, ps: Sequence[float], size: int) -> np.ndarray:
    """log P(actions | goal) ``(N, size * size)`` under the mixture, averaged over ``ps``."""
    n, h = action.shape
    s = obs.reshape(-1, 2).astype(np.int64)
    a = action.reshape(-1).astype(np.int64)
    per_p = np.empty((len(ps), n, size * size))
    for g, goal in enumerate(dr.all_cells(size)):
        hit = (dr.optimal_action(s, np.broadcast_to(goal, s.shape)) == a).reshape(n, h)
        for i, p in enumerate(ps):
            per_p[i, :, g] = np.log(np.where(hit, p, 0.0) + (1 - p) / dr.N_ACTIONS).sum(1)
    return np.logaddexp.reduce(per_p, axis=0) - np.log(len(ps))


def goal_posterior(
    obs: tuple[np.ndarray, np.ndarray],
    action: tuple[np.ndarray, np.ndarray],
    next_obs: tuple[np.ndarray, np.ndarray],
    label: np.ndarray,
    ps: Sequence[float],
    size: int,
    temperature: float,
) -> np.ndarray:
    """P(goal | pair) ``(N, size * size)`` for pairs of trajectories 1 and 2 with BT labels (1: the
    first is preferred)."""
    r1, r2 = goal_returns(next_obs[0], size), goal_returns(next_obs[1], size)
    sign = np.where(np.asarray(label) == 1, 1.0, -1.0)[:, None]
    log_label = -np.logaddexp(0.0, -sign * (r1 - r2) / temperature)  # log sigmoid
    logp = log_label + sum(action_log_likelihood(o, a, ps, size) for o, a in zip(obs, action, strict=True))
    w = np.exp(logp - logp.max(1, keepdims=True))
    return w / w.sum(1, keepdims=True)


def bayes_pref_accuracy(
    posterior: np.ndarray, returns_1: np.ndarray, returns_2: np.ndarray, true_1: np.ndarray, true_2: np.ndarray,
    task_id: np.ndarray, quality: np.ndarray | None = None, per_quality: int | None = None,
) -> tuple[float, int]:  # fmt: skip
    """Accuracy (and the number of pairs scored) of ranking every other pair of a task by the
    posterior of each row conditioning them, over pairs with unequal true returns (ties: the second
    trajectory, as :func:`icprl.deploy.preferences.preference_metrics` does; its ``per_quality`` too).
    ``returns_k`` are :func:`goal_returns` of trajectory k ``(N, G)``; ``true_k`` the true returns ``(N,)``."""
    correct = n = 0
    for rows, conditioning in conditioning_rows(task_id, quality, per_quality):
        for c in conditioning:
            o = rows[rows != c]
            p1 = (posterior[c] * (returns_1[o] > returns_2[o])).sum(1)
            p2 = (posterior[c] * (returns_2[o] > returns_1[o])).sum(1)
            strict = true_1[o] != true_2[o]
            correct += int(((p1 > p2) == (true_1[o] > true_2[o]))[strict].sum())
            n += int(strict.sum())
    return correct / max(n, 1), n
