"""ICRG (section 6.2; appendices F, J), in three stages each with early stopping on the validation
tasks, and DP²T's problem, for any environment described by a :class:`Domain`:

  1. the in-context reward estimator R_psi(s, a | D^T) by eq. 10;
  2. every pretraining trajectory labelled with R_psi, then DIT's Q and V transformers fitted to the
     labelled in-trajectory returns-to-go (eq. 12);
  3. the DIT policy by advantage-weighted likelihood (eqs. 13-14) on reward-labelled contexts.

**Every conditioning context is another pair (or trajectory) of the same task than the one scored.**
Eq. 10 written literally scores a pair with R_psi conditioned on that same pair: the estimator can
then satisfy it by recognising which context trajectory a query step came from (the label leaks, as
ICPO's leave-one-out mask did in I-PRL), which says nothing about rewards. Deployment labels a
*different* trajectory than the pair it conditions on, so training does the same.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from icprl.config import ExperimentConfig, to_dict
from icprl.datasets.loader import select_rows, to_device
from icprl.datasets.pairs import PairBatch, PartnerRows
from icprl.models.reward_labels import label_rewards
from icprl.models.tprl import Codec, DeployablePair, PairPolicy, RewardEstimator, ValueNet
from icprl.objectives import icrg
from icprl.pretrain import fit as loop
from icprl.pretrain.fit import TIMING_KEYS, Problem, Report, fit_module


class PartnerSampler:
    """Draws, for rows of the training split, a uniformly random *other* row of the same task: a
    fresh conditioning pair for every scored pair of every eq. 10 batch (``resample_contexts``).
    With n pairs per task this gives n (n - 1) (context, scored) combinations per task instead of
    the n of the fixed ``same_task_partners``; rows alone in their task get themselves."""

    def __init__(self, task_id: np.ndarray, seed: int):
        order = np.argsort(task_id, kind="stable")
        _, start, count = np.unique(task_id[order], return_index=True, return_counts=True)
        seg = np.repeat(np.arange(len(start)), count)  # segment of order[j]
        pos = np.empty(len(task_id), np.int64)
        pos[order] = np.arange(len(task_id)) - start[seg]
        first, n = np.empty_like(pos), np.empty_like(pos)
        first[order], n[order] = start[seg], count[seg]
        self.order, self.first, self.pos, self.n = (torch.from_numpy(a) for a in (order, first, pos, n))
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, rows: torch.Tensor) -> torch.Tensor:
        rows = rows.cpu()
        n, pos = self.n[rows], self.pos[rows]
        step = torch.randint(1 << 30, rows.shape, generator=self.gen) % (n - 1).clamp(min=1) + 1
        picked = self.order[self.first[rows] + (pos + step) % n]
        return torch.where(n > 1, picked, rows)


class RewardData(NamedTuple):
    """Eq. 10 examples: a conditioning pair and a scored pair of the same task, each ordered
    (preferred first)."""

    c_pos_obs: torch.Tensor
    c_pos_action: torch.Tensor
    c_pos_next: torch.Tensor
    c_neg_obs: torch.Tensor
    c_neg_action: torch.Tensor
    c_neg_next: torch.Tensor
    t_pos_obs: torch.Tensor
    t_pos_action: torch.Tensor
    t_neg_obs: torch.Tensor
    t_neg_action: torch.Tensor

    def __len__(self) -> int:
        return self.c_pos_obs.shape[0]


def reward_data(b: PairBatch, partner: np.ndarray | torch.Tensor, rows: torch.Tensor | None = None) -> RewardData:
    """Eq. 10 examples scoring ``rows`` of ``b`` (all rows by default), row ``rows[i]`` conditioned on
    ``partner[i]``; only those rows are read (``b``'s fields may be on-disk columns)."""
    cp, cn = b.ordered_rows(torch.as_tensor(partner).cpu())
    tp, tn = b.ordered_rows(slice(None) if rows is None else rows.cpu())
    return RewardData(
        cp.obs, cp.action, cp.next_obs, cn.obs, cn.action, cn.next_obs, tp.obs, tp.action, tn.obs, tn.action
    )


class Rows(NamedTuple):
    """Row indices as a batchable dataset (eq. 10 with a conditioning pair drawn per batch)."""

    row: torch.Tensor

    def __len__(self) -> int:
        return self.row.shape[0]


def reward_loss(model: nn.Module, core: RewardEstimator, d: RewardData) -> torch.Tensor:
    tokens = core.context_tokens(
        (d.c_pos_obs, d.c_pos_action, d.c_pos_next), (d.c_neg_obs, d.c_neg_action, d.c_neg_next)
    )
    h = d.t_pos_obs.shape[1]
    r = model(tokens, torch.cat([d.t_pos_obs, d.t_neg_obs], 1), torch.cat([d.t_pos_action, d.t_neg_action], 1))
    return icrg.pair_reward_loss(r[:, :h], r[:, h:])


class ValueData(NamedTuple):
    """DIT examples: a reward-labelled context trajectory and a target trajectory with its
    returns-to-go (both of the same task; labels from R_psi)."""

    c_obs: torch.Tensor
    c_action: torch.Tensor
    c_next: torch.Tensor
    c_reward: torch.Tensor
    t_obs: torch.Tensor
    t_action: torch.Tensor
    t_return: torch.Tensor
    t_adv: torch.Tensor
    """A = Q - V, filled after stage 2 (zeros before)."""

    def __len__(self) -> int:
        return self.c_obs.shape[0]


class ValueRows:
    """DIT's examples of a split, ``2 n`` of them (trajectory 1 of every pair, then trajectory 2),
    read a batch at a time: example ``k n + i`` targets trajectory k+1 of row i, its context the
    same trajectory of the partner row. Only the (n, H) reward labels, returns-to-go and advantages
    are held in memory; observations and actions stay in ``b`` (tensors or on-disk columns)."""

    def __init__(self, b: PairBatch, partner: np.ndarray, rhat: dict[int, torch.Tensor], discount: float):
        self.b, self.partner, self.rhat = b, torch.as_tensor(partner), rhat
        self.rtg = {k: icrg.returns_to_go(rhat[k], discount) for k in (1, 2)}
        self.t_adv = torch.zeros(2 * len(b), *rhat[1].shape[1:], dtype=rhat[1].dtype)
        """A = Q - V of every example, zeros until :meth:`with_advantages` (after stage 2)."""

    def __len__(self) -> int:
        return 2 * len(self.b)

    def with_advantages(self, adv: torch.Tensor) -> ValueRows:
        """The same examples with ``t_adv`` set (the labels and returns-to-go are shared, not recomputed)."""
        out = copy.copy(self)
        out.t_adv = adv
        return out

    def take(self, idx: torch.Tensor | slice) -> ValueData:
        """The examples ``idx`` as tensors (the fields of :class:`ValueData`, in ``idx``'s order)."""
        n = len(self.b)
        idx = torch.arange(len(self))[idx] if isinstance(idx, slice) else idx.cpu()
        parts, where = [], []
        for k in (1, 2):
            sel = torch.nonzero((idx // n) == (k - 1)).view(-1)
            if not len(sel):
                continue
            rows = idx[sel] - (k - 1) * n
            ctx = self.partner[rows]
            t = self.b.traj(k)
            parts.append(
                ValueData(
                    t.obs[ctx], t.action[ctx], t.next_obs[ctx], self.rhat[k][ctx], t.obs[rows], t.action[rows],
                    self.rtg[k][rows], self.t_adv[idx[sel]],
                )
            )  # fmt: skip
            where.append(sel)
        order = torch.argsort(torch.cat(where))
        return ValueData(*(torch.cat(x)[order] if len(parts) > 1 else x[0] for x in zip(*parts, strict=True)))


class QV(nn.Module):
    def __init__(self, codec: Codec, horizon: int, cfg):
        super().__init__()
        self.q = ValueNet(codec, horizon, cfg, with_action=True)
        self.v = ValueNet(codec, horizon, cfg, with_action=False)

    def forward(self, d: ValueData) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.q.context_tokens(d.c_obs, d.c_action, d.c_next, d.c_reward)
        return self.q(tokens, d.t_obs, d.t_action), self.v(tokens, d.t_obs, d.t_action)


@torch.no_grad()
def advantages(qv: QV, d: ValueRows, chunk: int = 256) -> torch.Tensor:
    """A = Q - V at every example of ``d`` (on the CPU)."""
    qv.eval()
    dev, out = next(qv.parameters()).device, []
    for lo in range(0, len(d), chunk):
        q, v = qv(to_device(select_rows(d, slice(lo, lo + chunk)), dev))
        out.append((q - v).cpu())
    return torch.cat(out)


@dataclass(frozen=True)
class Domain:
    """What ICRG and DP²T need to know of an environment (DarkRoom in :mod:`icprl.studies.darkroom_tprl`, Meta-World in
    :mod:`icprl.studies.metaworld_tprl`); everything else about the T-PRL pipeline is shared."""

    study: str
    horizon: int
    t: Any
    """The study's T-PRL settings (``model``, ``train``, ``discount``, ``eta``, ``weight_clip``)."""
    load: Callable[[Path, str], tuple[PairBatch, Any]]
    """A split's pairs as tensors (deployment)."""
    open: Callable[[Path, str], tuple[PairBatch, Any]]
    """A split's pairs as on-disk columns (pretraining: read a batch at a time)."""
    codec: Callable[[PairBatch | None], Codec]
    """A step codec; given the training pairs it fits its normalisation (no-op for grids)."""
    dit_policy: Callable[[PairBatch | None], nn.Module]
    """DIT's policy over reward-labelled trajectories (DPT-style context tokens)."""
    dit_loss: Callable[[nn.Module, nn.Module, ValueData, torch.Tensor], torch.Tensor]
    """Eq. 14: ``(policy, core, data, weights)`` -> weighted negative log-likelihood."""
    dp2t_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """DP²T: ``(policy output at the queries, optimal actions)`` -> negative log-likelihood."""
    spec: dict[str, Any]
    """Saved in checkpoints (dimensions needed to rebuild the models)."""


def train_icrg(
    dom: Domain, cfg: ExperimentConfig, seed: int, dataset: Path, device: torch.device, report: Callable, rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The three ICRG stages; one checkpoint with the reward estimator, Q/V and the DIT policy."""
    t0 = time.perf_counter()
    t = dom.t
    tc = t.train_of("icrg")  # the three stages' training (``per_algo.icrg`` over ``train``)
    tr_b, tr_m = dom.open(dataset, "train")
    va_b, va_m = dom.open(dataset, "val")
    codec = dom.codec(tr_b)
    torch.manual_seed(seed)

    def staged(stage: str) -> Callable:
        def rep(metrics: dict[str, float], ckpt: Any) -> None:
            report({**metrics, "stage": stage} if "val_loss" in metrics else metrics, ckpt)

        return rep

    reward = RewardEstimator(codec, dom.horizon, t.model).to(device)
    # eq. 10's examples are read a batch of rows at a time: the training pairs with a freshly drawn
    # partner each (``resample_contexts``) or their fixed one, the validation pairs with their fixed one
    draw = PartnerSampler(tr_m.task_id, seed * 1000 + 7 + rank) if t.resample_contexts else None
    tr_partner, va_partner = torch.as_tensor(tr_m.partner), torch.as_tensor(va_m.partner)

    def r_loss(m: nn.Module, d: Rows, training: bool) -> torch.Tensor:
        rows = d.row.cpu()
        if training:
            partner = draw(rows) if draw is not None else tr_partner[rows]
            ex = reward_data(tr_b, partner, rows)
        else:
            ex = reward_data(va_b, va_partner[rows], rows)
        return reward_loss(m, reward, to_device(ex, device))

    r_state, r_sum, r_hist = fit_module(
        reward, r_loss, Rows(torch.arange(len(tr_b))), Rows(torch.arange(len(va_b))), tc, seed, device,
        staged("reward"), rank, wrap,
    )  # fmt: skip
    labelled = {}
    for name, b, m in (("train", tr_b, tr_m), ("val", va_b, va_m)):
        ctx = PartnerRows(b, torch.as_tensor(m.partner))
        rhat = dict(zip((1, 2), label_rewards(reward, ctx, (b.traj(1), b.traj(2)), t.reward_gauge), strict=True))
        labelled[name] = ValueRows(b, m.partner, rhat, t.discount)
    qv = QV(copy.deepcopy(codec), dom.horizon, t.model).to(device)

    def qv_loss(model: nn.Module, d: ValueData, _: bool) -> torch.Tensor:
        return icrg.value_loss(*model(d), d.t_return)

    v_state, v_sum, v_hist = fit_module(
        qv, qv_loss, labelled["train"], labelled["val"], tc, seed + 1, device, staged("values"), rank, wrap
    )
    for name in labelled:
        labelled[name] = labelled[name].with_advantages(advantages(qv, labelled[name]))
    policy = dom.dit_policy(tr_b).to(device)

    def pol_loss(m: nn.Module, d: ValueData, _: bool) -> torch.Tensor:
        return dom.dit_loss(m, policy, d, icrg.dit_weights(d.t_adv, t.eta, t.weight_clip))

    p_state, p_sum, p_hist = fit_module(
        policy, pol_loss, labelled["train"], labelled["val"], tc, seed + 2, device, staged("policy"), rank, wrap
    )
    adv = labelled["train"].t_adv
    return {
        "study": dom.study,
        "algo": "icrg",
        "seed": seed,
        "config": to_dict(cfg),
        "spec": dom.spec,
        "state_dict": {"reward": r_state, "qv": v_state, "policy": p_state},
        "stages": {"reward": r_sum, "values": v_sum, "policy": p_sum},
        "advantage_train": {"mean": float(adv.mean()), "std": float(adv.std()), "max": float(adv.max())},
        "best_val_loss": p_sum["best_val_loss"],
        "best_step": int(p_sum["best_step"]),
        "step_seconds": sum(s["step_seconds"] * s["steps"] for s in (r_sum, v_sum, p_sum))
        / max(1.0, r_sum["steps"] + v_sum["steps"] + p_sum["steps"]),
        "val_seconds": r_sum["val_seconds"] + v_sum["val_seconds"] + p_sum["val_seconds"],
        "val_seconds_full": sum(s["val_seconds_full"] for s in (r_sum, v_sum, p_sum)),
        "steps_seconds_total": sum(s["steps_seconds_total"] for s in (r_sum, v_sum, p_sum)),
        "val_seconds_total": sum(s["val_seconds_total"] for s in (r_sum, v_sum, p_sum)),
        "peak_rss_mb": loop.peak_rss_mb(),
        "bf16": r_sum["bf16"],
        "steps": int(r_sum["steps"] + v_sum["steps"] + p_sum["steps"]),
        "history": [{**h, "stage_index": float(i)} for i, hs in enumerate((r_hist, v_hist, p_hist)) for h in hs],
        "seconds": time.perf_counter() - t0,
    }


def dp2t_problem(dom: Domain, algo: str, dataset: Path, device: torch.device) -> Problem:
    if algo != "dp2t":
        raise ValueError(f"T-PRL trains dp2t or icrg, not {algo!r}")
    data = {s: dom.open(dataset, s)[0] for s in ("train", "val")}
    core = DeployablePair(PairPolicy(dom.codec(data["train"]), dom.horizon, dom.t.model)).to(device)

    def loss(policy: nn.Module, c: PairBatch, _: bool) -> torch.Tensor:
        return dom.dp2t_loss(policy(core.context_tokens(c), c.query_obs), c.query_action)

    spec = {"algo": "dp2t", **dom.spec}
    return Problem(dom.study, core, spec, data["train"], data["val"], loss, dom.t.train_of("dp2t"))


def load_models(dom: Domain, ckpt: dict[str, Any]) -> dict[str, nn.Module]:
    """The deployable models of a T-PRL checkpoint (DP²T: ``policy``; ICRG: ``reward`` and ``policy``);
    normalisation buffers come back with the state dicts."""
    if ckpt["algo"] == "dp2t":
        pol = DeployablePair(PairPolicy(dom.codec(None), dom.horizon, dom.t.model))
        pol.load_state_dict(ckpt["state_dict"])
        return {"policy": pol.eval()}
    reward = RewardEstimator(dom.codec(None), dom.horizon, dom.t.model)
    reward.load_state_dict(ckpt["state_dict"]["reward"])
    policy = dom.dit_policy(None)
    policy.load_state_dict(ckpt["state_dict"]["policy"])
    return {"reward": reward.eval(), "policy": policy.eval()}


def fit(
    dom: Domain, cfg: Any, algo: str, seed: int, dataset: Path, device: torch.device, report: Report, rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One T-PRL fit: ICRG's three models in sequence, or DP²T through the generic loop."""
    if algo == "icrg":
        torch.manual_seed(seed)
        ckpt = train_icrg(dom, cfg, seed, dataset, device, report, rank, wrap)
        keys = ("best_val_loss", "best_step", "steps", "step_seconds", "peak_rss_mb", "bf16", *TIMING_KEYS)
        report({k: ckpt[k] for k in keys}, ckpt)
        return ckpt
    return loop.train(lambda: dp2t_problem(dom, algo, dataset, device), cfg, algo, seed, device, report, rank, wrap)
