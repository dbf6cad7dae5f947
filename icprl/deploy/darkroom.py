"""Offline deployment (appendix H): the policy conditions on a fixed context from a held-out task and
acts for a whole episode; the metric is the true return, which the policy never sees.

Batched: every (context, episode) pair of every held-out task steps together.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from icprl.behavior import darkroom as beh
from icprl.config import QUALITIES, ExperimentConfig
from icprl.datasets import imported
from icprl.datasets.loader import ContextBatch, kept_steps
from icprl.models.policy import DiscretePolicy
from icprl.tasks import darkroom as dr
from icprl.tasks import registry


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
    dev = torch.device(device)
    per_chunk = max(1, chunk // episodes)  # contexts per chunk; each context's episodes run together
    out = np.zeros((len(contexts), episodes), np.float64)
    for lo in range(0, len(contexts), per_chunk):
        ids = torch.arange(lo, min(lo + per_chunk, len(contexts)))
        part = contexts.select(ids).to(dev)
        tokens = policy.context_tokens(part)  # (c, H, D)
        keep = kept_steps(part.label)  # (c, H) or None: the pairs the teacher skipped are left out
        # the context is fixed: encode each once, then share its keys/values with its episodes
        cache = [
            (k.repeat_interleave(episodes, 0), v.repeat_interleave(episodes, 0))
            for k, v in policy.encode_context(tokens, keep)
        ]
        keep = None if keep is None else keep.repeat_interleave(episodes, 0)
        env = dr.VecDarkRoom(np.repeat(goals[ids.numpy()], episodes, axis=0), size)
        env.reset(dr.start_states(len(ids) * episodes, size, start, rng))
        ret = np.zeros(len(ids) * episodes)
        for _ in range(horizon):
            q = torch.as_tensor(env.states, dtype=torch.float32, device=dev)[:, None, :]  # (b, 1, 2)
            logits = policy.logits_cached(cache, q, keep)[:, 0].float().cpu()  # (b, A)
            if selection == "greedy":
                a = logits.argmax(-1)
            else:
                a = torch.multinomial(torch.softmax(logits, -1), 1, generator=gen)[:, 0]
            ret += env.step(a.numpy())
        out[lo : lo + len(ids)] = ret.reshape(len(ids), episodes)
    return out


def reference_returns(
    manifest: dict[str, Any],
    cfg: ExperimentConfig,
    episodes_per_task: int = 200,
    contexts: Any = None,
    split: str = "test",
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per goal of ``split`` (the held-out ones by default): the calibrated behavior mixture's mean
    return at each quality ``(n_tasks,)`` and the optimal return ``(n_tasks,)``.

    A brought dataset (``--dataset``) has no calibrated mixture to roll out: its behavior line is the
    held-out ``contexts``' own returns (their ``task_id``, ``quality`` and ``context_return``), per quality."""
    goals = np.asarray(manifest["goals"], dtype=np.int64)[manifest["splits"][split]]
    optimum = np.asarray(registry.get(cfg.env.name).optimal_return(goals, cfg.env))
    if imported.is_imported(manifest):
        if contexts is None:
            raise ValueError("a brought dataset's behavior line is its held-out contexts' returns: pass contexts")
        m = contexts
        return imported.context_behavior(m.task_id, m.quality, m.context_return, manifest["splits"][split]), optimum
    behavior: dict[str, np.ndarray] = {}
    for q in QUALITIES:
        p = manifest["calibration"][q]["p"]
        rng = np.random.default_rng(cfg.data.seed + 17)
        g = np.repeat(goals, episodes_per_task, axis=0)
        ro = beh.rollout_mixed(g, np.full(len(g), p), cfg.env.horizon, cfg.env.size, cfg.env.start, rng)
        behavior[q] = ro.rewards.sum(1).reshape(len(goals), episodes_per_task).mean(1)
    return behavior, optimum
