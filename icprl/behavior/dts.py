"""Double Thompson Sampling for dueling bandits (Wu & Liu, 2016), usable on its own.

``select_pair()`` follows the paper's Algorithm 1: RUCB-style confidence bounds on the pairwise
preference probabilities, the Copeland candidate set from the upper bounds, a first arm by Thompson
sampling (Beta posteriors) restricted to the candidates, and a second arm by Thompson sampling
against the first among the arms whose lower bound against it is at most 1/2.

Offline use (the paper's protocol, appendix K.1): ``update`` with the first h comparisons of a
context, then ``select_pair``.
"""

from __future__ import annotations

import numpy as np


class DoubleThompsonSampling:
    def __init__(self, n_arms: int, alpha: float = 0.51, seed: int | None = None):
        if n_arms < 2:
            raise ValueError(f"need at least 2 arms, got {n_arms}")
        if alpha <= 0.5:
            raise ValueError(f"alpha must exceed 0.5 (Wu & Liu's condition), got {alpha}")
        self.n_arms, self.alpha = n_arms, alpha
        self.rng = np.random.default_rng(seed)
        self.wins = np.zeros((n_arms, n_arms))
        """``wins[i, j]``: times arm i beat arm j."""
        self.t = 0
        """Comparisons observed so far."""
        self._off = ~np.eye(n_arms, dtype=bool)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(U, L) ``(K, K)``: ``p_ij +- sqrt(alpha log t / n_ij)``; 1 and 0 where unseen; 1/2 on the diagonal."""
        n = self.wins + self.wins.T
        seen = n > 0
        safe = np.where(seen, n, 1.0)
        p = self.wins / safe
        c = np.sqrt(self.alpha * np.log(max(self.t, 1)) / safe)
        upper = np.where(seen, p + c, 1.0)
        lower = np.where(seen, p - c, 0.0)
        np.fill_diagonal(upper, 0.5)
        np.fill_diagonal(lower, 0.5)
        return upper, lower

    def candidates(self) -> np.ndarray:
        """Arms whose upper Copeland score ``#{j != i: U_ij > 1/2} / (K - 1)`` is maximal."""
        upper, _ = self.bounds()
        score = ((upper > 0.5) & self._off).sum(1)
        return np.flatnonzero(score == score.max())

    def select_pair(self) -> tuple[int, int]:
        k = self.n_arms
        _, lower = self.bounds()
        cand = self.candidates()
        # first arm: one Beta sample per unordered pair, theta_ji = 1 - theta_ij
        theta = self.rng.beta(self.wins + 1, self.wins.T + 1)
        theta = np.triu(theta, 1) + np.tril(1 - theta.T, -1)
        beats = ((theta > 0.5) & self._off).sum(1)[cand]
        first = int(self.rng.choice(cand[beats == beats.max()]))
        # second arm: Thompson sample of P(i beats first) among arms not surely beaten by first
        theta2 = self.rng.beta(self.wins[:, first] + 1, self.wins[first, :] + 1)
        theta2[first] = 0.5
        eligible = np.flatnonzero(lower[:, first] <= 0.5)
        best = theta2[eligible].max()
        second = int(self.rng.choice(eligible[theta2[eligible] == best]))
        assert 0 <= first < k and 0 <= second < k
        return first, second

    def update(self, first: int, second: int, first_won: float) -> None:
        """Record one comparison (a comparison of an arm with itself carries no information). ``first_won``
        is 1 / 0, or a teacher's tie 0.5 (half a win each); a comparison the teacher skipped (NaN) is
        not recorded."""
        self.t += 1
        y = float(first_won)
        if first != second and not np.isnan(y):
            self.wins[first, second] += y
            self.wins[second, first] += 1.0 - y
