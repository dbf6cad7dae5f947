"""Meta-World reach context datasets (appendix F), one Parquet table ``mw``, one row per context.

Every context is one episode of ``horizon`` steps. At each step two actions are drawn from SAC
checkpoints (pretraining: the 20 % and the 80 % one; deployment at quality q: both from checkpoint q),
labelled by Bradley-Terry on the converged critic's advantage A*, and the environment steps with the
preferred one. The same row holds the I-PRL view (the pair and its label), the DPT view (the action
taken and its true reward) and DPT/DP²T's query states (from another trajectory of the same task)
labelled with the converged expert's deterministic action. Held-out rows also carry the return of
an episode of the plain checkpoint (the behavior policy the context quality names).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from icprl.behavior.sac_experts import Expert
from icprl.config import MetaWorldConfig
from icprl.data import schema
from icprl.data.labels import bt_probability
from icprl.envs import metaworld_reach as mw

TABLE = "mw"
PRETRAIN = "mixed"
"""The ``quality`` of pretraining contexts (pairs from two checkpoints)."""


def mw_schema(horizon: int, n_queries: int, obs_dim: int, act_dim: int, task_dim: int = 6) -> pa.Schema:
    obs_seq = pa.list_(pa.list_(pa.float32(), obs_dim), horizon)
    act_seq = pa.list_(pa.list_(pa.float32(), act_dim), horizon)
    step = lambda t: pa.list_(t, horizon)  # noqa: E731
    return pa.schema(
        [
            pa.field("split", pa.string()),
            pa.field("task_id", pa.int32()),
            pa.field("task", pa.list_(pa.float32(), task_dim)),
            pa.field("context_idx", pa.int32()),
            pa.field("quality", pa.string()),
            pa.field("obs", obs_seq),
            pa.field("next_obs", obs_seq),
            pa.field("action_a", act_seq),
            pa.field("action_b", act_seq),
            pa.field("label", step(pa.int8())),
            pa.field("action", act_seq),
            pa.field("reward", step(pa.float32())),
            pa.field("query_obs", pa.list_(pa.list_(pa.float32(), obs_dim), n_queries)),
            pa.field("query_action", pa.list_(pa.list_(pa.float32(), act_dim), n_queries)),
            pa.field("context_return", pa.float32()),
            pa.field("context_success", pa.float32()),
            pa.field("behavior_return", pa.float32()),
            pa.field("behavior_success", pa.float32()),
        ]
    )


@dataclass(frozen=True)
class MWShard:
    split: str
    task_id: int
    quality: str
    """``mixed`` (pretraining pairs) or a deployment quality (low / medium / high)."""
    fractions: tuple[float, float]
    """The two checkpoints each step's actions come from."""
    n_contexts: int
    seed: tuple[int, ...]


class Rollout:
    """Arrays of N lock-step episodes."""

    def __init__(self, n: int, horizon: int, obs_dim: int, act_dim: int):
        self.obs = np.zeros((n, horizon, obs_dim), np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.first = np.zeros((n, horizon, act_dim), np.float32)
        self.second = np.zeros_like(self.first)
        self.label = np.zeros((n, horizon), np.int8)
        self.action = np.zeros_like(self.first)
        self.reward = np.zeros((n, horizon), np.float32)
        self.success = np.zeros(n, np.float32)


def pair_rollout(
    expert: Expert, envs: list[Any], fractions: tuple[float, float], m: MetaWorldConfig, rng: np.random.Generator
) -> Rollout:
    """I-PRL episodes: a pair per step from the two checkpoints, BT on A*, step with the preferred."""
    n, horizon = len(envs), m.horizon
    obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
    ro = Rollout(n, horizon, obs.shape[1], envs[0].action_space.shape[0])
    for t in range(horizon):
        a, b = expert.sample(fractions[0], obs), expert.sample(fractions[1], obs)
        adv = expert.advantage(np.concatenate([obs, obs]), np.concatenate([a, b]), m.advantage_samples)
        a_wins = rng.random(n) < bt_probability(adv[:n], adv[n:], m.bt_temperature)
        swap = rng.random(n) < 0.5  # which checkpoint's action is listed first carries no information
        ro.first[:, t] = np.where(swap[:, None], b, a)
        ro.second[:, t] = np.where(swap[:, None], a, b)
        ro.label[:, t] = a_wins != swap  # 1: the first-listed action is preferred
        ro.action[:, t] = taken = np.where(a_wins[:, None], a, b)
        ro.obs[:, t] = obs
        obs = _step(envs, taken, ro, t)
        ro.next_obs[:, t] = obs
    return ro


def policy_rollout(
    act: Callable[[np.ndarray], np.ndarray], envs: list[Any], horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and successes ``(N,)`` of lock-step episodes of ``act(obs (N, o)) -> (N, d)``."""
    ro = trajectories(act, envs, horizon)
    return ro.reward.sum(1), ro.success


def trajectories(act: Callable[[np.ndarray], np.ndarray], envs: list[Any], horizon: int) -> Rollout:
    """Lock-step episodes of ``act(obs (N, o)) -> (N, d)``, every step recorded (``action`` = taken;
    ``first`` / ``second`` / ``label`` unused)."""
    n = len(envs)
    obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
    ro = Rollout(n, horizon, obs.shape[1], envs[0].action_space.shape[0])
    for t in range(horizon):
        ro.obs[:, t] = obs
        ro.action[:, t] = a = act(obs)
        obs = _step(envs, a, ro, t)
        ro.next_obs[:, t] = obs
    return ro


def _step(envs: list[Any], actions: np.ndarray, ro: Rollout, t: int) -> np.ndarray:
    out = []
    for i, env in enumerate(envs):
        o, r, _, _, info = env.step(actions[i])
        ro.reward[i, t] = r
        ro.success[i] = max(ro.success[i], float(info.get("success", 0.0)))
        out.append(o)
    return np.stack(out).astype(np.float32)


def shard_table(shard: MWShard, m: MetaWorldConfig, expert_path: str, task: np.ndarray, chunk: int = 32) -> pa.Table:
    """Generate one shard's contexts (pure given the shard's seed and the expert on disk)."""
    torch.manual_seed(int(np.random.SeedSequence(shard.seed).generate_state(1)[0]))
    rng = np.random.default_rng(np.random.SeedSequence(shard.seed))
    expert = Expert.load(expert_path)
    envs = [mw.make_env(m.env_name, task, m.horizon) for _ in range(min(chunk, shard.n_contexts))]
    obs_dim, act_dim = mw.spaces(m.env_name)
    parts: list[dict[str, np.ndarray]] = []
    for lo in range(0, shard.n_contexts, len(envs)):
        k = min(len(envs), shard.n_contexts - lo)
        ro = pair_rollout(expert, envs[:k], shard.fractions, m, rng)
        # query states from another trajectory of the same task (the next context's, cyclically)
        src = np.roll(np.arange(k), -1) if k > 1 else np.zeros(1, np.int64)
        times = rng.integers(0, m.horizon, size=(k, m.queries_per_context))
        query_obs = ro.obs[src[:, None], times]  # (k, Q, o)
        query_action = expert.act(query_obs.reshape(-1, obs_dim)).reshape(k, -1, act_dim)
        if shard.split == "test":
            b_ret, b_succ = policy_rollout(lambda o: expert.sample(shard.fractions[1], o), envs[:k], m.horizon)
        else:
            b_ret, b_succ = np.full(k, np.nan), np.full(k, np.nan)
        parts.append(
            {
                "split": np.array([shard.split] * k, dtype=object),
                "task_id": np.full(k, shard.task_id, np.int32),
                "task": np.repeat(np.asarray(task, np.float32)[None], k, 0),
                "context_idx": np.arange(lo, lo + k, dtype=np.int32),
                "quality": np.array([shard.quality] * k, dtype=object),
                "obs": ro.obs,
                "next_obs": ro.next_obs,
                "action_a": ro.first,
                "action_b": ro.second,
                "label": ro.label,
                "action": ro.action,
                "reward": ro.reward,
                "query_obs": query_obs,
                "query_action": query_action.astype(np.float32),
                "context_return": ro.reward.sum(1),
                "context_success": ro.success,
                "behavior_return": b_ret.astype(np.float32),
                "behavior_success": b_succ.astype(np.float32),
            }
        )
    for e in envs:
        e.close()
    cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return schema.to_arrow(cols, mw_schema(m.horizon, m.queries_per_context, obs_dim, act_dim, len(task)))
