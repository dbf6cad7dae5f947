"""Online deployment on DarkRoom (#20): the context starts empty and fills with the agent's own steps.

I-PRL: at each step the policy proposes two actions (a query strategy, :func:`propose`), the teacher labels
them (any :mod:`~icprl.tasks.teachers` labeller, on A* at the step's time-to-go as in pretraining, eq. 3),
the agent takes the preferred one (the first on a tie or a skip) and the step ``(s, a, a', y, s')`` joins
its context. Without a query left (:class:`Budget`) the agent acts greedily and adds nothing. DPT (the
reward-context baseline): the agent samples its action and the step ``(s, a, r, s')`` joins the context.

The context carries over across the episodes of a task as a window of its most recent ``max_context``
steps (the model's learned positions, 0..H-1 in pretraining): once full, the window **slides** and is
encoded again at every step, positions renumbered from 0, so the model never sees a position it was not
trained on. After each steered episode an evaluation episode acts greedily on the context as it stands,
with no query and nothing added.

Batched: every task's episodes step together (one row per task); every row asks at the same steps, so
the context length is the same across rows (a skipped pair's step is masked, as offline).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from icprl.datasets.loader import ContextBatch, kept_steps
from icprl.models.policy import DiscretePolicy
from icprl.models.transformer import full_visible
from icprl.tasks import darkroom as dr
from icprl.tasks import teachers

STRATEGIES = ("sample2", "top2", "policy_vs_uniform", "context_bootstrap")
"""Which pair the agent asks about: ``sample2`` two draws of the policy without replacement; ``top2`` its
two most likely actions; ``policy_vs_uniform`` one draw of the policy against a uniform other action
(exploration); ``context_bootstrap`` the model's own uncertainty: the greedy action under
``BOOTSTRAP_MASKS`` random halves of the context, the pair the two most voted (the runner-up by mean
probability where every half agrees)."""
BOOTSTRAP_MASKS = 8


@dataclass(frozen=True)
class Budget:
    """Queries the teacher answers: at most ``per_episode`` in each episode (its first steps) and
    ``total`` over the deployment; None: no limit."""

    per_episode: int | None = None
    total: int | None = None

    def __post_init__(self) -> None:
        for name in ("per_episode", "total"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"query budget {name} must be >= 0 or None, got {v}")

    def allows(self, step: int, used: int) -> bool:
        """Whether step ``step`` (0-based, within its episode) may ask, ``used`` queries asked so far."""
        return (self.per_episode is None or step < self.per_episode) and (self.total is None or used < self.total)


def propose(
    logits: torch.Tensor, strategy: str, gen: torch.Generator, boot_logits: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Two distinct actions ``(B,)`` each to ask about, from the policy's ``logits`` ``(B, A)`` (and, for
    ``context_bootstrap``, ``boot_logits`` ``(M, B, A)`` under M context subsamples)."""
    probs = torch.softmax(logits.float(), -1)
    b, n = probs.shape
    if strategy == "top2":
        top = torch.topk(logits.float(), 2, dim=-1).indices
        return top[:, 0], top[:, 1]
    if strategy == "sample2":
        pair = torch.multinomial(probs, 2, replacement=False, generator=gen)
        return pair[:, 0], pair[:, 1]
    if strategy == "policy_vs_uniform":
        a = torch.multinomial(probs, 1, generator=gen)[:, 0]
        other = torch.randint(n - 1, (b,), generator=gen)
        return a, other + (other >= a).long()  # uniform over the actions other than a
    if strategy == "context_bootstrap":
        if boot_logits is None:
            raise ValueError("context_bootstrap needs the logits under the context subsamples (boot_logits)")
        votes = torch.nn.functional.one_hot(boot_logits.argmax(-1), n).sum(0).float()  # (B, A)
        mean_p = torch.softmax(boot_logits.float(), -1).mean(0)  # (B, A), < 1: breaks ties between votes
        top = torch.topk(votes + mean_p, 2, dim=-1).indices
        return top[:, 0], top[:, 1]
    raise ValueError(f"query strategy {strategy!r}: choose from {list(STRATEGIES)}")


class OnlineResult(NamedTuple):
    steered: np.ndarray
    """``(N, K)`` true return of each episode the agent acted in while asking (DPT: while learning)."""
    evaluation: np.ndarray
    """``(N, K)`` true return of the greedy, query-free episode after each steered one."""
    queries: np.ndarray
    """``(K,)`` queries asked per row by the end of each episode (cumulative; the same for every row)."""
    context: ContextBatch
    """The context window at the end (its ``query_*`` fields empty)."""


class _Window:
    """The agent's context: its most recent ``size`` steps, per row (numpy, appended step by step)."""

    def __init__(self, n: int, size: int, kind: str):
        self.size, self.kind = size, kind
        self.cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "a", "b", "label", "r")}
        self.n = n

    def append(self, **cols: np.ndarray) -> None:
        for k, v in cols.items():
            self.cols[k].append(np.asarray(v))
            del self.cols[k][: -self.size]  # the window slides

    def batch(self, device: torch.device) -> ContextBatch:
        c = len(self.cols["obs"])
        get = lambda k, dt: torch.as_tensor(  # noqa: E731
            np.stack(self.cols[k], 1) if c else np.zeros((self.n, 0) + ((2,) if "obs" in k else ()), dt), device=device
        ).to(getattr(torch, dt))
        empty = torch.zeros(self.n, 0, 2, dtype=torch.int64, device=device)
        obs, nxt = get("obs", "int64"), get("next_obs", "int64")
        if self.kind == "iprl":
            a, b, y = get("a", "int64"), get("b", "int64"), get("label", "float32")
            return ContextBatch(obs, nxt, empty, empty[..., 0], action_a=a, action_b=b, label=y)
        return ContextBatch(obs, nxt, empty, empty[..., 0], action=get("a", "int64"), reward=get("r", "float32"))


def _logits(policy: DiscretePolicy, ctx: ContextBatch, states: np.ndarray, device: torch.device,
            keep_extra: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """The policy's logits ``(B, A)`` at ``states`` given the whole context (its kept steps)."""
    tokens = policy.context_tokens(ctx)
    keep = kept_steps(ctx.label)
    if keep_extra is not None:
        keep = keep_extra if keep is None else keep & keep_extra
    q = torch.as_tensor(states, dtype=torch.float32, device=device)[:, None, :]
    return policy(tokens, q, full_visible(1, tokens.shape[1], device), keep)[:, 0].float().cpu()


@torch.no_grad()
def deploy_online(
    policy: DiscretePolicy,
    goals: np.ndarray,
    episodes: int,
    start: str,
    strategy: str = "sample2",
    budget: Budget = Budget(),
    teacher: teachers.Teacher = teachers.PAPER,
    seed: int = 0,
    temperature: float = 1.0,
    scale: teachers.Scale | None = None,
    device: torch.device | str = "cpu",
) -> OnlineResult:
    """Deploy ``policy`` online on every goal of ``goals`` ``(N, 2)`` for ``episodes`` episodes (module doc).
    An I-PRL policy asks its teacher by ``strategy`` within ``budget``; a DPT policy sees its own rewards."""
    if strategy not in STRATEGIES:
        raise ValueError(f"query strategy {strategy!r}: choose from {list(STRATEGIES)}")
    if episodes < 1:
        raise ValueError(f"online deployment needs at least 1 episode, got {episodes}")
    dev = torch.device(device)
    policy = policy.to(dev).eval()
    size, horizon, kind = policy.spec.grid_size, policy.spec.horizon, policy.spec.context_kind
    n = len(goals)
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    window = _Window(n, policy.net.max_context, kind)
    steered, evaluation = np.zeros((n, episodes)), np.zeros((n, episodes))
    asked, used = np.zeros(episodes, np.int64), 0
    rows = np.arange(n)
    for k in range(episodes):
        s = dr.start_states(n, size, start, rng)
        for h in range(horizon):
            ctx = window.batch(dev)
            logits = _logits(policy, ctx, s, dev)
            if kind == "dpt":
                a = torch.multinomial(torch.softmax(logits, -1), 1, generator=gen)[:, 0].numpy()
                nxt = dr.step_states(s, a, size)
                r = dr.rewards(nxt, goals)
                window.append(obs=s, next_obs=nxt, a=a, r=r)
            elif budget.allows(h, used):
                boot = None
                if strategy == "context_bootstrap":
                    c = ctx.obs.shape[1]
                    masks = torch.rand(BOOTSTRAP_MASKS, n, c, generator=gen) < 0.5
                    boot = torch.stack([_logits(policy, ctx, s, dev, m.to(dev)) for m in masks])
                pa, pb = (x.numpy() for x in propose(logits, strategy, gen, boot))
                adv = dr.optimal_advantage(s, goals, horizon - h, size)
                y = teachers.labels(teacher, adv[rows, pa], adv[rows, pb], rng, temperature, scale)
                nxt = dr.step_states(s, teachers.executed(y, pa, pb), size)
                r = dr.rewards(nxt, goals)
                window.append(obs=s, next_obs=nxt, a=pa, b=pb, label=y)
                used += 1
            else:  # no query left: greedy, nothing added
                nxt = dr.step_states(s, logits.argmax(-1).numpy(), size)
                r = dr.rewards(nxt, goals)
            steered[:, k] += r
            s = nxt
        asked[k] = used
        evaluation[:, k] = rollout(policy, window.batch(dev), goals, start, True, rng, device=dev).rewards.sum(1)
    return OnlineResult(steered, evaluation, asked, window.batch(dev))


class Episode(NamedTuple):
    """One episode per row: cells ``(N, H, 2)`` float, actions ``(N, H)`` long, next cells, rewards ``(N, H)``."""

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    rewards: np.ndarray


@torch.no_grad()
def rollout(
    policy: Any, context: Any, goals: np.ndarray, start: str, greedy: bool, rng: np.random.Generator,
    gen: torch.Generator | None = None, device: torch.device | str = "cpu",
) -> Episode:  # fmt: skip
    """One episode per goal acting on a fixed ``context`` (encoded once, as offline; an empty one is the
    query token alone; skipped pairs left out), greedy or sampling from ``gen``: the online loops'
    evaluation episodes and T-PRL's steered ones."""
    size, horizon = policy.spec.grid_size, policy.spec.horizon
    n, dev = len(goals), torch.device(device)
    tokens = policy.context_tokens(context)
    keep = kept_steps(context.label) if isinstance(context, ContextBatch) else None  # a T-PRL pair: no step mask
    cache = policy.encode_context(tokens, keep) if tokens.shape[1] else None
    env = dr.VecDarkRoom(goals, size)
    env.reset(dr.start_states(n, size, start, rng))
    obs, acts, rewards = np.zeros((n, horizon, 2), np.float32), np.zeros((n, horizon), np.int64), np.zeros((n, horizon))
    for h in range(horizon):
        s = env.states
        q = torch.as_tensor(s, dtype=torch.float32, device=dev)[:, None, :]
        if cache is None:
            logits = policy(tokens, q, full_visible(1, 0, dev))[:, 0].float().cpu()
        else:
            logits = policy.logits_cached(cache, q, keep)[:, 0].float().cpu()
        a = logits.argmax(-1) if greedy else torch.multinomial(torch.softmax(logits, -1), 1, generator=gen)[:, 0]
        obs[:, h], acts[:, h] = s, a.numpy()
        rewards[:, h] = env.step(a.numpy())
    nxt = np.concatenate([obs[:, 1:], env.states[:, None].astype(np.float32)], 1)
    return Episode(torch.from_numpy(obs), torch.from_numpy(acts), torch.from_numpy(nxt), rewards)
