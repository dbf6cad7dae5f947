"""DarkRoom behavior policies: uniform, and the optimal/uniform mixture calibrated to a return fraction.

The mixture follows the closed-form optimal action with probability ``p`` and a uniform action
otherwise (appendix F). ``p`` is *calibrated by measurement*: bisection on simulated returns (with
common random numbers, so the measured return is monotone in ``p``) until the mixture's return is the
target fraction of the optimum over the given goals.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from icprl.tasks import darkroom as dr


class Rollout(NamedTuple):
    """Trajectories of N episodes: states/next_states ``(N, H, 2)``, actions/rewards ``(N, H)``."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray


class Calibration(NamedTuple):
    target: float
    """Target return fraction of the optimum."""
    p: float
    """Calibrated probability of following the optimal action."""
    measured_fraction: float
    """Fraction measured on an independent simulation (not the one bisection used)."""
    return_mean: float
    """Measured mean return of the mixture (same independent simulation)."""


def mixed_actions(states: np.ndarray, goals: np.ndarray, p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Optimal action with probability ``p`` (per row), else uniform; ``(N,)``. p = 0 is uniform."""
    n = len(states)
    follow = rng.random(n) < p
    return np.where(follow, dr.optimal_action(states, goals), rng.integers(0, dr.N_ACTIONS, n))


def rollout_mixed(
    goals: np.ndarray, p: np.ndarray, horizon: int, size: int, start: str, rng: np.random.Generator
) -> Rollout:
    """Roll out the mixture for N episodes at once (goal and p per episode)."""
    n = len(goals)
    s = dr.start_states(n, size, start, rng)
    S = np.empty((n, horizon, 2), np.int64)
    A = np.empty((n, horizon), np.int64)
    R = np.empty((n, horizon), np.float32)
    for h in range(horizon):
        a = mixed_actions(s, goals, p, rng)
        nxt = dr.step_states(s, a, size)
        S[:, h], A[:, h], R[:, h] = s, a, dr.rewards(nxt, goals)
        s = nxt
    next_states = np.concatenate([S[:, 1:], s[:, None]], axis=1)
    return Rollout(S, A, R, next_states)


def mixture_return(
    goals: np.ndarray, p: float, horizon: int, size: int, start: str, n_episodes: int, seed: int
) -> float:
    """Mean return of the mixture over ``n_episodes`` spread evenly over ``goals``."""
    rng = np.random.default_rng(seed)
    g = goals[np.arange(n_episodes) % len(goals)]
    return float(rollout_mixed(g, np.full(n_episodes, p), horizon, size, start, rng).rewards.sum(1).mean())


def calibrate(
    goals: np.ndarray,
    target: float,
    horizon: int,
    size: int,
    start: str,
    n_episodes: int,
    seed: int,
    iters: int = 14,
) -> Calibration:
    """Bisection on p so the mixture returns ``target`` x the optimum over ``goals``. Kept per process:
    a sweep asks for the same calibration for its estimate and for each variant's data (four times
    for DarkRoom I-PRL and its online variant, about 0.75 s each in the driver at the smoke size)."""
    g = np.asarray(goals)
    key = (g.shape, g.dtype.str, g.tobytes(), target, horizon, size, start, n_episodes, seed, iters)
    if key not in _CALIBRATIONS:
        _CALIBRATIONS[key] = _calibrate(goals, target, horizon, size, start, n_episodes, seed, iters)
    return _CALIBRATIONS[key]


_CALIBRATIONS: dict[tuple, Calibration] = {}


def _calibrate(
    goals: np.ndarray, target: float, horizon: int, size: int, start: str, n_episodes: int, seed: int, iters: int
) -> Calibration:
    opt = float(dr.optimal_return(goals, horizon, size, start).mean())
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if mixture_return(goals, mid, horizon, size, start, n_episodes, seed) < target * opt:
            lo = mid
        else:
            hi = mid
    p = 0.5 * (lo + hi)
    ret = mixture_return(goals, p, horizon, size, start, n_episodes, seed + 1_000_003)
    return Calibration(target=target, p=p, measured_fraction=ret / opt, return_mean=ret)
