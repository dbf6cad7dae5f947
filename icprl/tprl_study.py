"""The DarkRoom T-PRL study (section 6.2; appendices F, H, J; Algorithm 2).

Data: pairs of rollouts of a calibrated mixture, labelled by Bradley-Terry on their returns.
ICRG, one fit per seed, in three stages each with early stopping on the validation tasks:
  1. the in-context reward estimator R_psi(s, a | D^T) by eq. 10;
  2. every pretraining trajectory labelled with R_psi, then DIT's Q and V transformers fitted to the
     labelled in-trajectory returns-to-go (eq. 12);
  3. the DIT policy by advantage-weighted likelihood (eqs. 13-14) on reward-labelled contexts.
Deployment (Algorithm 2): R_psi, conditioned on the test pair, labels a behavior trajectory of the
test task; the DIT policy acts on that reward-augmented context. DP²T conditions on the pair itself
and is trained on query states with optimal actions.

**Every conditioning context is another pair (or trajectory) of the same task than the one scored.**
Eq. 10 written literally scores a pair with R_psi conditioned on that same pair: the estimator can
then satisfy it by recognising which context trajectory a query step came from (the label leaks, as
ICPO's leave-one-out mask did in I-PRL), which says nothing about rewards. Deployment labels a
*different* trajectory than the pair it conditions on, so training does the same.
"""

from __future__ import annotations

import copy
import tempfile
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from icprl import deploy, estimate, plots, storage, study
from icprl.config import QUALITIES, ExperimentConfig, config_hash, to_dict
from icprl.data import build, io, schema
from icprl.data import tprl as tdata
from icprl.data.loader import ContextBatch, select_rows, to_device
from icprl.envs import darkroom as dr
from icprl.models import transformer as tfm
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.models.tprl import Codec, GridCodec, PairPolicy, RewardEstimator, ValueNet
from icprl.objectives import icrg
from icprl.objectives.dpt import dpt_loss
from icprl.stats import Summary, mean_ci95

ENV, SETTING, STUDY = "darkroom", "tprl", "darkroom_tprl"
Progress = Callable[[str], None]


class Traj(NamedTuple):
    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


class PairBatch(NamedTuple):
    """Rows of the ``tprl`` table. ``reward_*`` are the true rewards: metrics only, never model input."""

    obs_1: torch.Tensor
    action_1: torch.Tensor
    next_obs_1: torch.Tensor
    obs_2: torch.Tensor
    action_2: torch.Tensor
    next_obs_2: torch.Tensor
    obs_3: torch.Tensor
    action_3: torch.Tensor
    next_obs_3: torch.Tensor
    label: torch.Tensor
    query_obs: torch.Tensor
    query_action: torch.Tensor
    reward_1: torch.Tensor
    reward_2: torch.Tensor
    reward_3: torch.Tensor

    def __len__(self) -> int:
        return self.obs_1.shape[0]

    def select(self, idx: Any) -> PairBatch:
        """Rows ``idx`` (what :func:`icprl.deploy.deploy_offline` asks of its contexts)."""
        return select_rows(self, idx)

    def to(self, device: torch.device) -> PairBatch:
        return to_device(self, device)

    def traj(self, k: int) -> Traj:
        return Traj(getattr(self, f"obs_{k}"), getattr(self, f"action_{k}"), getattr(self, f"next_obs_{k}"))

    def ordered(self) -> tuple[Traj, Traj]:
        """(preferred, non-preferred) trajectory of every pair."""
        y = self.label.bool()
        t1, t2 = self.traj(1), self.traj(2)
        pick = lambda a, b: torch.where(y.view(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
        return Traj(*map(pick, t1, t2)), Traj(*map(pick, t2, t1))


class Meta(NamedTuple):
    task_id: np.ndarray
    quality: np.ndarray
    partner: np.ndarray
    """Index of another row of the same task (the next one, cyclically): the conditioning context."""
    context_return: np.ndarray


# -------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class TPRLPlan:
    digest: str
    base: build.DatasetPlan
    shards: tuple[tdata.TPRLShard, ...]
    data_fields: dict[str, Any]

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        """The I-PRL manifest's split, goals and calibration, plus the T-PRL data settings."""
        m = self.base.manifest(row_counts, seconds)
        m.update(hash=self.digest, study=STUDY, tprl=self.data_fields)
        return m


def plan(cfg: ExperimentConfig) -> tuple[TPRLPlan, Callable[[tdata.TPRLShard], Any]]:
    base = build.plan(cfg.env, cfg.data)  # the split and the calibrated mixtures of the I-PRL study
    t = cfg.tprl
    ps = tuple(c.p for c in base.calibration)
    shards = []
    for s_i, (split, ids) in enumerate(base.splits.items()):
        for c_i, chunk in enumerate(np.array_split(np.asarray(ids), min(cfg.data.n_shards, len(ids)))):
            shards.append(
                tdata.TPRLShard(
                    split,
                    tuple(int(i) for i in chunk),
                    tuple((int(g[0]), int(g[1])) for g in base.goals[chunk]),
                    QUALITIES,
                    ps,
                    t.eval_pairs_per_task if split == "test" else t.pairs_per_task,
                    (cfg.data.seed, 7, s_i, c_i),
                )
            )
    data_fields = {
        "pairs": t.pairs_per_task,
        "eval_pairs": t.eval_pairs_per_task,
        "bt": t.bt_temperature,
        "queries": t.queries_per_context,
        "table": tdata.TABLE,
        "schema_version": schema.SCHEMA_VERSION,
    }
    digest = config_hash(cfg.env, cfg.data, data_fields)
    p = TPRLPlan(digest, base, tuple(shards), data_fields)
    e = cfg.env

    def make(shard: tdata.TPRLShard) -> Any:
        return tdata.generate(shard, e.horizon, e.size, e.start, t.bt_temperature, t.queries_per_context)

    return p, make


def same_task_partners(task_id: np.ndarray) -> np.ndarray:
    """For each row, the next row of the same task (cyclically; itself when it is its task's only
    row): the pair that conditions R_psi and DIT when this row is scored."""
    partner = np.empty(len(task_id), np.int64)
    for t in np.unique(task_id):
        rows = np.flatnonzero(task_id == t)
        partner[rows] = np.roll(rows, -1) if len(rows) > 1 else rows
    return partner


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


def reward_summaries(evals: dict[tuple[str, int], Any], seeds: Any, algos: Any) -> dict[str, Summary]:
    """ICRG's reward-estimator metrics on held-out pairs, mean and 95% CI over seeds (empty without ICRG)."""
    if "icrg" not in algos:
        return {}
    return {
        k: mean_ci95(np.array([evals[("icrg", s)]["metrics"][k] for s in seeds]))
        for k in ("pref_accuracy", "pref_accuracy_all", "reward_pearson", "reward_pearson_dit")
    }


def load(path: Path, split: str) -> tuple[PairBatch, Meta]:
    manifest = io.read_manifest(path)
    expected = tdata.tprl_schema(manifest["env"]["horizon"], manifest["tprl"]["queries"])
    tab = io.read_table(path, tdata.TABLE, split, expected=expected)
    order = np.lexsort((schema.column_numpy(tab, "context_idx"), schema.column_numpy(tab, "task_id")))
    tab = tab.take(order)
    col = lambda n, dt=torch.float32: torch.from_numpy(np.array(schema.column_numpy(tab, n))).to(dt)  # noqa: E731
    fields = {}
    for name in PairBatch._fields:
        fields[name] = col(name, torch.long if name.startswith(("action", "query_action")) else torch.float32)
    batch = PairBatch(**fields)
    task_id = schema.column_numpy(tab, "task_id").astype(np.int64)
    partner = same_task_partners(task_id)
    ret = (schema.column_numpy(tab, "return_1") + schema.column_numpy(tab, "return_2")) / 2
    return batch, Meta(task_id, schema.column_numpy(tab, "quality").astype(str), partner, ret.astype(np.float64))


# ------------------------------------------------------------------------------ ICRG, three stages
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
    ``partner[i]``."""
    pos, neg = b.ordered()
    idx = torch.as_tensor(partner, device=b.obs_1.device)
    tgt = slice(None) if rows is None else rows.to(b.obs_1.device)
    return RewardData(
        pos.obs[idx], pos.action[idx], pos.next_obs[idx], neg.obs[idx], neg.action[idx], neg.next_obs[idx],
        pos.obs[tgt], pos.action[tgt], neg.obs[tgt], neg.action[tgt],
    )  # fmt: skip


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


@torch.no_grad()
def estimate_rewards(core: RewardEstimator, ctx: PairBatch, target: Traj, chunk: int = 128) -> torch.Tensor:
    """R_psi(s, a | ctx pair) at every step of ``target`` ``(B, H)``; row i of ctx conditions row i."""
    core.eval()
    out = []
    for lo in range(0, len(target), chunk):
        s = slice(lo, lo + chunk)
        pos, neg = select_rows(ctx, s).ordered()
        tokens = core.context_tokens(tuple(pos), tuple(neg))
        out.append(core(tokens, target.obs[s], target.action[s]))
    return torch.cat(out)


@torch.no_grad()
def pair_gauge(core: RewardEstimator, ctx: PairBatch, chunk: int = 128) -> torch.Tensor:
    """``(B, 1)``: R_psi's mean over the steps of each conditioning pair's own two trajectories.

    Eq. 10 fixes R_psi(. | D^T) only up to a constant per context D^T (it scores differences of sums
    of equal length), and the trained estimator's offset does drift from context to context (std
    0.15 per trajectory on the laptop validation pairs, about the size of the goal/non-goal gap).
    DIT's returns-to-go sum those rewards, so that offset becomes noise in every value target.
    Subtracting this mean fixes the constant the same way in pretraining and at deployment (the
    test pair is at hand there too)."""
    pos, neg = ctx.ordered()
    return torch.cat([estimate_rewards(core, ctx, pos, chunk), estimate_rewards(core, ctx, neg, chunk)], 1).mean(
        1, keepdim=True
    )


def label_rewards(core: RewardEstimator, ctx: PairBatch, targets: tuple[Traj, ...], gauge: str) -> list[torch.Tensor]:
    """The rewards ICRG hands to DIT (training labels and Algorithm 2's deployment labels): for each
    of ``targets``, R_psi conditioned on row i of ``ctx`` at every step of its row i, minus
    :func:`pair_gauge` (computed once per context) when ``gauge == "pair"`` (``"none"``: as R_psi
    gives them)."""
    if gauge not in ("pair", "none"):
        raise ValueError(f"reward_gauge must be 'pair' or 'none', got {gauge!r}")
    offset = pair_gauge(core, ctx) if gauge == "pair" else 0.0
    return [estimate_rewards(core, ctx, t) - offset for t in targets]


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


def value_data(b: PairBatch, partner: np.ndarray, rhat: dict[int, torch.Tensor], discount: float) -> ValueData:
    """For each row and trajectory k in (1, 2): context = the partner row's trajectory k."""
    idx = torch.as_tensor(partner, device=b.obs_1.device)
    parts = []
    for k in (1, 2):
        t = b.traj(k)
        parts.append(
            ValueData(
                t.obs[idx], t.action[idx], t.next_obs[idx], rhat[k][idx], t.obs, t.action,
                icrg.returns_to_go(rhat[k], discount), torch.zeros_like(rhat[k]),
            )
        )  # fmt: skip
    return ValueData(*(torch.cat(x) for x in zip(*parts, strict=True)))


class QV(nn.Module):
    def __init__(self, codec: Codec, horizon: int, cfg):
        super().__init__()
        self.q = ValueNet(codec, horizon, cfg, with_action=True)
        self.v = ValueNet(codec, horizon, cfg, with_action=False)

    def forward(self, d: ValueData) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.q.context_tokens(d.c_obs, d.c_action, d.c_next, d.c_reward)
        return self.q(tokens, d.t_obs, d.t_action), self.v(tokens, d.t_obs, d.t_action)


@torch.no_grad()
def advantages(qv: QV, d: ValueData, chunk: int = 256) -> torch.Tensor:
    qv.eval()
    out = []
    for lo in range(0, len(d), chunk):
        q, v = qv(select_rows(d, slice(lo, lo + chunk)))
        out.append(q - v)
    return torch.cat(out)


@dataclass(frozen=True)
class Domain:
    """What ICRG and DP²T need to know of an environment (DarkRoom here, Meta-World in
    :mod:`icprl.mw_tprl_study`); everything else about the T-PRL pipeline is shared."""

    study: str
    horizon: int
    t: Any
    """The study's T-PRL settings (``model``, ``train``, ``discount``, ``eta``, ``weight_clip``)."""
    load: Callable[[Path, str], tuple[PairBatch, Any]]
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


def darkroom_domain(cfg: ExperimentConfig) -> Domain:
    t = cfg.tprl
    size, horizon = cfg.env.size, cfg.env.horizon

    def policy(_: PairBatch | None) -> nn.Module:
        return DiscretePolicy(PolicySpec("dpt", size, dr.N_ACTIONS, horizon), t.model)

    def loss(policy: nn.Module, core: nn.Module, d: ValueData, w: torch.Tensor) -> torch.Tensor:
        ctx = ContextBatch(d.c_obs, d.c_next, d.t_obs, d.t_action, action=d.c_action, reward=d.c_reward)
        tokens = core.context_tokens(ctx)
        logits = policy(tokens, d.t_obs, tfm.full_visible(d.t_obs.shape[1], tokens.shape[1], tokens.device))
        return icrg.weighted_nll(logits, d.t_action, w)

    return Domain(
        STUDY, horizon, t, load, lambda _: GridCodec(size, dr.N_ACTIONS), policy, loss, dpt_loss, {"size": size}
    )


def dataset_domain(cfg: ExperimentConfig, dataset: Path) -> Domain:
    """The study's Domain (the same signature as every T-PRL study module's; DarkRoom needs no
    dimensions from the dataset)."""
    return darkroom_domain(cfg)


def train_icrg(
    dom: Domain, cfg: ExperimentConfig, seed: int, dataset: Path, device: torch.device, report: Callable, rank: int = 0
) -> dict[str, Any]:
    """The three ICRG stages; one checkpoint with the reward estimator, Q/V and the DIT policy."""
    from icprl import train

    t0 = time.perf_counter()
    t = dom.t
    tr_b, tr_m = dom.load(dataset, "train")
    va_b, va_m = dom.load(dataset, "val")
    codec = dom.codec(tr_b)
    tr_b, va_b = to_device(tr_b, device), to_device(va_b, device)
    torch.manual_seed(seed)

    def staged(stage: str) -> Callable:
        def rep(metrics: dict[str, float], ckpt: Any) -> None:
            report({**metrics, "stage": stage} if "val_loss" in metrics else metrics, ckpt)

        return rep

    reward = RewardEstimator(codec, dom.horizon, t.model).to(device)
    va_reward = reward_data(va_b, va_m.partner)  # validation: fixed partners, the same every time
    if t.resample_contexts:
        draw = PartnerSampler(tr_m.task_id, seed * 1000 + 7 + rank)
        tr_reward: Any = Rows(torch.arange(len(tr_b)))

        def r_loss(m: nn.Module, d: Any, training: bool) -> torch.Tensor:
            d = reward_data(tr_b, draw(d.row), d.row) if isinstance(d, Rows) else d
            return reward_loss(m, reward, d)
    else:
        tr_reward = reward_data(tr_b, tr_m.partner)
        r_loss = lambda m, d, _: reward_loss(m, reward, d)  # noqa: E731
    r_state, r_sum, r_hist = train.fit_module(
        reward, r_loss, tr_reward, va_reward, t.train, seed, device, staged("reward"), rank
    )
    labelled = {}
    for name, b, m in (("train", tr_b, tr_m), ("val", va_b, va_m)):
        ctx = select_rows(b, torch.as_tensor(m.partner))
        rhat = dict(zip((1, 2), label_rewards(reward, ctx, (b.traj(1), b.traj(2)), t.reward_gauge), strict=True))
        labelled[name] = value_data(b, m.partner, rhat, t.discount)
    qv = QV(copy.deepcopy(codec), dom.horizon, t.model).to(device)

    def qv_loss(model: nn.Module, d: ValueData, _: bool) -> torch.Tensor:
        return icrg.value_loss(*model(d), d.t_return)

    v_state, v_sum, v_hist = train.fit_module(
        qv, qv_loss, labelled["train"], labelled["val"], t.train, seed + 1, device, staged("values"), rank
    )
    for name in labelled:
        d = labelled[name]
        labelled[name] = ValueData(*d[:-1], advantages(qv, d))  # (NamedTuple._replace trips on our __len__)
    policy = dom.dit_policy(tr_b).to(device)

    def pol_loss(m: nn.Module, d: ValueData, _: bool) -> torch.Tensor:
        return dom.dit_loss(m, policy, d, icrg.dit_weights(d.t_adv, t.eta, t.weight_clip))

    p_state, p_sum, p_hist = train.fit_module(
        policy, pol_loss, labelled["train"], labelled["val"], t.train, seed + 2, device, staged("policy"), rank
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
        "steps": int(r_sum["steps"] + v_sum["steps"] + p_sum["steps"]),
        "history": [{**h, "stage_index": float(i)} for i, hs in enumerate((r_hist, v_hist, p_hist)) for h in hs],
        "seconds": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------ DP²T
class DeployablePair(nn.Module):
    """PairPolicy behind the interface the deployment loops expect (a context's tokens, then cached
    queries)."""

    def __init__(self, core: PairPolicy):
        super().__init__()
        self.core = core
        if core.codec.discrete:
            assert isinstance(core.codec, GridCodec)
            self.spec = PolicySpec("iprl", core.codec.size, core.codec.n_actions, core.horizon)
        self.act_dim = core.codec.action_dim

    def context_tokens(self, c: PairBatch) -> torch.Tensor:
        return self.core.context_tokens(
            (c.obs_1, c.action_1, c.next_obs_1), (c.obs_2, c.action_2, c.next_obs_2), c.label
        )

    def forward(
        self, tokens: torch.Tensor, query_obs: torch.Tensor, visible: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.core(tokens, query_obs)

    def encode_context(self, tokens):
        return self.core.encode_context(tokens)

    def logits_cached(self, cache, query_obs):
        return self.core.logits_cached(cache, query_obs)

    mean_cached = logits_cached


def dp2t_problem(dom: Domain, algo: str, dataset: Path, device: torch.device):
    from icprl.train import Problem

    if algo != "dp2t":
        raise ValueError(f"T-PRL trains dp2t or icrg, not {algo!r}")
    data = {s: dom.load(dataset, s)[0] for s in ("train", "val")}
    core = DeployablePair(PairPolicy(dom.codec(data["train"]), dom.horizon, dom.t.model)).to(device)

    def loss(policy: nn.Module, c: PairBatch, _: bool) -> torch.Tensor:
        return dom.dp2t_loss(policy(core.context_tokens(c), c.query_obs), c.query_action)

    data = {s: to_device(b, device) for s, b in data.items()}
    return Problem(dom.study, core, {"algo": "dp2t", **dom.spec}, data["train"], data["val"], loss, dom.t.train)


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


def load_checkpoint_models(ckpt: dict[str, Any]) -> dict[str, nn.Module]:
    from icprl.config import from_dict

    return load_models(darkroom_domain(from_dict(ExperimentConfig, ckpt["config"])), ckpt)


# ------------------------------------------------------------------------------------- evaluation
def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else float("nan")


def preference_metrics(
    reward: RewardEstimator, b: PairBatch, m: Any, labels: torch.Tensor | None = None
) -> dict[str, float]:
    """R_psi conditioned on each held-out pair, scoring every *other* pair of the same task:
    ``pref_accuracy`` over pairs with unequal true returns (ties carry no preference), and with
    ties counted (``pref_accuracy_all``, ties scored against their BT label); ``reward_pearson``
    between the estimated rewards of the behavior trajectory (centred per context: eq. 10 fixes
    rewards up to a constant) and the true rewards; ``reward_pearson_dit`` between the rewards DIT is
    handed (``labels``: the behavior trajectories' :func:`label_rewards`, not centred, as the policy
    sees them; default R_psi's own) and the true ones, across all held-out contexts."""
    correct, correct_all, n, n_all = 0, 0, 0, 0
    for t in np.unique(m.task_id):
        rows = np.flatnonzero(m.task_id == t)
        for c in rows:
            others = torch.as_tensor(rows[rows != c])
            if len(others) == 0:
                continue
            ctx = select_rows(b, torch.full((len(others),), int(c)))
            tgt = select_rows(b, others)
            r1 = estimate_rewards(reward, ctx, tgt.traj(1)).sum(1)
            r2 = estimate_rewards(reward, ctx, tgt.traj(2)).sum(1)
            pred = (r1 > r2).long()
            true1, true2 = tgt.reward_1.sum(1), tgt.reward_2.sum(1)
            strict = true1 != true2
            correct += int((pred[strict] == (true1 > true2)[strict].long()).sum())
            n += int(strict.sum())
            correct_all += int((pred == tgt.label.long()).sum())
            n_all += len(others)
    rhat = estimate_rewards(reward, b, b.traj(3)) if labels is None else labels
    # centring per context removes any gauge, so this is R_psi's own correlation either way
    centred = (rhat - rhat.mean(1, keepdim=True)).flatten().cpu().numpy()
    true = b.reward_3.flatten().cpu().numpy()
    given = rhat.flatten().cpu().numpy()
    out = {
        "pref_accuracy": correct / max(n, 1),
        "pref_accuracy_all": correct_all / max(n_all, 1),
        "pref_pairs": float(n),
        "reward_pearson": _pearson(centred, true),
        "reward_pearson_dit": _pearson(given, true),
    }
    if bool(((b.reward_3 == 0) | (b.reward_3 == 1)).all()):  # sparse goal rewards (DarkRoom)
        on_goal = b.reward_3 > 0
        out["reward_hat_goal"] = float(rhat[on_goal].mean()) if on_goal.any() else float("nan")
        out["reward_hat_other"] = float(rhat[~on_goal].mean())
    return out


def bayes_reference(dataset: Path, cfg: ExperimentConfig) -> tuple[float, int]:
    """``pref_accuracy`` of the Bayes-optimal in-context estimator on the held-out pairs
    (:mod:`icprl.tprl_bound`) and the number of pairs it scored: the ceiling for R_psi's."""
    from icprl import tprl_bound

    b, m = load(dataset, "test")
    calibration = io.read_manifest(dataset)["calibration"]
    n = lambda x: x.numpy()  # noqa: E731
    post = tprl_bound.goal_posterior(
        (n(b.obs_1), n(b.obs_2)), (n(b.action_1), n(b.action_2)), (n(b.next_obs_1), n(b.next_obs_2)), n(b.label),
        [calibration[q]["p"] for q in QUALITIES], cfg.env.size, cfg.tprl.bt_temperature,
    )  # fmt: skip
    r1, r2 = (tprl_bound.goal_returns(n(x), cfg.env.size) for x in (b.next_obs_1, b.next_obs_2))
    return tprl_bound.bayes_pref_accuracy(post, r1, r2, n(b.reward_1.sum(1)), n(b.reward_2.sum(1)), m.task_id)


def evaluate_checkpoint(
    checkpoint: str | Path, dataset: str | Path, cfg: ExperimentConfig, seed: int
) -> dict[str, Any]:
    from icprl import train

    ckpt = torch.load(storage.local(checkpoint) / train.CHECKPOINT_FILE, map_location="cpu", weights_only=False)
    models = load_checkpoint_models(ckpt)
    b, m = load(dataset, "test")
    goals = np.asarray(io.read_manifest(dataset)["goals"], dtype=np.int64)[m.task_id]
    t0 = time.perf_counter()
    extra: dict[str, float] = {}
    if ckpt["algo"] == "dp2t":
        policy, contexts = models["policy"], b
    else:
        reward = models["reward"]
        # Algorithm 2: label the behavior trajectory (with the gauge the policy was trained with)
        (rhat,) = label_rewards(reward, b, (b.traj(3),), ckpt["config"]["tprl"]["reward_gauge"])
        extra = preference_metrics(reward, b, m, rhat)  # type: ignore[arg-type]
        policy = models["policy"]
        contexts = ContextBatch(b.obs_3, b.next_obs_3, b.query_obs, b.query_action, action=b.action_3, reward=rhat)
    returns = deploy.deploy_offline(
        policy, contexts, goals, cfg.eval.episodes_per_context, cfg.env.start, cfg.eval.action_selection,  # type: ignore[arg-type]
        seed=30_000 + seed,
    )  # fmt: skip
    return {
        "returns": returns,
        "task_id": m.task_id,
        "quality": m.quality,
        "context_return": m.context_return,
        "seconds": time.perf_counter() - t0,
        "episodes": returns.size,
        "metrics": extra,
    }


# ------------------------------------------------------------------------------------------ study
@dataclass(frozen=True)
class TPRLResult:
    rows: tuple[study.Row, ...]
    reward_metrics: dict[str, Summary]
    parent_run_id: str
    dataset: Path
    seconds: float
    pref_accuracy_bayes: float = float("nan")
    """The Bayes-optimal in-context estimator's ``pref_accuracy`` on the same held-out pairs."""


def steps(
    cfg: ExperimentConfig, progress: Progress = print, resume: bool = False, tags: dict[str, str] | None = None
) -> Generator[Any, Any, TPRLResult]:
    """The study as a generator: data, then it yields its ``TrialBatch`` and receives the trials'
    checkpoints and evaluations, then logs to MLflow and returns its result."""
    from icprl import distributed

    t0 = time.perf_counter()
    stamp = lambda: f"[{time.perf_counter() - t0:6.0f}s]"  # noqa: E731
    t = cfg.tprl
    device = distributed.resolve_device(t.train.device)
    root = storage.root(cfg.storage)
    progress(
        f"{stamp()} tprl data: {t.pairs_per_task} pairs per pretraining task, "
        f"{t.eval_pairs_per_task} per held-out task and quality"
    )
    p, make = plan(cfg)
    dataset = distributed.build_study_table(root, tdata.TABLE, p, make)
    manifest = io.read_manifest(dataset)
    progress(f"{stamp()} tprl data: {dataset} ({manifest['row_counts']} rows)")
    jobs = [(a, s) for a in t.algos for s in cfg.seeds]
    tag = config_hash(cfg.env, cfg.data, cfg.tprl, list(cfg.seeds))
    run_name = lambda job: f"{ENV}-{SETTING}-{job[0]}-s{job[1]}-{tag}"  # noqa: E731
    checkpoints, evals = yield distributed.TrialBatch(
        to_dict(cfg), jobs, dataset, device, STUDY, t.train,
        lambda job, ck: distributed.evaluate(evaluate_checkpoint, ck, dataset, cfg, job[1]),
        run_name, progress, resume,
    )  # fmt: skip
    behavior, optimum = study.reference_returns(manifest, cfg)
    rows, per_seed = study._summarise(cfg, evals, behavior, optimum, algos=t.algos, setting=SETTING)
    reward_metrics = reward_summaries(evals, cfg.seeds, t.algos)
    # after the trials, not before: the driver computes it while nothing waits on it
    bound, bound_pairs = bayes_reference(dataset, cfg)
    progress(f"{stamp()} tprl: Bayes-optimal in-context pref_accuracy {bound:.3f} on {bound_pairs} held-out pairs")
    out = Path(tempfile.mkdtemp(prefix="icprl-tprl-"))
    extra_eval = {job: e["metrics"] for job, e in evals.items()}
    figures = []
    if reward_metrics:
        figures.append(
            plots.reward_estimates(
                out / "reward_estimates.png",
                f"DarkRoom T-PRL: R_psi on held-out behavior trajectories ({cfg.preset})",
                {s: evals[("icrg", s)]["metrics"] for s in cfg.seeds},
            )
        )
    parent = study._log(
        cfg, rows, per_seed, checkpoints, evals, manifest, behavior, optimum, out, dataset,
        time.perf_counter() - t0, tags or {}, setting=SETTING, algos=t.algos, eval_extra=extra_eval,
        parent_metrics={**{f"{k}_mean": v.mean for k, v in reward_metrics.items()}, "pref_accuracy_bayes": bound},
        load_ckpt=lambda ck: torch.load(Path(ck) / "policy.pt", map_location="cpu", weights_only=False),
        figures=figures,
    )  # fmt: skip
    return TPRLResult(tuple(rows), reward_metrics, parent, dataset, time.perf_counter() - t0, bound)


def cost(cfg: ExperimentConfig) -> estimate.StudyCost:
    """The study's work, for the sweep's time estimate (:mod:`icprl.estimate`)."""
    t = cfg.tprl
    episodes = cfg.env.n_test_tasks * t.eval_pairs_per_task * len(QUALITIES) * cfg.eval.episodes_per_context
    trials = estimate.tprl_trials(
        t.algos, cfg.seeds, t.model, t.train, cfg.env.horizon, t.queries_per_context, 3 + episodes / 400
    )
    return estimate.StudyCost(5 + (cfg.env.n_tasks * t.pairs_per_task) / 2000, (), 0, trials, 10)
