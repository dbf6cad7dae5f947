"""The smoke job end to end, as a user runs it: a real local Ray, real Parquet, a real MLflow store."""

from __future__ import annotations

import subprocess

import pytest
from conftest import job_env, sweep_command
from mlflow.tracking import MlflowClient


@pytest.mark.slow
def test_full_sweep_smoke(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = subprocess.run(
        sweep_command(tmp_path, uri),
        cwd=tmp_path,
        env=job_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "| darkroom | iprl | icpo | high |" in proc.stdout  # the results table is printed
    assert "train: finished" in proc.stdout and "eval:" in proc.stdout  # progress display

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl-darkroom-iprl")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    assert all(r.info.status == "FINISHED" for r in runs)
    parents = [r for r in runs if r.data.tags.get("kind") == "study"]
    assert len(parents) == 1
    parent = parents[0]
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {r.data.tags["algo"] for r in evals} == {"dpt", "dp2t", "icpo"}
    assert {r.data.tags["quality"] for r in evals} == {"low", "medium", "high"}
    for r in evals:
        assert r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert {"env", "setting", "algo", "quality", "seed"} <= set(r.data.tags)
        assert r.data.tags["env"] == "darkroom" and r.data.tags["setting"] == "iprl"
        for m in ("return_mean", "return_ci95", "behavior_return_mean", "optimal_return_mean"):
            assert m in r.data.metrics
        assert 0 <= r.data.metrics["return_mean"] <= r.data.metrics["optimal_return_mean"] + 1e-6
        assert r.data.params["train.beta"] == "1.0" and r.data.params["train.lam"] == "0.1"
        assert "model.n_embd" in r.data.params and "data.bt_temperature" in r.data.params
    parent_files = {f.path for f in client.list_artifacts(parent.info.run_id)}
    assert {"results.md", "results.csv", "returns_by_quality.png"} <= parent_files
    trains = [r for r in runs if r.data.tags.get("kind") == "train"]
    assert len(trains) == 3
    ckpt_files = {f.path for f in client.list_artifacts(trains[0].info.run_id, "checkpoint")}
    assert "checkpoint/policy.pt" in ckpt_files
    assert client.get_metric_history(trains[0].info.run_id, "val_loss")

    # the dueling-bandit study: ICPO and the DPT oracle against DTS on three context kinds
    assert "| icpo | dts |" in proc.stdout and "| dts | dirichlet |" in proc.stdout
    exp = client.get_experiment_by_name("icprl-dueling-bandit")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    assert all(r.info.status == "FINISHED" for r in runs)
    parent = next(r for r in runs if r.data.tags.get("kind") == "study")
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {r.data.tags["algo"] for r in evals} == {"icpo", "dpt", "dts"}
    assert {r.data.tags["context"] for r in evals} == {"uniform", "dirichlet", "dts"}
    for r in evals:
        assert r.data.tags["env"] == "dueling_bandit" and r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        curve = client.get_metric_history(r.info.run_id, "weak_regret")
        assert sorted(m.step for m in curve) == list(range(1, 201))
    assert {"weak_regret.png", "weak_regret.csv", "results.md"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }

    # DarkRoom T-PRL: DP²T and ICRG, the reward estimator's metrics on held-out tasks
    assert "| darkroom | tprl | icrg | high |" in proc.stdout and "pref_accuracy:" in proc.stdout
    exp = client.get_experiment_by_name("icprl-darkroom-tprl")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    assert all(r.info.status == "FINISHED" for r in runs)
    parent = next(r for r in runs if r.data.tags.get("kind") == "study")
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {r.data.tags["algo"] for r in evals} == {"dp2t", "icrg"}
    for r in evals:
        assert r.data.tags["setting"] == "tprl" and r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        if r.data.tags["algo"] == "icrg":
            assert 0.0 <= r.data.metrics["pref_accuracy"] <= 1.0 and "reward_pearson" in r.data.metrics
    assert {"results.md", "returns_by_quality.png", "reward_estimates.png"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }
    assert "pref_accuracy_mean" in parent.data.metrics and parent.data.params["tprl.eta"] == "1.0"

    # Meta-World reach: SAC experts, then DPT / DP²T / ICPO with return and success rate
    assert "| icpo | high |" in proc.stdout and "| sac_scratch | - |" in proc.stdout
    exp = client.get_experiment_by_name("icprl-metaworld-iprl")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    assert all(r.info.status == "FINISHED" for r in runs)
    parent = next(r for r in runs if r.data.tags.get("kind") == "study")
    experts = [r for r in runs if r.data.tags.get("kind") == "expert"]
    assert len(experts) == 4 and client.get_metric_history(experts[0].info.run_id, "return")
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {(r.data.tags["algo"], r.data.tags["quality"]) for r in evals} == {
        (a, q) for a in ("dpt", "dp2t", "icpo") for q in ("low", "medium", "high")
    }
    for r in evals:
        assert r.data.tags["env"] == "metaworld_reach" and r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert 0.0 <= r.data.metrics["success_rate"] <= 1.0 and "return_mean" in r.data.metrics
        assert r.data.params["metaworld.train.beta"] == "1.0" and r.data.params["metaworld.gamma"] == "0.1"
    assert {"results.md", "results.csv", "returns_by_quality.png"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }
    experts_dir = tmp_path / "store" / "experts"
    assert len([d for d in experts_dir.iterdir() if (d / "manifest.json").is_file()]) == 4

    # one dataset folder per study, complete, with no staging folder left behind
    datasets = list((tmp_path / "store" / "datasets").iterdir())
    assert len(datasets) == 4 and all((d / "manifest.json").is_file() for d in datasets)
