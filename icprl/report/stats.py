"""Summary statistics reported with every result."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Summary(NamedTuple):
    mean: float
    ci95: float
    """Half-width of the two-sided 95% Student-t confidence interval of the mean (0 for n = 1)."""
    n: int


def mean_ci95(values: np.ndarray) -> Summary:
    """Mean and 95% CI half-width over independent units (e.g. (seed, held-out task) pairs)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("mean_ci95 of no values")
    if x.size == 1:
        return Summary(float(x[0]), 0.0, 1)
    from scipy import stats  # here, not at the top: every Train worker imports this module (0.6 s)

    half = stats.t.ppf(0.975, df=x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return Summary(float(x.mean()), float(half), int(x.size))
