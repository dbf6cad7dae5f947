"""Bradley-Terry preference labelers (eqs. 3 and 4) as pure functions."""

from __future__ import annotations

import numpy as np


def bt_probability(score_a: np.ndarray, score_b: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """P(a > b) = sigmoid((score_a - score_b) / temperature), elementwise.

    Eq. 3 with scores = optimal advantages A*(s, a) (I-PRL); eq. 4 with scores = returns (T-PRL).
    """
    if temperature <= 0:
        raise ValueError(f"Bradley-Terry temperature must be > 0, got {temperature}")
    z = (np.asarray(score_a, dtype=np.float64) - np.asarray(score_b, dtype=np.float64)) / temperature
    return 1.0 / (1.0 + np.exp(-z))


def bt_labels(score_a: np.ndarray, score_b: np.ndarray, temperature: float, rng: np.random.Generator) -> np.ndarray:
    """Draw y ~ Bernoulli(P(a > b)); y = 1 means a is preferred. Returns int8 of the input's shape."""
    p = bt_probability(score_a, score_b, temperature)
    return (rng.random(p.shape) < p).astype(np.int8)
