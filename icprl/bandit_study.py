"""The dueling-bandit study (appendix K.1): ICPO (and a DPT oracle) pretrained on uniform comparison
contexts, deployed offline on held-out problems from uniform, Dirichlet and DTS contexts, against
Double Thompson Sampling fed the same comparisons. Metric: weak regret at every h = 1..H.
"""

from __future__ import annotations

import csv
import json
import tempfile
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import ray
import torch
from torch import nn

from icprl import estimate, plots, storage
from icprl.baselines.dts import DoubleThompsonSampling
from icprl.config import BanditConfig, ExperimentConfig, TrainConfig, config_hash, flatten, to_dict
from icprl.data import bandit as bdata
from icprl.data import io, schema
from icprl.envs import dueling_bandit as db
from icprl.models.bandit import BanditPolicy
from icprl.objectives.dpt import dpt_loss
from icprl.objectives.icpo import icpo_loss
from icprl.stats import mean_ci95
from icprl.tracking import Tracker

ENV, SETTING, STUDY = "dueling_bandit", "iprl", "dueling_bandit"
REPORT_STEPS = (10, 50, 100, 200)
Progress = Callable[[str], None]


class BanditBatch(NamedTuple):
    """Comparison contexts: arms ``(B, H)`` long, labels ``(B, H)`` float, optimal arm ``(B,)``."""

    first: torch.Tensor
    second: torch.Tensor
    label: torch.Tensor
    optimal_arm: torch.Tensor

    def __len__(self) -> int:
        return self.first.shape[0]


# -------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class BanditPlan:
    digest: str
    cfg: BanditConfig
    phi: np.ndarray
    thetas: np.ndarray
    """Every problem's theta ``(n_train + n_val + n_test, d)``; ids index it."""
    splits: dict[str, list[int]]
    shards: tuple[bdata.BanditShard, ...]

    def table(self, shard: bdata.BanditShard) -> Any:
        return bdata.shard_table(shard, self.thetas, self.phi, self.cfg.horizon, self.cfg.dts_alpha)

    def manifest(self, row_counts: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "hash": self.digest,
            "study": STUDY,
            "bandit": to_dict(self.cfg),
            "seeds": {"feature": self.cfg.feature_seed, "problem": self.cfg.problem_seed, "data": self.cfg.data_seed},
            "splits": self.splits,
            "row_counts": row_counts,
            "phi": self.phi.tolist(),
            "generation_seconds": round(seconds, 2),
        }


def plan(cfg: BanditConfig) -> BanditPlan:
    phi = db.arm_features(cfg.n_arms, cfg.dim, cfg.feature_seed)
    pre = db.problems(cfg.n_train + cfg.n_val, cfg.dim, cfg.problem_seed, stream=0)
    held = db.problems(cfg.n_test, cfg.dim, cfg.problem_seed, stream=1)
    thetas = np.concatenate([pre, held])
    ids = np.arange(len(thetas))
    splits = {
        "train": ids[: cfg.n_train].tolist(),
        "val": ids[cfg.n_train : cfg.n_train + cfg.n_val].tolist(),
        "test": ids[cfg.n_train + cfg.n_val :].tolist(),
    }
    shards = []
    jobs = [("train", "uniform"), ("val", "uniform")] + [("test", k) for k in bdata.KINDS]
    for j, (split, kind) in enumerate(jobs):
        for c, chunk in enumerate(np.array_split(np.asarray(splits[split]), cfg.n_shards)):
            if len(chunk):
                shards.append(bdata.BanditShard(split, kind, tuple(int(i) for i in chunk), (cfg.data_seed, j, c)))
    digest = config_hash(cfg, {"schema_version": schema.SCHEMA_VERSION, "table": "bandit"})
    return BanditPlan(digest, cfg, phi, thetas, splits, tuple(shards))


def load(path: Path, split: str, kind: str | None = None) -> tuple[BanditBatch, np.ndarray, np.ndarray]:
    """Contexts of a split (and kind), the problems' thetas ``(B, d)`` and the features ``(K, d)``."""
    manifest = io.read_manifest(path)
    bc = manifest["bandit"]
    tab = io.read_table(path, "bandit", split, expected=bdata.bandit_schema(bc["horizon"], bc["dim"]))
    if kind is not None:
        tab = tab.filter(tab.column("kind").to_numpy(zero_copy_only=False) == kind)
    col = lambda n: torch.from_numpy(np.array(schema.column_numpy(tab, n)))  # noqa: E731
    batch = BanditBatch(col("first").long(), col("second").long(), col("label").float(), col("optimal_arm").long())
    return batch, schema.column_numpy(tab, "task").astype(np.float64), np.asarray(manifest["phi"])


# --------------------------------------------------------------------------------------- objectives
def objective(
    policy: nn.Module,
    core: BanditPolicy,
    b: BanditBatch,
    algo: str,
    tc: TrainConfig,
    dpt_queries: int,
    n_queries: int = 0,
) -> torch.Tensor:
    """ICPO (eq. 9) on the context's own comparisons, each query seeing only earlier ones; or DPT's
    eq. 1 with the optimal arm at evenly spaced prefixes."""
    tokens = core.context_tokens(b.first, b.second, b.label)  # (B, H, 2K + 1)
    horizon = tokens.shape[1]
    ctx_idx = torch.arange(horizon, device=tokens.device)[None, :]
    if algo == "dpt":
        lens = torch.linspace(0, horizon, dpt_queries, device=tokens.device).round().long()
        logits = policy(tokens, ctx_idx < lens[:, None])  # (B, Q, K)
        return dpt_loss(logits, b.optimal_arm[:, None].expand(-1, dpt_queries))
    if 0 < n_queries < horizon:
        steps = torch.randperm(horizon)[:n_queries].sort().values.to(tokens.device)
    else:
        steps = torch.arange(horizon, device=tokens.device)
    logp = torch.log_softmax(policy(tokens, ctx_idx < steps[:, None]), -1)  # (B, Q, K)
    first, second = b.first[:, steps], b.second[:, steps]
    logp_a = logp.gather(-1, first[..., None])[..., 0]
    logp_b = logp.gather(-1, second[..., None])[..., 0]
    return icpo_loss(logp_a, logp_b, b.label[:, steps], tc.beta, tc.lam, mask=first != second)


# ------------------------------------------------------------------------------------- deployment
@torch.no_grad()
def policy_regret(
    policy: BanditPolicy, b: BanditBatch, thetas: np.ndarray, phi: np.ndarray, seed: int, chunk: int = 64
) -> np.ndarray:
    """Weak regret ``(B, H)``: at h the first arm is argmax T(a | D[:h]), the second uniform."""
    policy.eval()
    r = db.arm_rewards(thetas, phi)
    rng = np.random.default_rng(seed)
    n, horizon = b.first.shape
    visible = torch.arange(horizon)[None, :] < torch.arange(1, horizon + 1)[:, None]  # (H, H): prefix h
    first = np.empty((n, horizon), np.int64)
    for lo in range(0, n, chunk):
        s = slice(lo, lo + chunk)
        tokens = policy.context_tokens(b.first[s], b.second[s], b.label[s])
        first[s] = policy(tokens, visible).argmax(-1).numpy()
    second = rng.integers(0, policy.n_arms, size=(n, horizon))
    return db.weak_regret(r, first, second)


def dts_regret(b: BanditBatch, thetas: np.ndarray, phi: np.ndarray, alpha: float, seed: int) -> np.ndarray:
    """Weak regret ``(B, H)`` of DTS fed the first h comparisons of each context, then asked for a pair."""
    r = db.arm_rewards(thetas, phi)
    n, horizon = b.first.shape
    first, second = np.empty((n, horizon), np.int64), np.empty((n, horizon), np.int64)
    f, s, y = b.first.numpy(), b.second.numpy(), b.label.numpy()
    for i in range(n):
        dts = DoubleThompsonSampling(phi.shape[0], alpha, seed=seed * 1_000_003 + i)
        for h in range(horizon):
            dts.update(int(f[i, h]), int(s[i, h]), bool(y[i, h]))
            first[i, h], second[i, h] = dts.select_pair()
    return db.weak_regret(r, first, second)


def behavior_regret(b: BanditBatch, thetas: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Weak regret ``(B, H)`` of the comparisons that made each context."""
    return db.weak_regret(db.arm_rewards(thetas, phi), b.first.numpy(), b.second.numpy())


def evaluate_checkpoint(checkpoint: str | Path, dataset: str | Path, seed: int) -> dict[str, np.ndarray]:
    """Weak-regret curves ``(B, H)`` of one pretrained policy on each held-out context kind."""
    from icprl import train

    policy, _ = train.load_policy(checkpoint)
    out = {}
    for kind in bdata.KINDS:
        b, thetas, phi = load(dataset, "test", kind)
        out[kind] = policy_regret(policy, b, thetas, phi, seed=20_000 + seed)  # type: ignore[arg-type]
    return out


def evaluate_dts(dataset: Path, alpha: float, seed: int) -> dict[str, np.ndarray]:
    out = {}
    for kind in bdata.KINDS:
        b, thetas, phi = load(dataset, "test", kind)
        out[kind] = dts_regret(b, thetas, phi, alpha, seed)
    return out


# ------------------------------------------------------------------------------------------ study
@dataclass(frozen=True)
class Curve:
    algo: str
    kind: str
    mean: np.ndarray
    ci95: np.ndarray
    n: int


@dataclass(frozen=True)
class BanditResult:
    curves: tuple[Curve, ...]
    parent_run_id: str
    dataset: Path
    seconds: float


def summarise(per_unit: dict[tuple[str, str], list[np.ndarray]]) -> list[Curve]:
    """Mean and 95% CI at every h over all (problem, seed) units of each (algo, kind)."""
    curves = []
    for (algo, kind), parts in per_unit.items():
        x = np.concatenate(parts)  # (units, H)
        stats = [mean_ci95(x[:, h]) for h in range(x.shape[1])]
        curves.append(Curve(algo, kind, np.array([s.mean for s in stats]), np.array([s.ci95 for s in stats]), len(x)))
    return curves


def format_table(curves: list[Curve] | tuple[Curve, ...]) -> str:
    head = " | ".join(f"h={h}" for h in REPORT_STEPS)
    lines = [f"| algo | context | n | {head} |", "|" + "---|" * (3 + len(REPORT_STEPS))]
    for c in curves:
        vals = " | ".join(f"{c.mean[h - 1]:.4f} ± {c.ci95[h - 1]:.4f}" for h in REPORT_STEPS if h <= len(c.mean))
        lines.append(f"| {c.algo} | {c.kind} | {c.n} | {vals} |")
    return "\n".join(lines)


def steps(
    cfg: ExperimentConfig, progress: Progress = print, resume: bool = False, tags: dict[str, str] | None = None
) -> Generator[Any, Any, BanditResult]:
    """The study as a generator: data, then it yields its ``TrialBatch`` and receives the trials'
    checkpoints and evaluations, then logs to MLflow and returns its result."""
    from icprl import distributed

    t0 = time.perf_counter()
    stamp = lambda: f"[{time.perf_counter() - t0:6.0f}s]"  # noqa: E731
    bc = cfg.bandit
    device = distributed.resolve_device(bc.train.device)
    root = storage.root(cfg.storage)
    progress(
        f"{stamp()} bandit data: {bc.n_train} uniform pretraining contexts, {bc.n_test} held-out problems "
        f"x {len(bdata.KINDS)} kinds (H = {bc.horizon}, |A| = {bc.n_arms}, d = {bc.dim})"
    )
    p = plan(bc)
    dataset = distributed.build_study_table(root, "bandit", p)
    progress(f"{stamp()} bandit data: {dataset}")
    cfg_d = to_dict(cfg)
    jobs = [(a, s) for a in bc.algos for s in cfg.seeds]
    tag = config_hash(cfg.bandit, list(cfg.seeds))
    run_name = lambda job: f"{ENV}-{job[0]}-s{job[1]}-{tag}"  # noqa: E731
    checkpoints, evals = yield distributed.TrialBatch(
        cfg_d,
        jobs,
        dataset,
        device,
        STUDY,
        bc.train,
        lambda job, ck: distributed.evaluate(evaluate_checkpoint, ck, dataset, job[1]),
        run_name,
        progress,
        resume,
    )
    dts_refs = {s: distributed.call_remote.remote(evaluate_dts, dataset, bc.dts_alpha, s) for s in cfg.seeds}
    dts = {s: ray.get(r) for s, r in dts_refs.items()}
    progress(f"{stamp()} bandit eval: DTS done for {len(dts)} seeds")
    per_unit: dict[tuple[str, str], list[np.ndarray]] = {}
    for (algo, _), res in evals.items():
        for kind, reg in res.items():
            per_unit.setdefault((algo, kind), []).append(reg)
    for res in dts.values():
        for kind, reg in res.items():
            per_unit.setdefault(("dts", kind), []).append(reg)
    for kind in bdata.KINDS:
        b, thetas, phi = load(dataset, "test", kind)
        per_unit[("behavior", kind)] = [behavior_regret(b, thetas, phi)]
    curves = summarise(per_unit)
    parent = _log(cfg, curves, checkpoints, evals, dts, dataset, time.perf_counter() - t0, tags or {})
    return BanditResult(tuple(curves), parent, dataset, time.perf_counter() - t0)


def _log(
    cfg: ExperimentConfig,
    curves: list[Curve],
    checkpoints,
    evals,
    dts,
    dataset: Path,
    seconds: float,
    extra_tags: dict[str, str],
) -> str:
    from icprl import train

    tr = Tracker(cfg.tracking, cfg.tracking.experiment)
    params = flatten(cfg)
    base = {
        "study": STUDY,
        "env": ENV,
        "setting": SETTING,
        "preset": cfg.preset,
        "dataset_hash": storage.name(dataset),
        **extra_tags,
    }
    parent = tr.start(f"{ENV}-{cfg.preset}", {**base, "kind": "study"}, params, extra_tags.get("sweep_run_id"))
    out = Path(tempfile.mkdtemp(prefix="icprl-bandit-"))
    try:
        train_ids = tr.train_runs(parent, base, params, checkpoints, lambda ck: train.load_policy(ck)[1])
        runs = [((a, s), res) for (a, s), res in evals.items()] + [(("dts", s), res) for s, res in dts.items()]
        for (algo, seed), res in runs:
            for kind, reg in res.items():
                tags = {**base, "kind": "eval", "algo": algo, "context": kind, "seed": str(seed)}
                if (algo, seed) in train_ids:
                    tags["train_run_id"] = train_ids[(algo, seed)]
                rid = tr.start(f"eval-{algo}-{kind}-s{seed}", tags, {**params, "algo": algo, "seed": str(seed)}, parent)
                curve = reg.mean(0)
                tr.history(rid, [{"step": h + 1, "weak_regret": float(v)} for h, v in enumerate(curve)])
                tr.metrics(rid, {f"weak_regret_h{h}": float(curve[h - 1]) for h in REPORT_STEPS if h <= len(curve)})
                tr.finish(rid)
        for c in curves:
            rid = tr.start(
                f"summary-{c.algo}-{c.kind}",
                {**base, "kind": "summary", "algo": c.algo, "context": c.kind, "seed": "all"},
                {**params, "algo": c.algo, "seed": "all"},
                parent,
            )
            tr.history(
                rid,
                [
                    {"step": h + 1, "weak_regret": float(m), "weak_regret_ci95": float(e)}
                    for h, (m, e) in enumerate(zip(c.mean, c.ci95, strict=True))
                ],
            )
            tr.metrics(rid, {"n_units": c.n})
            tr.finish(rid)
        (out / "results.md").write_text(format_table(curves) + "\n")
        with open(out / "weak_regret.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["algo", "context", "h", "weak_regret_mean", "weak_regret_ci95", "n"])
            for c in curves:
                for h in range(len(c.mean)):
                    w.writerow([c.algo, c.kind, h + 1, c.mean[h], c.ci95[h], c.n])
        (out / "manifest.json").write_text(json.dumps(io.read_manifest(dataset), indent=2))
        plots.regret_curves(
            out / "weak_regret.png",
            f"Dueling bandits ({cfg.preset})",
            bdata.KINDS,
            {(c.algo, c.kind): (c.mean, c.ci95) for c in curves},
        )
        tr.metrics(parent, {"study_seconds": seconds})
        for name in ("results.md", "weak_regret.csv", "weak_regret.png", "manifest.json"):
            tr.artifact(parent, out / name)
        tr.finish(parent)
    except BaseException:
        tr.finish(parent, "FAILED")
        raise
    return parent


def cost(cfg: ExperimentConfig) -> estimate.StudyCost:
    """The study's work, for the sweep's time estimate (:mod:`icprl.estimate`)."""
    bc = cfg.bandit
    tokens = {"dpt": bc.horizon + bc.dpt_queries, "icpo": bc.horizon + (bc.train.icpo_queries or bc.horizon)}
    trials = tuple(
        estimate.TrialCost(a, s, (estimate.Stage.of(a, bc.model, bc.train, tokens.get(a, bc.horizon)),), 5)
        for a in bc.algos
        for s in cfg.seeds
    )
    # DTS runs once per seed after the trials, on every held-out problem and context kind
    dts = len(cfg.seeds) * bc.n_test * len(bdata.KINDS) * bc.horizon / 20_000
    return estimate.StudyCost(5 + bc.n_train / 2000, (), 0, trials, 5 + dts)
