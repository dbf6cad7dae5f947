"""DarkRoom (Laskin et al., 2022; DESIGN.md conventions), vectorised, with its closed-form optimum.

A ``size x size`` grid, 5 actions (x+1, x-1, y+1, y-1, stay), moves clipped at the walls. The reward is
1 on every step whose *next* state is the goal (the agent may stay on it), there is no termination,
and episodes last ``horizon`` steps. The goal is hidden: the observation is the (x, y) cell only.

Closed form. With ``k`` steps left and Manhattan distance ``d`` to the goal, the optimal policy walks
to the goal (``max(d, 1)`` steps until the first rewarded arrival, counting a stay on the goal) and
stays there, so ``V*_k(d) = max(0, k + 1 - max(d, 1))`` and
``Q*_k(s, a) = 1[s' = g] + V*_{k-1}(d(s'))``. Moving toward the goal is always optimal.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

N_ACTIONS = 5
ACTIONS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0]], dtype=np.int64)
"""Action index -> (dx, dy)."""


def step_states(states: np.ndarray, actions: np.ndarray, size: int) -> np.ndarray:
    """Next cells ``(N, 2)`` for cells ``(N, 2)`` and action indices ``(N,)``."""
    return np.clip(states + ACTIONS[actions], 0, size - 1)


def rewards(next_states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """1.0 where the next cell is the goal, else 0.0; ``(N,)``."""
    return np.all(next_states == goals, axis=-1).astype(np.float32)


def optimal_value(states: np.ndarray, goals: np.ndarray, steps_left: np.ndarray | int) -> np.ndarray:
    """V*_k(s) with ``k = steps_left`` steps to go; broadcasts over leading dims."""
    d = np.abs(states - goals).sum(-1)
    return np.maximum(0, np.asarray(steps_left) + 1 - np.maximum(d, 1)).astype(np.float64)


def optimal_q(states: np.ndarray, goals: np.ndarray, steps_left: np.ndarray | int, size: int) -> np.ndarray:
    """Q*_k(s, a) for every action: ``(N, 5)`` for ``(N, 2)`` cells, goals ``(N, 2)``, ``k >= 1``."""
    k = np.broadcast_to(np.asarray(steps_left), states.shape[:1])
    nxt = np.clip(states[:, None, :] + ACTIONS[None], 0, size - 1)  # (N, 5, 2)
    r = np.all(nxt == goals[:, None, :], axis=-1).astype(np.float64)  # (N, 5)
    return r + optimal_value(nxt, goals[:, None, :], (k - 1)[:, None])


def optimal_advantage(states: np.ndarray, goals: np.ndarray, steps_left: np.ndarray | int, size: int) -> np.ndarray:
    """A*_k(s, a) = Q*_k(s, a) - V*_k(s), ``(N, 5)``; values lie in {0, -1, -2}."""
    return optimal_q(states, goals, steps_left, size) - optimal_value(states, goals, steps_left)[:, None]


def optimal_action(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """A deterministic optimal action ``(N,)``: close the x gap, then the y gap, then stay."""
    dx = goals[:, 0] - states[:, 0]
    dy = goals[:, 1] - states[:, 1]
    return np.select([dx > 0, dx < 0, dy > 0, dy < 0], [0, 1, 2, 3], default=4).astype(np.int64)


def optimal_return(goals: np.ndarray, horizon: int, size: int, start: str) -> np.ndarray:
    """Expected optimal return per goal ``(G,)`` under the start distribution (exact, no sampling)."""
    if start == "origin":
        return optimal_value(np.zeros_like(goals), goals, horizon)
    cells = all_cells(size)  # (S, 2)
    return optimal_value(cells[None, :, :], goals[:, None, :], horizon).mean(axis=1)


def all_cells(size: int) -> np.ndarray:
    """Every cell ``(size*size, 2)`` in row-major order (x major)."""
    xs, ys = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.int64)


def task_split(size: int, n_tasks: int, n_test: int, split_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed split of distinct goals into (train ``(n_tasks - n_test, 2)``, test ``(n_test, 2)``)."""
    cells = all_cells(size)
    if not 0 < n_test < n_tasks <= len(cells):
        raise ValueError(f"need 0 < n_test_tasks ({n_test}) < n_tasks ({n_tasks}) <= {len(cells)} cells")
    order = np.random.default_rng(split_seed).permutation(len(cells))[:n_tasks]
    goals = cells[order]
    return goals[: n_tasks - n_test], goals[n_tasks - n_test :]


def start_states(n: int, size: int, start: str, rng: np.random.Generator) -> np.ndarray:
    if start == "origin":
        return np.zeros((n, 2), dtype=np.int64)
    if start == "random":
        return rng.integers(0, size, size=(n, 2))
    raise ValueError(f"start must be 'random' or 'origin', got {start!r}")


def one_hot_states(states: np.ndarray, size: int) -> np.ndarray:
    """Model features of cells: one-hot x then one-hot y, ``(..., 2 * size)`` float32."""
    eye = np.eye(size, dtype=np.float32)
    return np.concatenate([eye[states[..., 0]], eye[states[..., 1]]], axis=-1)


def transition_table(size: int) -> np.ndarray:
    """Next flat cell ``x * size + y`` for every (cell, action), flattened: ``(size * size * 5,)``."""
    cells = all_cells(size)  # (S, 2), row-major: flat index = x * size + y
    nxt = step_states(np.repeat(cells, N_ACTIONS, axis=0), np.tile(np.arange(N_ACTIONS), len(cells)), size)
    return (nxt[:, 0] * size + nxt[:, 1]).astype(np.intp)


class VecDarkRoom:
    """N DarkRoom episodes stepped together (deployment and benchmarks).

    Cells are flat indices ``x * size + y``; a step is one gather in a precomputed transition table
    and one comparison with the goals, with no per-episode Python.
    """

    def __init__(self, goals: np.ndarray, size: int):
        self.size = size
        self.table = transition_table(size)
        self.goal = (goals[:, 0] * size + goals[:, 1]).astype(np.intp)  # (N,)
        self.cells = np.zeros(len(goals), np.intp)

    def reset(self, states: np.ndarray) -> None:
        """Start every episode at ``states`` ``(N, 2)``."""
        self.cells = (states[:, 0] * self.size + states[:, 1]).astype(np.intp)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Apply actions ``(N,)``; returns the rewards ``(N,)`` float32."""
        self.cells = self.table[self.cells * N_ACTIONS + actions]
        return (self.cells == self.goal).astype(np.float32)

    @property
    def states(self) -> np.ndarray:
        """Current cells as ``(N, 2)`` (x, y)."""
        return np.stack([self.cells // self.size, self.cells % self.size], axis=-1)


class DarkRoomEnv(gym.Env):
    """Single-episode Gymnasium view of DarkRoom, registered as ``icprl/DarkRoom-v0``.

    ``gymnasium.make("icprl/DarkRoom-v0", goal=(x, y), start="random", horizon=100)``. The reward is
    returned as Gymnasium requires; in ICPRL deployment the policy never sees it.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, goal: tuple[int, int] = (9, 9), start: str = "random", horizon: int = 100, size: int = 10):
        self.size, self.horizon, self.start = size, horizon, start
        self.goal = np.asarray(goal, dtype=np.int64)
        if self.goal.shape != (2,) or not np.all((0 <= self.goal) & (self.goal < size)):
            raise ValueError(f"goal must be a cell (x, y) inside the {size}x{size} grid, got {goal!r}")
        self.observation_space = spaces.Box(0, size - 1, shape=(2,), dtype=np.int64)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._state = np.zeros(2, dtype=np.int64)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = start_states(1, self.size, self.start, self.np_random)[0]
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: int):
        nxt = step_states(self._state[None], np.asarray([action]), self.size)[0]
        reward = float(np.all(nxt == self.goal))
        self._state, self._t = nxt, self._t + 1
        return nxt.copy(), reward, False, self._t >= self.horizon, {}
