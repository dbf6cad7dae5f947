"""The one statistic every table and figure reports (#19): the mean with a 95% stratified-bootstrap
confidence interval, and the interquartile mean (IQM) beside it, as ``rliable`` computes them (Agarwal
et al. 2021, "Deep RL at the edge of the statistical precipice"): the IQM is rliable's, the interval
rliable's stratified bootstrap drawn vectorised (:func:`_mean_interval`, 100x faster than rliable's).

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

from typing import NamedTuple

import numpy as np

BOOTSTRAP_REPS = 2000
"""Bootstrap resamples per interval (rliable's percentile method). Measured on a (3 seeds, 20 tasks)
matrix over 20 bootstrap seeds, the endpoints move by 1-2 % of the interval's width (sd)."""
BOOTSTRAP_SEED = 0
_CHUNK = 4_000_000
"""Resampled scores held at once (32 MB of float64): the resamples are drawn in chunks of this many."""


class Summary(NamedTuple):
    mean: float
    ci_low: float
    """Lower end of the 95% stratified-bootstrap interval of the mean (= the mean for one unit)."""
    ci_high: float
    iqm: float
    """Interquartile mean of all scores (25 % trimmed from each end)."""
    n: int
    """Scores summarised (runs x tasks)."""


def _as_runs_by_tasks(scores: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]  # independent units, one stratum
    if x.ndim < 2 or x.size == 0:
        raise ValueError(f"{what}: scores must be (runs, tasks, ...) with at least one score, got shape {x.shape}")
    if x.shape[0] == 1:  # one run: its tasks are the independent units
        x = x.reshape(x.shape[1], 1, *x.shape[2:])
    return x


def _mean_interval(x: np.ndarray) -> np.ndarray:
    """The 95% stratified-bootstrap percentile interval of the mean over the first two axes of ``x``
    ``(runs, tasks, ...)``: ``(2, ...)``, the lower ends then the upper.

    rliable's ``StratifiedBootstrap`` (``get_interval_estimates(..., method="percentile")``), drawn
    all at once: each resample takes, for every task (and every trailing index), ``runs`` runs with
    replacement, as rliable's ``update_indices`` does, and the percentiles are numpy's linear ones,
    as arch's. rliable applies the statistic in a Python loop through arch, 0.1 s per interval;
    this takes about a millisecond. Its own generator (``BOOTSTRAP_SEED``) leaves numpy's global one
    alone. ``tests/test_math.py`` checks the endpoints against rliable's."""
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    runs, rest = x.shape[0], x.shape[1:]
    strata = np.ogrid[tuple(slice(n) for n in rest)]  # broadcasts over each (task, ...) position
    per = max(1, _CHUNK // x.size)
    means = []
    for lo in range(0, BOOTSTRAP_REPS, per):
        idx = rng.integers(0, runs, size=(min(per, BOOTSTRAP_REPS - lo), *x.shape))
        means.append(x[(idx, *strata)].mean(axis=(1, 2)))  # (resamples, ...)
    return np.percentile(np.concatenate(means), [2.5, 97.5], axis=0)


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
    low, high = (float(v) for v in _mean_interval(x))
    return Summary(mean, low, high, iqm, int(x.size))


def summarize_curves(scores: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A curve per horizon: ``scores`` ``(runs, tasks, H)``. Returns the mean at every h and the
    95% stratified-bootstrap interval at the (0-based) horizons ``at`` only (NaN elsewhere), drawn
    together; as in rliable, each horizon resamples the runs of each task on its own, so the band is
    a set of pointwise intervals."""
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
    ci = _mean_interval(x[:, :, at])
    low[at], high[at] = ci[0], ci[1]
    return mean, low, high
