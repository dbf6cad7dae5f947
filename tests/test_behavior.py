"""Calibration of the optimal/uniform mixtures to a fraction of the optimal return."""

from __future__ import annotations

import numpy as np

from icprl.behavior import darkroom as beh
from icprl.tasks import darkroom as dr


def test_calibration_hits_targets_by_measurement():
    goals, _ = dr.task_split(10, 100, 20, 0)
    opt = dr.optimal_return(goals, 100, 10, "random").mean()
    ps = []
    for target in (0.2, 0.4, 0.8):
        c = beh.calibrate(goals, target, 100, 10, "random", n_episodes=2000, seed=3)
        assert abs(c.measured_fraction - target) < 0.03, c
        assert c.return_mean / opt == c.measured_fraction
        ps.append(c.p)
    assert 0.0 < ps[0] < ps[1] < ps[2] < 1.0


def test_a_calibration_is_computed_once_per_process_and_keyed_by_every_argument():
    goals, _ = dr.task_split(10, 100, 20, 0)
    first = beh.calibrate(goals, 0.4, 100, 10, "random", n_episodes=200, seed=5)
    assert beh.calibrate(goals.copy(), 0.4, 100, 10, "random", n_episodes=200, seed=5) is first
    assert first == beh._calibrate(goals, 0.4, 100, 10, "random", 200, 5, 14)  # the cache changes nothing
    other = beh.calibrate(goals[:50], 0.4, 100, 10, "random", n_episodes=200, seed=5)
    assert other is not first and beh.calibrate(goals, 0.4, 100, 10, "random", n_episodes=200, seed=6) != first


def test_mixture_extremes():
    goals = np.array([[3, 3], [7, 1]])
    opt = dr.optimal_return(goals, 100, 10, "random").mean()
    assert beh.mixture_return(goals, 1.0, 100, 10, "random", 400, seed=0) == np.float64(
        beh.mixture_return(goals, 1.0, 100, 10, "random", 400, seed=0)
    )
    assert abs(beh.mixture_return(goals, 1.0, 100, 10, "random", 4000, seed=0) - opt) < 1.0
    assert beh.mixture_return(goals, 0.0, 100, 10, "random", 400, seed=0) < 0.1 * opt
