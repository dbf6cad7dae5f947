"""Linear Bradley-Terry dueling bandits (appendix K.1; DESIGN.md conventions).

Arm features ``phi(a) ~ N(0, I/d)`` are drawn once from ``feature_seed`` and shared by every
problem; a problem is ``theta ~ N(0, I/d)``, ``r(a) = theta . phi(a)`` and
``P(a beats a') = sigmoid(r(a) - r(a'))``. Pretraining and held-out problems are disjoint draws:
they come from separate seed streams.
"""

from __future__ import annotations

import numpy as np

from icprl.tasks import teachers


def arm_features(n_arms: int, dim: int, feature_seed: int) -> np.ndarray:
    """``(n_arms, dim)`` features shared by all problems."""
    return np.random.default_rng([feature_seed, 0]).normal(0.0, 1.0 / np.sqrt(dim), size=(n_arms, dim))


def problems(n: int, dim: int, seed: int, stream: int) -> np.ndarray:
    """``(n, dim)`` problem vectors theta; ``stream`` separates pretraining (0) from held-out (1) draws."""
    return np.random.default_rng([seed, 1, stream]).normal(0.0, 1.0 / np.sqrt(dim), size=(n, dim))


def arm_rewards(thetas: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Expected rewards ``(n, n_arms)``."""
    return thetas @ phi.T


def duel(
    r: np.ndarray, first: np.ndarray, second: np.ndarray, rng: np.random.Generator,
    teacher: teachers.Teacher = teachers.PAPER, scale: teachers.Scale | None = None,
) -> np.ndarray:  # fmt: skip
    """Labels y (1 = first won, 0 = second, 0.5 a tie, NaN skipped) from ``teacher`` (default: the
    paper's Bradley-Terry comparisons) for pairs of one problem per row: r ``(n, K)``, arms ``(n,)``."""
    rows = np.arange(len(r))
    return teachers.labels(teacher, r[rows, first], r[rows, second], rng, 1.0, scale)


def weak_regret(r: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """``min(R* - r(a), R* - r(a'))`` elementwise; r ``(n, K)``, arms ``(n, ...)`` -> ``(n, ...)``."""
    best = r.max(1)
    idx = np.arange(len(r)).reshape((-1,) + (1,) * (first.ndim - 1))
    return np.minimum(best.reshape(idx.shape) - r[idx, first], best.reshape(idx.shape) - r[idx, second])


def uniform_pairs(n: int, horizon: int, n_arms: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniformly random pairs of *distinct* arms, ``(n, H)`` each."""
    first = rng.integers(0, n_arms, size=(n, horizon))
    offset = rng.integers(1, n_arms, size=(n, horizon))
    return first, (first + offset) % n_arms


def dirichlet_pairs(n: int, horizon: int, n_arms: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Both arms from a behavior policy w ~ Dirichlet(1, ..., 1), one w per context."""
    w = rng.dirichlet(np.ones(n_arms), size=n)  # (n, K)
    cdf = np.cumsum(w, axis=1)
    cdf[:, -1] = 1.0
    draw = lambda: np.minimum((rng.random((n, horizon, 1)) > cdf[:, None, :]).sum(-1), n_arms - 1)  # noqa: E731
    return draw(), draw()
