"""The Stable-Baselines3 SAC settings of the Meta-World experts (``metaworld.sac``; re-exported by :mod:`.schema`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from icprl.config.common import NEUTRAL


@dataclass(frozen=True)
class SACConfig:
    """Stable-Baselines3 SAC for the per-task Meta-World experts (SB3 defaults unless stated).

    Width, batch, learning rate and warm-up are not SB3's defaults ([256, 256], 256, 3e-4, 100): on
    reach-v3 here the defaults first succeeded at about 40k steps at 76-88 steps/s, these at 4-8k
    at 97-109 steps/s (docs/results.md, "SAC experts for Meta-World reach")."""

    max_steps: int = 150_000
    """Environment steps at most (the ``paper`` preset: 1000 episodes of 150 steps)."""
    eval_every: int = 1000
    """Evaluate the policy and snapshot the actor every this many steps (after ``dense_eval_until``)."""
    dense_eval_every: int = 500
    """... and every this many steps up to ``dense_eval_until``: the low-quality snapshots (20 % of the
    converged return) lie in the first few thousand steps."""
    dense_eval_until: int = 5000
    eval_episodes: int = 10
    """Stochastic episodes per evaluation: a snapshot's return is their mean (contexts sample the
    behavior policies), and the converged return is the mean of the last three evaluations."""
    converge_patience: int = 0
    """0: train for ``max_steps``. Otherwise stop once the evaluated return has not improved by more
    than ``converge_tol`` (relative) for this many evaluations in a row *and* each had a success rate
    of at least ``converge_success``."""
    converge_tol: float = 0.02
    converge_success: float = 0.9
    converge_min_steps: int = 0
    """No convergence before this many steps: reach's success comes well before its return's plateau
    (one task succeeded at 10k steps with return 880 and plateaued at 1350 from 16k)."""
    best_window: int = 3
    """A run with a convergence criterion (``converge_patience`` > 0) that reaches ``max_steps``
    without meeting it keeps the networks at the end of its best window of this many evaluations in a
    row (the highest mean success, then the highest mean return) instead of its last: SAC on reach can
    succeed and then drift a few cm off the goal (docs/results.md, "best window"). The converged
    return is that window's mean, and the behavior snapshots come from before its end. 0: keep the
    last. Runs without a criterion (``converge_patience`` = 0, a fixed budget) keep their last."""
    learning_rate: float = 1e-3
    final_learning_rate: float = field(default=0.0, metadata={NEUTRAL: True})
    """0: a constant ``learning_rate``. Otherwise the learning rate falls linearly from
    ``learning_rate`` at step 0 to this at ``max_steps`` (set for each training chunk, between
    evaluations), so that a run that has found the goal drifts less off it."""
    batch_size: int = 128
    buffer_size: int = 1_000_000
    learning_starts: int = 1500
    """Uniform random actions for this many steps before the first update (10 episodes of 150)."""
    net_arch: tuple[int, ...] = (128, 128)
    train_freq: int = 1
    """Environment steps between updates (SB3's ``train_freq``; ``gradient_steps`` updates each)."""
    gradient_steps: int = 1
    fused_adam: bool = True
    """Adam's fused kernel for the actor and critic: 7.8 ms per SAC step on a CPU core instead of 9.0
    (the same update up to rounding)."""
    refine_every: int = 100
    """Where the return jumped past a snapshot's target between two evaluations, branch training from
    the evaluation before the jump and evaluate every this many steps until it passes the target
    (reach's return can climb from 40 % to 90 % of the converged return within 500 steps). 0: off."""
    refine_tol: float = 0.05
    """... for snapshots further than this (a fraction of the converged return) from their target."""
    seed: int = 0
    retries: int = field(default=0, metadata={NEUTRAL: True})
    """A run whose kept networks succeed less than ``converge_success`` of the time (the mean of its
    last, or best, window) is trained again from scratch with the next seed (``seed + 1``, ...), up to
    this many times; the expert is the attempt with the highest success, then return. Attempt 0 is the
    expert of the same settings without retries, so turning this on reuses every cached expert and
    trains only the retries. SAC from scratch (the baseline) is always attempt 0."""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """SB3's device. Small MLPs at batch 128 run faster on a CPU core than on a GPU; ``auto`` takes CUDA."""
    gpus_per_expert: float = 0.0
    """Ray GPU share of each expert actor (set with ``device: cuda`` on GPU nodes)."""
    max_actors: int = 0
    """Expert actors alive at once; 0 = one per CPU of the cluster now (a local Ray: its cores)."""

    def problem(self, prefix: str = "sac.") -> str | None:
        """The first setting an expert cannot train with, as one line naming ``prefix + field``, or None
        (the CLI asks before Ray starts; ``train_expert`` before it trains)."""
        for key in ("eval_every", "dense_eval_every", "eval_episodes"):
            if getattr(self, key) < 1:
                return f"{prefix}{key} = {getattr(self, key)}: must be >= 1"
        if not 0 <= self.final_learning_rate <= self.learning_rate:
            return (
                f"{prefix}final_learning_rate = {self.final_learning_rate}: must be 0 (off) or in "
                f"(0, {prefix}learning_rate = {self.learning_rate}]"
            )
        if self.best_window < 0:
            return f"{prefix}best_window = {self.best_window}: must be >= 0"
        if self.retries < 0:
            return f"{prefix}retries = {self.retries}: must be >= 0"
        if self.refine_every < 0 or self.refine_tol < 0:
            return f"{prefix}refine_every = {self.refine_every}, refine_tol = {self.refine_tol}: must be >= 0"
        if self.refine_every and self.buffer_size < self.max_steps:
            return (
                f"{prefix}buffer_size = {self.buffer_size} is below max_steps = {self.max_steps}: snapshot "
                f"refinement rewinds the replay buffer, which must never wrap (set {prefix}refine_every=0)"
            )
        return None
