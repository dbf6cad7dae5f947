"""The pure rules of a SAC expert's run (no SB3, no environment): when it is evaluated, when it has
converged, which evaluations it keeps (the best window, the behavior snapshots), where snapshot
refinement branches, and its learning rate at each step. :mod:`icprl.behavior.sac_experts` applies
them to a real run."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def choose_snapshots(returns: Sequence[float], reference: float, fractions: Sequence[float]) -> list[int]:
    """Index of the snapshot whose return is closest to ``f * reference``, for each fraction f
    (the earliest among ties)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.size == 0:
        raise ValueError("no snapshots to choose from")
    return [int(np.argmin(np.abs(r - f * reference))) for f in fractions]


def converged_return(returns: Sequence[float], last: int = 3) -> float:
    """The converged return: the mean of the last ``last`` evaluations (each already a mean over
    ``sac.eval_episodes`` stochastic episodes; SAC's return still moves between evaluations)."""
    if not returns:
        raise ValueError("no evaluations")
    return float(np.mean(returns[-last:]))


def has_converged(
    returns: Sequence[float], successes: Sequence[float], patience: int, tol: float, bar: float = 1.0
) -> bool:
    """True when the last ``patience`` evaluations all had a success rate of at least ``bar`` and none
    improved the best earlier return by more than ``tol`` (relative). ``patience = 0`` never converges
    (fixed budget)."""
    if patience <= 0 or len(returns) <= patience:
        return False
    best_before = max(returns[:-patience])
    recent = returns[-patience:]
    return all(s >= bar for s in successes[-patience:]) and max(recent) <= best_before * (1 + tol)


def best_window_end(returns: Sequence[float], successes: Sequence[float], first: int, size: int) -> int:
    """Index of the last evaluation of the best run of ``size`` evaluations in a row among those from
    index ``first`` on: the highest mean success, then the highest mean return, the latest among
    exact ties. The last index where fewer than ``size`` evaluations are eligible."""
    if size < 1:
        raise ValueError(f"sac.best_window must be >= 1 here, got {size}")
    n = len(returns)
    if len(successes) != n or n == 0:
        raise ValueError(f"{n} returns and {len(successes)} success rates: need as many, at least one")
    ends = range(max(first, 0) + size - 1, n)
    if not ends:
        return n - 1
    key = lambda e: (float(np.mean(successes[e - size + 1 : e + 1])), float(np.mean(returns[e - size + 1 : e + 1])), e)  # noqa: E731
    return max(ends, key=key)


def learning_rate_at(learning_rate: float, final: float, step: int, max_steps: int) -> float:
    """SAC's learning rate at ``step``: constant where ``final`` is 0, else linear from ``learning_rate``
    at step 0 to ``final`` at ``max_steps`` (and ``final`` after it)."""
    if final <= 0:
        return learning_rate
    f = min(max(step / max_steps, 0.0), 1.0) if max_steps > 0 else 1.0
    return learning_rate + f * (final - learning_rate)


def eval_steps(max_steps: int, every: int, dense_every: int, dense_until: int) -> list[int]:
    """The training steps after which the policy is evaluated and snapshotted: every ``dense_every``
    up to ``dense_until`` (early training, where the low-quality snapshots lie), then every ``every``,
    and ``max_steps`` last."""
    if every < 1 or dense_every < 1:
        raise ValueError(f"sac.eval_every and sac.dense_eval_every must be >= 1, got {every} and {dense_every}")
    dense = range(dense_every, min(dense_until, max_steps) + 1, dense_every)
    start = dense[-1] if dense else 0
    return sorted({*dense, *range(start + every, max_steps + 1, every), max_steps})


def branch_points(
    returns: Sequence[float],
    eligible: Sequence[int],
    chosen: Sequence[int],
    reference: float,
    fractions: Sequence[float],
    tol: float,
) -> list[tuple[int, int] | None]:
    """Where to search again for each fraction's snapshot: ``(start, end)`` evaluation indices, the
    last one below the target ``f * reference`` and the first eligible one at or above it, for each
    fraction whose chosen snapshot (``chosen``, indices into ``returns``) is further than ``tol`` of
    the reference from the target; ``None`` where it is close enough or no eligible evaluation
    reached the target. Training from ``start`` towards ``end``'s step crosses the target."""
    out: list[tuple[int, int] | None] = []
    for f, c in zip(fractions, chosen, strict=True):
        target = f * reference
        if abs(returns[c] - target) <= tol * abs(reference):
            out.append(None)
            continue
        above = [i for i in eligible if returns[i] >= target]
        out.append((above[0] - 1, above[0]) if above and above[0] >= 1 else None)
    return out


def needs_retry(success: float, bar: float) -> bool:
    """Whether an expert run whose kept networks succeed ``success`` of the time (its window's mean) is
    trained again with the next seed: below ``bar`` (``sac.converge_success``)."""
    return success < bar


def best_attempt(successes: Sequence[float], returns: Sequence[float]) -> int:
    """The attempt kept as the expert: the highest success, then the highest return, then the first."""
    if not successes or len(successes) != len(returns):
        raise ValueError(f"need one return per attempt, got {len(successes)} successes and {len(returns)} returns")
    return max(range(len(successes)), key=lambda i: (successes[i], returns[i], -i))
