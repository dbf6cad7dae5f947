"""The one statistic every table and figure reports (#19): the mean with a 95% stratified-bootstrap
confidence interval, and the interquartile mean (IQM) beside it, both from ``rliable`` (Agarwal et al.
2021, "Deep RL at the edge of the statistical precipice").

Scores are arranged as rliable arranges them: ``(runs, tasks)``, a row per pretraining seed and a
column per held-out task (a DarkRoom goal, a Meta-World task, a bandit problem). The bootstrap
resamples runs with replacement *within* each task (the tasks are the strata), so the interval says
how the mean would move were the experiment repeated with other seeds on the same held-out tasks. A
1-D array is a set of independent units of one stratum (plain bootstrap): the tasks of one seed, or
one figure per seed. So is a matrix of one run: with a single seed the tasks are what is resampled.

Three seeds per task is few for a bootstrap: with 3 runs per stratum the resampled means take few
values, and the interval is narrower than a t-interval over the same units would be. The IQM (the
mean of the middle 50 % of all scores) is the robust companion rliable recommends; both are printed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np

BOOTSTRAP_REPS = 2000
"""Bootstrap resamples per interval (rliable's percentile method). Measured on a (3 seeds, 20 tasks)
matrix over 20 bootstrap seeds, the endpoints move by 1-2 % of the interval's width (sd); one
interval takes 0.09 s, a report computes some 50."""
BOOTSTRAP_SEED = 0


class Summary(NamedTuple):
    mean: float
    ci_low: float
    """Lower end of the 95% stratified-bootstrap interval of the mean (= the mean for one unit)."""
    ci_high: float
    iqm: float
    """Interquartile mean of all scores (25 % trimmed from each end)."""
    n: int
    """Scores summarised (runs x tasks)."""


@contextmanager
def _numpy_seed(seed: int) -> Iterator[None]:
    """rliable's StratifiedBootstrap draws its indices from numpy's *global* generator (its
    ``random_state`` argument does not reach ``update_indices``), so the draw is seeded here and the
    caller's global state put back afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _as_runs_by_tasks(scores: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]  # independent units, one stratum
    if x.ndim < 2 or x.size == 0:
        raise ValueError(f"{what}: scores must be (runs, tasks, ...) with at least one score, got shape {x.shape}")
    if x.shape[0] == 1:  # one run: its tasks are the independent units
        x = x.reshape(x.shape[1], 1, *x.shape[2:])
    return x


def _interval(x: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """rliable's 95% stratified-bootstrap percentile interval of ``statistic`` over ``x`` (runs, tasks, ...):
    ``(2, k)``, the lower ends then the upper, with the seeded draw of :func:`_numpy_seed`."""
    from rliable import library

    with _numpy_seed(BOOTSTRAP_SEED):
        _, ci = library.get_interval_estimates({"x": x}, statistic, reps=BOOTSTRAP_REPS, random_state=None)
    return np.asarray(ci["x"])


def summarize(scores: np.ndarray) -> Summary:
    """Mean, 95% stratified-bootstrap CI of the mean, IQM and count of ``scores`` ``(runs, tasks)``
    (or 1-D independent units)."""
    x = _as_runs_by_tasks(scores, "summarize")
    if not np.isfinite(x).all():  # a figure not measured (a brought dataset has no true rewards): NaN, as its mean
        return Summary(*(float("nan"),) * 4, int(x.size))
    from rliable import metrics  # here: rliable imports arch and statsmodels (2 s); workers never need it

    mean, iqm = float(x.mean()), float(metrics.aggregate_iqm(x))
    if x.shape[0] == 1:  # a single score: nothing to resample
        return Summary(mean, mean, mean, iqm, int(x.size))
    low, high = (float(v) for v in _interval(x, lambda s: np.array([s.mean()]))[:, 0])
    return Summary(mean, low, high, iqm, int(x.size))


def summarize_curves(scores: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A curve per horizon: ``scores`` ``(runs, tasks, H)``. Returns the mean at every h and the
    95% stratified-bootstrap interval at the (0-based) horizons ``at`` only (NaN elsewhere): one
    bootstrap of all of them together, so the band is one resampling of the runs."""
    x = _as_runs_by_tasks(scores, "summarize_curves")
    if x.ndim != 3:
        raise ValueError(f"summarize_curves: scores must be (runs, tasks, H), got shape {x.shape}")
    mean = x.mean(axis=(0, 1))
    low, high = np.full_like(mean, np.nan), np.full_like(mean, np.nan)
    if not np.isfinite(x).all():
        return mean, low, high
    if x.shape[0] == 1:  # one problem of one run
        low[at], high[at] = mean[at], mean[at]
        return mean, low, high
    ci = _interval(x[:, :, at], lambda s: s.mean(axis=(0, 1)))
    low[at], high[at] = ci[0], ci[1]
    return mean, low, high
