"""The pretraining loop of one policy, as plain Python (Ray Train wraps it in :mod:`icprl.distributed`).

Validation uses held-apart *pretraining* tasks only, with each method's own objective (ICPO never
sees optimal-action labels, not even for early stopping). The best validation state is kept.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, NamedTuple

import torch
from torch import nn

from icprl import storage
from icprl.config import ExperimentConfig, TrainConfig, to_dict
from icprl.data import loader
from icprl.data.loader import ContextBatch, select_rows, to_device
from icprl.envs import registry
from icprl.models import transformer as tfm
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.objectives.dpt import dpt_loss
from icprl.objectives.icpo import icpo_loss

CHECKPOINT_FILE = "policy.pt"
CONTEXT_TABLE: dict[str, Literal["iprl", "dpt"]] = {"dpt": "dpt", "dp2t": "iprl", "icpo": "iprl"}
"""Which dataset table each method pretrains on (DPT: rewards; DP²T and ICPO: preferences)."""

Report = Callable[[dict[str, float], dict[str, Any] | None], None]


class TrainOutcome(NamedTuple):
    checkpoint: dict[str, Any]
    history: list[dict[str, float]]


def policy_spec(cfg: ExperimentConfig, algo: str) -> PolicySpec:
    if algo not in CONTEXT_TABLE:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {sorted(CONTEXT_TABLE)}")
    return PolicySpec(
        context_kind=CONTEXT_TABLE[algo],
        grid_size=cfg.env.size,
        n_actions=registry.get(cfg.env.name).n_actions,
        horizon=cfg.env.horizon,
    )


def objective(
    policy: nn.Module, core: DiscretePolicy, b: ContextBatch, algo: str, cfg: ExperimentConfig, n_icpo_queries: int = 0
) -> torch.Tensor:
    """The method's pretraining loss on a batch (``policy`` may be a DDP wrapper of ``core``).

    ICPO scores the context's own states as queries; ``n_icpo_queries > 0`` scores a random subset of
    that many steps (the same for the whole batch) to save compute, 0 scores every step.
    """
    tokens = core.context_tokens(b)  # (B, H, D)
    horizon = tokens.shape[1]
    if algo in ("dpt", "dp2t"):
        visible = tfm.prefix_visible(b.query_obs.shape[1], horizon, tokens.device)
        return dpt_loss(policy(tokens, b.query_obs, visible), b.query_action)
    if 0 < n_icpo_queries < horizon:
        steps = torch.randperm(horizon)[:n_icpo_queries].sort().values.to(tokens.device)  # (Q,)
    else:
        steps = torch.arange(horizon, device=tokens.device)
    ctx_idx = torch.arange(horizon, device=tokens.device)[None, :]  # (1, H)
    if cfg.train.icpo_query_mask == "leave_one_out":
        visible = ctx_idx != steps[:, None]  # (Q, H): all steps but the query's own
    else:
        visible = ctx_idx < steps[:, None]  # (Q, H): the steps before the query's
    assert b.action_a is not None and b.action_b is not None and b.label is not None
    act_a, act_b, label = b.action_a[:, steps], b.action_b[:, steps], b.label[:, steps]  # (B, Q)
    logp = torch.log_softmax(policy(tokens, b.obs[:, steps], visible), dim=-1)  # (B, Q, A)
    logp_a = logp.gather(-1, act_a[..., None])[..., 0]  # (B, Q)
    logp_b = logp.gather(-1, act_b[..., None])[..., 0]
    return icpo_loss(logp_a, logp_b, label, cfg.train.beta, cfg.train.lam, mask=act_a != act_b)


class Problem(NamedTuple):
    """What a study hands the generic training loop."""

    study: str
    core: nn.Module
    spec: dict[str, Any]
    """Enough to rebuild ``core`` (with the config) in :func:`load_policy`."""
    train_data: Any
    val_data: Any
    loss: Callable[[nn.Module, Any, bool], torch.Tensor]
    """``loss(policy, batch, training)``; ``policy`` may be a DDP wrapper of ``core``."""
    tc: TrainConfig


def darkroom_problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    table = CONTEXT_TABLE[algo]
    spec = policy_spec(cfg, algo)
    core = DiscretePolicy(spec, cfg.model).to(device)

    def loss(policy: nn.Module, b: ContextBatch, training: bool) -> torch.Tensor:
        return objective(policy, core, b, algo, cfg, cfg.train.icpo_queries if training else 0)

    train_data = loader.load(dataset, table, "train")[0].to(device)
    val_data = loader.load(dataset, table, "val")[0].to(device)
    return Problem("darkroom_iprl", core, dataclasses.asdict(spec), train_data, val_data, loss, cfg.train)


def bandit_problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    from icprl import bandit_study as bs
    from icprl.models.bandit import BanditPolicy

    bc = cfg.bandit
    if algo not in ("icpo", "dpt"):
        raise ValueError(f"dueling bandits train icpo or dpt, not {algo!r}")
    core = BanditPolicy(bc.n_arms, bc.horizon, bc.model).to(device)

    def loss(policy: nn.Module, b: Any, training: bool) -> torch.Tensor:
        return bs.objective(policy, core, b, algo, bc.train, bc.dpt_queries, bc.train.icpo_queries if training else 0)

    spec = {"n_arms": bc.n_arms, "horizon": bc.horizon}
    train_data = to_device(bs.load(dataset, "train")[0], device)
    val_data = to_device(bs.load(dataset, "val")[0], device)
    return Problem(bs.STUDY, core, spec, train_data, val_data, loss, bc.train)


def metaworld_problem(cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    from icprl import metaworld_study

    return metaworld_study.problem(cfg, algo, dataset, device)


PROBLEMS: dict[str, Callable[[ExperimentConfig, str, Path, torch.device], Problem]] = {
    "darkroom_iprl": darkroom_problem,
    "dueling_bandit": bandit_problem,
    "metaworld_iprl": metaworld_problem,
    "darkroom_tprl": lambda cfg, algo, dataset, device: _tprl_problem("darkroom_tprl", cfg, algo, dataset, device),
    "metaworld_tprl": lambda cfg, algo, dataset, device: _tprl_problem("metaworld_tprl", cfg, algo, dataset, device),
}


def tprl_domain(study: str, cfg: ExperimentConfig, dataset: Path):
    """The :class:`~icprl.tprl_study.Domain` of a T-PRL study, from its module in the registry."""
    import importlib

    from icprl import studies

    return importlib.import_module(studies.get(study).module).dataset_domain(cfg, dataset)


def _tprl_problem(study: str, cfg: ExperimentConfig, algo: str, dataset: Path, device: torch.device) -> Problem:
    from icprl import tprl_study

    return tprl_study.dp2t_problem(tprl_domain(study, cfg, dataset), algo, dataset, device)


def evaluate_loss(policy: nn.Module, problem: Problem, data: Any, chunk: int = 256) -> float:
    """Mean loss over ``data`` in chunks (every query scored), in eval mode."""
    return _mean_loss(policy, problem.loss, data, chunk)


def fit_module(
    core: nn.Module,
    loss_fn: Callable[[nn.Module, Any, bool], torch.Tensor],
    train_data: Any,
    val_data: Any,
    tc: TrainConfig,
    seed: int,
    device: torch.device,
    report: Report,
    rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, float], list[dict[str, float]]]:
    """AdamW on ``loss_fn`` over random batches of ``train_data`` with early stopping on
    ``val_data``; returns the best state dict, a summary and the validation history."""
    t0 = time.perf_counter()
    policy = wrap(core) if wrap else core
    opt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    gen = torch.Generator().manual_seed(seed * 1000 + rank)
    best_val, best_step, best_state, bad = float("inf"), 0, copy.deepcopy(core.state_dict()), 0
    history: list[dict[str, float]] = []
    running, n_run, step = 0.0, 0, 0
    for step in range(1, tc.max_steps + 1):
        idx = torch.randint(len(train_data), (tc.batch_size,), generator=gen).to(device)
        loss = loss_fn(policy, select_rows(train_data, idx), True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), tc.grad_clip)
        opt.step()
        running, n_run = running + loss.item(), n_run + 1
        if step % tc.eval_every == 0 or step == tc.max_steps:
            val = _mean_loss(policy, loss_fn, val_data)
            row = {
                "step": float(step),
                "train_loss": running / n_run,
                "val_loss": val,
                "samples": float(step * tc.batch_size),
                "seconds": time.perf_counter() - t0,
            }
            history.append(row)
            running, n_run = 0.0, 0
            if val < best_val - 1e-6:
                best_val, best_step, bad = val, step, 0
                best_state = copy.deepcopy(core.state_dict())
            else:
                bad += 1
            report(row, None)
            if bad >= tc.patience:
                break
    core.load_state_dict(best_state)
    summary = {"best_val_loss": best_val, "best_step": float(best_step), "steps": float(step)}
    return {k: v.cpu() for k, v in best_state.items()}, summary, history


@torch.no_grad()
def _mean_loss(
    policy: nn.Module, loss_fn: Callable[[nn.Module, Any, bool], torch.Tensor], data: Any, chunk: int = 256
) -> float:
    policy.eval()
    total, n = 0.0, 0
    for i in range(0, len(data), chunk):
        b = select_rows(data, slice(i, i + chunk))
        total += float(loss_fn(policy, b, False)) * len(b)
        n += len(b)
    policy.train()
    return total / n


def train_policy(
    cfg: ExperimentConfig,
    algo: str,
    seed: int,
    dataset: Path,
    device: torch.device,
    report: Report,
    rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
    study: str = "darkroom_iprl",
) -> TrainOutcome:
    """Pretrain one policy with early stopping on the validation tasks; return the best checkpoint."""
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    from icprl import studies

    if study in studies.REGISTRY and studies.get(study).setting == "tprl" and algo == "icrg":
        from icprl import tprl_study  # three models in sequence (section 6.2)

        ckpt = tprl_study.train_icrg(tprl_domain(study, cfg, dataset), cfg, seed, dataset, device, report, rank)
        report({k: ckpt[k] for k in ("best_val_loss", "best_step", "steps")}, ckpt)
        return TrainOutcome(ckpt, ckpt["history"])
    if study not in PROBLEMS:
        raise ValueError(f"unknown study {study!r}; expected one of {sorted(PROBLEMS)}")
    problem = PROBLEMS[study](cfg, algo, dataset, device)
    state, summary, history = fit_module(
        problem.core, problem.loss, problem.train_data, problem.val_data, problem.tc, seed, device, report, rank, wrap
    )
    ckpt = {
        "state_dict": state,
        "study": problem.study,
        "spec": problem.spec,
        "config": to_dict(cfg),
        "algo": algo,
        "seed": seed,
        **summary,
        "best_step": int(summary["best_step"]),
        "steps": int(summary["steps"]),
        "history": history,
        "seconds": time.perf_counter() - t0,
    }
    report(summary, ckpt)
    return TrainOutcome(ckpt, history)


def save_checkpoint(ckpt: dict[str, Any], directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / CHECKPOINT_FILE
    torch.save(ckpt, path)
    return path


def load_policy(path: Path, device: torch.device | str = "cpu") -> tuple[Any, dict[str, Any]]:
    """A policy and its checkpoint dict (which embeds the full experiment config)."""
    from icprl.config import ModelConfig, from_dict

    path = storage.local(path)  # a checkpoint folder on an object store: this node's copy
    file = path / CHECKPOINT_FILE if path.is_dir() else path
    ckpt = torch.load(file, map_location=device, weights_only=False)
    policy: nn.Module
    if ckpt.get("study") == "dueling_bandit":
        from icprl.models.bandit import BanditPolicy

        policy = BanditPolicy(**ckpt["spec"], cfg=from_dict(ModelConfig, ckpt["config"]["bandit"]["model"]))
    elif ckpt.get("study") == "metaworld_iprl":
        from icprl import metaworld_study

        return metaworld_study.load_checkpoint_policy(ckpt).to(device), ckpt
    else:
        policy = DiscretePolicy(PolicySpec(**ckpt["spec"]), from_dict(ModelConfig, ckpt["config"]["model"]))
    policy.load_state_dict(ckpt["state_dict"])
    return policy.to(device).eval(), ckpt
