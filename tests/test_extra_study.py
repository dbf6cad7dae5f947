"""Adding a study is one module and one registry entry: a minimal study defined here, registered, and
run through the real sweep driver (Ray Data, a SAC expert actor, a Tune trial with a Train fit, an
evaluation actor, a baseline on an evaluation actor, MLflow), every hook of the protocol called for real."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pytest
import ray
import ray.cloudpickle
import torch
from mlflow.tracking import MlflowClient
from torch import nn

from icprl import estimate, studies
from icprl.config import ExperimentConfig, MetaWorldConfig, SACConfig, TrackingConfig, TrainConfig, preset
from icprl.pretrain import checkpoint
from icprl.pretrain import fit as loop
from icprl.pretrain.fit import Problem, Report
from icprl.report import tables
from icprl.report.records import Evaluation, ResultRow, RunRecord, StudyReport
from icprl.report.stats import summarize
from icprl.runtime import cluster, driver
from icprl.store import io, schema
from icprl.studies.base import Baseline, Context, DataPlan, Experts, Say, Trials
from icprl.tasks import metaworld_reach as mw
from icprl.tracking import log as tracking

H = 8
"""Noisy samples of a task's mean per context; the model reads them and predicts the mean."""
EXPERTS = MetaWorldConfig(horizon=20, n_tasks=4, n_test_tasks=1, n_val_tasks=1, sac=SACConfig(max_steps=100))


class Means(NamedTuple):
    x: torch.Tensor  # (B, H)
    target: torch.Tensor  # (B,)

    def __len__(self) -> int:
        return self.x.shape[0]


SCHEMA = pa.schema(
    [
        ("split", pa.string()),
        ("task_id", pa.int64()),
        ("context_idx", pa.int64()),
        ("mean", pa.float64()),
        ("x", pa.list_(pa.float64())),
    ]
)


def make_table(shard: tuple[str, int, int]) -> pa.Table:
    split, first, n = shard
    rng = np.random.default_rng([first, n])
    mean = rng.normal(size=n)
    x = mean[:, None] + 0.3 * rng.normal(size=(n, H))
    columns = {
        "split": [split] * n,
        "task_id": np.arange(first, first + n),
        "context_idx": np.zeros(n, np.int64),
        "mean": mean,
        "x": list(x),
    }
    return pa.table(columns, schema=SCHEMA)


def load(dataset: str, split: str) -> tuple[Means, np.ndarray]:
    tab = io.read_table(dataset, "means", split, expected=SCHEMA)
    x = torch.tensor(np.stack(tab.column("x").to_pylist()), dtype=torch.float32)
    return Means(x, torch.tensor(tab.column("mean").to_numpy(), dtype=torch.float32)), tab.column("task_id").to_numpy()


def guess_mean(dataset: str, n: int) -> np.ndarray:
    """The baseline: the first sample of each held-out context, as a guess of its task's mean."""
    batch, _ = load(dataset, "test")
    return (batch.x[:n, 0] - batch.target[:n]).abs().numpy()


def train_config(cfg: ExperimentConfig) -> TrainConfig:
    """The smoke preset's workers, with enough steps for a linear model to average its context."""
    return dataclasses.replace(cfg.train, lr=0.05, max_steps=300, eval_every=100, patience=3)


class ToyMeans:
    """Predict a task's mean from a context of its noisy samples (a one-layer 'transformer')."""

    name, title, env, setting = "toy_means", "Toy means", "toy", "iprl"
    algo_field, train_field = "algos", "train"

    def cost(self, cfg: ExperimentConfig) -> estimate.StudyCost:
        trial = estimate.TrialCost("icpo", 0, (estimate.Stage("fit", 20, 1e-3, 10),), 1)
        return estimate.StudyCost(1, (), 0, (trial,))

    def prerequisites(self, cfg: ExperimentConfig) -> Experts:
        return Experts(EXPERTS, mw.task_vectors(EXPERTS.env_name, EXPERTS.n_tasks, EXPERTS.split_seed)[:1])

    def data(self, cfg: ExperimentConfig, experts: Mapping[int, str], say: Say) -> DataPlan:
        assert io.is_complete(experts[0])  # the prerequisite is there before the data
        say("data: toy means")
        shards = [("train", 0, 64), ("val", 64, 16), ("test", 80, 16)]

        def manifest(rows: dict[str, int], seconds: float) -> dict[str, Any]:
            return {
                "hash": "toymeans0001",
                "row_counts": rows,
                "expert": experts[0],
                "schema_version": schema.SCHEMA_VERSION,
            }

        return DataPlan("toymeans0001", {"means": shards}, make_table, manifest)

    def trials(self, cfg: ExperimentConfig, plan: DataPlan) -> Trials:
        return Trials(train_config(cfg), {("icpo", 0): f"toy-means-icpo-s0-{plan.digest}"})

    def fit(
        self, cfg: ExperimentConfig, algo: str, seed: int, dataset: Path, device: torch.device, report: Report,
        rank: int = 0, wrap: Callable[[nn.Module], nn.Module] | None = None,
    ) -> dict[str, Any]:  # fmt: skip
        def make() -> Problem:
            core = nn.Linear(H, 1)
            tr, va = load(str(dataset), "train")[0], load(str(dataset), "val")[0]

            def loss(m: nn.Module, b: Means, _: bool) -> torch.Tensor:
                return ((m(b.x)[:, 0] - b.target) ** 2).mean()

            return Problem(self.name, core, {"h": H}, tr, va, loss, train_config(cfg))

        return loop.train(make, cfg, algo, seed, device, report, rank, wrap)

    def evaluate(self, cfg: ExperimentConfig, ckpt_dir: str, dataset: str, seed: int) -> Evaluation:
        ckpt = checkpoint.read(ckpt_dir, self.name)
        model = nn.Linear(ckpt["spec"]["h"], 1)
        model.load_state_dict(ckpt["state_dict"])
        batch, task_id = load(dataset, "test")
        with torch.no_grad():
            err = (model(batch.x)[:, 0] - batch.target).abs().numpy()
        return Evaluation(err, task_id, np.full(len(err), "all"), 0.01, len(err))

    def baselines(self, cfg: ExperimentConfig, dataset: str) -> tuple[Baseline, ...]:
        return (Baseline("first_sample", guess_mean, (dataset, 16)),)

    def report(self, ctx: Context) -> StudyReport:
        ours = summarize(ctx.evals[("icpo", 0)].values)
        guess = summarize(ctx.baselines["first_sample"])
        rows = (
            ResultRow(
                self.name, ctx.variant, self.env, self.setting, "icpo", "all", "abs_error", *ours, guess.mean, 0.0
            ),
        )
        run = RunRecord("eval-icpo-all-s0", {"kind": "eval", "algo": "icpo", "seed": "0"}, {"abs_error": ours.mean},
                        {"algo": "icpo", "seed": "0"}, train_job=("icpo", 0))  # fmt: skip
        return StudyReport(
            self.name, self.env, self.setting, f"toy-{ctx.cfg.preset}", ctx.manifest["hash"], rows, ctx.checkpoints,
            (run,), {"results.csv": tables.csv_text(rows)}, metrics={"baseline_abs_error": guess.mean},
        )  # fmt: skip


@pytest.fixture
def registered():
    study = ToyMeans()
    studies.register(study)
    yield studies.get("toy_means")
    studies.REGISTRY.pop("toy_means")


def test_a_study_defined_here_runs_through_the_sweep_driver(tmp_path, registered):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray's workers do not import tests/
    cfg = preset("smoke")
    tr = TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    cfg = dataclasses.replace(cfg, storage=str(tmp_path / "store"), tracking=tr)
    cluster.init_ray(num_cpus=2)
    try:
        sweep = tracking.open_sweep(tr, tr.experiment, "sweep-toy", "k", {}, resume=False)
        run = driver.StudyRun(registered, cfg, tags={"variant": "default", "sweep_run_id": sweep})
        (result,) = driver.run_studies([run])
    finally:
        ray.shutdown()
    (row,) = result.report.rows
    assert row.metric == "abs_error" and row.mean < row.behavior  # pretrained beats the first-sample guess
    client = MlflowClient(tracking_uri=tr.tracking_uri)
    study_run = client.get_run(result.run_id)
    assert study_run.data.tags["mlflow.parentRunId"] == sweep and study_run.data.tags["study"] == "toy_means"
    assert study_run.data.metrics["baseline_abs_error"] == row.behavior and "study_seconds" in study_run.data.metrics
    children = client.search_runs([study_run.info.experiment_id], f"tags.`mlflow.parentRunId` = '{result.run_id}'")
    kinds = {r.data.tags["kind"]: r for r in children}
    assert set(kinds) == {"train", "eval"}
    assert kinds["eval"].data.tags["train_run_id"] == kinds["train"].info.run_id
    assert client.get_metric_history(kinds["train"].info.run_id, "val_loss")
    assert "results.csv" in {a.path for a in client.list_artifacts(result.run_id)}
