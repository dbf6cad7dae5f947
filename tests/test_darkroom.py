"""DarkRoom: the closed-form optimum against brute-force dynamic programming, and the env contracts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import icprl.tasks  # noqa: F401  (registers icprl/DarkRoom-v0)
from icprl.tasks import darkroom as dr


def brute_force_q(size: int, goal: tuple[int, int], horizon: int) -> np.ndarray:
    """Q[k, x, y, a] with k steps to go, by backward induction over explicit transitions."""
    q = np.zeros((horizon + 1, size, size, dr.N_ACTIONS))
    v = np.zeros((horizon + 1, size, size))
    for k in range(1, horizon + 1):
        for x in range(size):
            for y in range(size):
                for a, (dx, dy) in enumerate(dr.ACTIONS):
                    nx, ny = min(max(x + dx, 0), size - 1), min(max(y + dy, 0), size - 1)
                    q[k, x, y, a] = float((nx, ny) == goal) + v[k - 1, nx, ny]
                v[k, x, y] = q[k, x, y].max()
    return q


@pytest.mark.parametrize("size,horizon", [(3, 7), (4, 9), (5, 4)])
def test_closed_form_matches_dynamic_programming(size, horizon):
    cells = dr.all_cells(size)
    for goal in map(tuple, cells):
        q = brute_force_q(size, goal, horizon)
        goals = np.tile(np.asarray(goal), (len(cells), 1))
        for k in range(1, horizon + 1):
            want_q = q[k, cells[:, 0], cells[:, 1]]  # (S, 5)
            np.testing.assert_allclose(dr.optimal_q(cells, goals, k, size), want_q)
            np.testing.assert_allclose(dr.optimal_value(cells, goals, k), want_q.max(1))
            adv = dr.optimal_advantage(cells, goals, k, size)
            np.testing.assert_allclose(adv, want_q - want_q.max(1, keepdims=True))
            # the deterministic optimal action attains the maximum at every time-to-go
            a = dr.optimal_action(cells, goals)
            np.testing.assert_allclose(adv[np.arange(len(cells)), a], 0.0)


def test_advantage_values_and_optimal_return():
    size = 10
    cells = dr.all_cells(size)
    goals = np.tile([4, 6], (len(cells), 1))
    adv = dr.optimal_advantage(cells, goals, 100, size)
    assert set(np.unique(adv)) <= {0.0, -1.0, -2.0}
    # optimal return from a random start = mean over cells of 101 - max(d, 1)
    d = np.abs(cells - [4, 6]).sum(1)
    assert dr.optimal_return(np.array([[4, 6]]), 100, size, "random")[0] == pytest.approx(
        np.mean(101 - np.maximum(d, 1))
    )
    assert dr.optimal_return(np.array([[4, 6]]), 100, size, "origin")[0] == 101 - 10


def test_task_split_is_fixed_and_disjoint():
    a_train, a_test = dr.task_split(10, 100, 20, split_seed=0)
    b_train, b_test = dr.task_split(10, 100, 20, split_seed=0)
    np.testing.assert_array_equal(a_test, b_test)
    assert len(a_train) == 80 and len(a_test) == 20
    assert not {tuple(g) for g in a_train} & {tuple(g) for g in a_test}
    with pytest.raises(ValueError, match="n_test_tasks"):
        dr.task_split(10, 100, 100, 0)


def test_gymnasium_env_matches_vectorised_dynamics():
    env = gym.make("icprl/DarkRoom-v0", goal=(2, 3), start="origin", horizon=12)
    obs, _ = env.reset(seed=0)
    assert tuple(obs) == (0, 0)
    rng = np.random.default_rng(0)
    total, s = 0.0, np.zeros((1, 2), np.int64)
    for t in range(12):
        a = int(rng.integers(5))
        obs, r, terminated, truncated, _ = env.step(a)
        s = dr.step_states(s, np.array([a]), 10)
        np.testing.assert_array_equal(obs, s[0])
        assert r == dr.rewards(s, np.array([[2, 3]]))[0]
        assert not terminated and truncated == (t == 11)
        total += r
    env2 = gym.make("icprl/DarkRoom-v0", goal=(5, 5), start="random", horizon=100)
    starts = {tuple(env2.reset(seed=i)[0]) for i in range(30)}
    assert len(starts) > 5
    with pytest.raises(ValueError, match="goal"):
        gym.make("icprl/DarkRoom-v0", goal=(10, 0))


def test_optimal_policy_achieves_closed_form_return():
    rng = np.random.default_rng(1)
    goals = rng.integers(0, 10, size=(500, 2))
    s = dr.start_states(500, 10, "random", rng)
    v = dr.optimal_value(s, goals, 100)
    ret = np.zeros(500)
    for _ in range(100):
        s = dr.step_states(s, dr.optimal_action(s, goals), 10)
        ret += dr.rewards(s, goals)
    np.testing.assert_allclose(ret, v)


def test_vec_darkroom_matches_reference_dynamics():
    rng = np.random.default_rng(3)
    goals = rng.integers(0, 10, (300, 2))
    s = rng.integers(0, 10, (300, 2))
    env = dr.VecDarkRoom(goals, 10)
    env.reset(s)
    for _ in range(50):
        a = rng.integers(0, 5, 300)
        r = env.step(a)
        s = dr.step_states(s, a, 10)
        np.testing.assert_array_equal(env.states, s)
        np.testing.assert_array_equal(r, dr.rewards(s, goals))
