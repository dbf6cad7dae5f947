"""Offline deployment (appendix H): the policy conditions on a fixed context from a held-out task and
acts for a whole episode; the metric is the true return, which the policy never sees.

Batched: every (context, episode) pair of every held-out task steps together.
"""

from __future__ import annotations

import numpy as np
import torch

from icprl.data.loader import ContextBatch
from icprl.envs import darkroom as dr
from icprl.models.policy import DiscretePolicy


@torch.no_grad()
def deploy_offline(
    policy: DiscretePolicy,
    contexts: ContextBatch,
    goals: np.ndarray,
    episodes: int,
    start: str,
    selection: str,
    seed: int,
    device: torch.device | str = "cpu",
    chunk: int = 1024,
) -> np.ndarray:
    """True returns ``(N, episodes)`` for N contexts with goals ``(N, 2)``."""
    if goals.shape != (len(contexts), 2):
        raise ValueError(f"goals {goals.shape} must be (contexts, 2) = ({len(contexts)}, 2)")
    policy = policy.to(device).eval()
    size, horizon = policy.spec.grid_size, policy.spec.horizon
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    rows = np.repeat(np.arange(len(contexts)), episodes)  # (B,) context of each episode
    out = np.zeros(len(rows), np.float64)
    for lo in range(0, len(rows), chunk):
        sel = rows[lo : lo + chunk]
        tokens = policy.context_tokens(contexts.select(torch.from_numpy(sel)).to(torch.device(device)))
        g = goals[sel]
        s = dr.start_states(len(sel), size, start, rng)
        cache = policy.encode_context(tokens)  # the context is fixed: encode it once
        ret = np.zeros(len(sel))
        for _ in range(horizon):
            q = torch.as_tensor(s, dtype=torch.float32, device=tokens.device)[:, None, :]  # (b, 1, 2)
            logits = policy.logits_cached(cache, q)[:, 0].float().cpu()  # (b, A)
            if selection == "greedy":
                a = logits.argmax(-1)
            else:
                a = torch.multinomial(torch.softmax(logits, -1), 1, generator=gen)[:, 0]
            s = dr.step_states(s, a.numpy(), size)
            ret += dr.rewards(s, g)
        out[lo : lo + chunk] = ret
    return out.reshape(len(contexts), episodes)
