"""A trained Meta-World SAC expert as the datasets and deployments use it (:class:`Expert`): its behavior
snapshots, converged actor and twin critic, loaded from the folder :mod:`.sac_experts` writes, and the
advantage labels A*(s, a) ~ Q(s, a) - E_{a'~pi}[Q(s, a')], Q the minimum of the twin critics
(appendix F)."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icprl.store import io, storage
from icprl.tasks import metaworld_reach as mw

MODEL_FILE, ACTORS_FILE, HISTORY_FILE = "sac_final.zip", "actors.pt", "history.json"
"""An expert folder's converged SB3 model, behavior snapshots' actor weights and evaluation history."""


def critic_advantage(
    q: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    sample: Callable[[torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    actions: torch.Tensor,
    n_samples: int,
) -> torch.Tensor:
    """A(s, a) = Q(s, a) - mean_k Q(s, a'_k), a'_k = ``sample(s)`` drawn ``n_samples`` times.

    ``q(obs (N, o), act (N, d)) -> (N,)``; ``sample(obs (N, o)) -> (N, d)``; returns ``(N,)``.
    """
    if n_samples < 1:
        raise ValueError(f"advantage_samples must be >= 1, got {n_samples}")
    n = obs.shape[0]
    rep = obs.repeat(n_samples, 1)  # (k N, o), sample k of row i at k * N + i
    baseline = q(rep, sample(rep)).reshape(n_samples, n).mean(0)
    return q(obs, actions) - baseline


def _seen(obs: np.ndarray) -> torch.Tensor:
    """What an expert's networks see of ``obs``: the goal hidden, as in its training (the datasets'
    environments record the goal for the ``goal_visible`` ablation)."""
    return torch.from_numpy(mw.hide_goal(obs))


@dataclass
class Expert:
    """A trained expert on CPU: its behavior snapshots, converged actor and twin critic. Every method
    takes observations with or without the goal, and hides it."""

    path: Path
    manifest: dict[str, Any]
    model: Any
    actors: dict[str, Any]

    @classmethod
    def load(cls, path: str | Path) -> Expert:
        path = storage.local(path, last=io.MANIFEST)  # an object-store expert: this node's copy
        manifest = io.read_manifest(path)
        from stable_baselines3 import SAC

        model = SAC.load(path / MODEL_FILE, device="cpu")
        actors = {}
        for frac, state in torch.load(path / ACTORS_FILE, map_location="cpu", weights_only=False).items():
            actor = copy.deepcopy(model.actor)
            actor.load_state_dict(state)
            actors[frac] = actor.eval()
        model.actor.eval()
        model.critic.eval()
        return cls(path, manifest, model, actors)

    def history(self) -> list[dict[str, float]]:
        return json.loads((self.path / HISTORY_FILE).read_text())

    @torch.no_grad()
    def sample(self, fraction: float | str, obs: np.ndarray) -> np.ndarray:
        """Stochastic actions ``(N, d)`` of the behavior snapshot at ``fraction``."""
        key = fraction if isinstance(fraction, str) else f"{fraction:g}"
        if key not in self.actors:
            raise KeyError(f"expert {self.path} has no checkpoint {key!r}; it has {sorted(self.actors)}")
        return self.actors[key](_seen(obs), deterministic=False).numpy()

    @torch.no_grad()
    def sample_converged(self, obs: np.ndarray) -> np.ndarray:
        """Stochastic actions ``(N, d)`` of the converged policy."""
        return self.model.actor(_seen(obs), deterministic=False).numpy()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The converged expert's deterministic actions ``(N, d)`` (DPT's optimal-action labels)."""
        return self.model.actor(_seen(obs), deterministic=True).numpy()

    @torch.no_grad()
    def advantage(self, obs: np.ndarray, actions: np.ndarray, n_samples: int) -> np.ndarray:
        """A*(s, a) from the converged twin critic, the expectation over ``n_samples`` policy actions."""

        def q(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return torch.min(torch.cat(self.model.critic(o, a), dim=1), dim=1).values

        def sample(o: torch.Tensor) -> torch.Tensor:
            return self.model.actor(o, deterministic=False)

        o = _seen(obs)
        return critic_advantage(q, sample, o, torch.as_tensor(actions, dtype=torch.float32), n_samples).numpy()
