"""The smoke job end to end, as a user runs it: a real local Ray, real Parquet, a real MLflow store."""

from __future__ import annotations

import pickle
import subprocess
from pathlib import Path

import pytest
from conftest import job_env, sweep_command
from mlflow.tracking import MlflowClient

from icprl import sweep
from icprl.config import preset


@pytest.mark.slow
def test_full_sweep_smoke(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = subprocess.run(
        sweep_command(tmp_path, uri),
        cwd=tmp_path,
        env=job_env(),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "| darkroom | iprl | icpo | high |" in proc.stdout  # the results table is printed
    assert "trial: started" in proc.stdout and "trial: finished" in proc.stdout  # progress display
    assert "Sweep results" in proc.stdout and "| metaworld_iprl | default | metaworld | iprl | icpo |" in proc.stdout

    # every trial evaluated on one of the sweep's two evaluation actors (2 CPUs: two trials at once)
    records = [pickle.loads(f.read_bytes()) for f in tmp_path.glob("**/trials/*/trial.pkl")]
    assert len(records) == 12
    on = {r["evaluated_on"] for r in records}
    assert len(on) == 2 and all(n.startswith("icprl-evaluator-") for n in on), on

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl")  # one experiment: sweep -> studies -> trials
    every = client.search_runs([exp.experiment_id], max_results=5000)
    assert all(r.info.status == "FINISHED" for r in every)
    sweeps = [r for r in every if r.data.tags.get("kind") == "sweep"]
    assert len(sweeps) == 1
    sweep_id = sweeps[0].info.run_id
    studies = {r.data.tags["study"]: r for r in every if r.data.tags.get("kind") == "study"}
    assert set(studies) == {"darkroom_iprl", "darkroom_tprl", "dueling_bandit", "metaworld_iprl", "metaworld_tprl"}
    assert all(r.data.tags["mlflow.parentRunId"] == sweep_id for r in studies.values())
    sweep_files = {f.path for f in client.list_artifacts(sweep_id)} | {
        f.path for f in client.list_artifacts(sweep_id, "figures")
    }
    assert {"results.csv", "results.md"} <= sweep_files
    assert {f"figures/{f}" for f in ("fig2_iprl.png", "fig3_tprl.png", "fig7_bandits.png")} <= sweep_files
    table = Path(client.download_artifacts(sweep_id, "results.csv", str(tmp_path)))
    rows = sweep.read_csv(table)
    assert {(r.study, r.metric) for r in rows} >= {
        ("darkroom_iprl", "return"),
        ("darkroom_tprl", "pref_accuracy"),
        ("dueling_bandit", "weak_regret@h200"),
        ("metaworld_iprl", "success"),
        ("metaworld_tprl", "success"),
        ("metaworld_tprl", "pref_accuracy"),
    }
    icpo_high = next(r for r in rows if (r.study, r.algo, r.quality) == ("darkroom_iprl", "icpo", "high"))
    assert icpo_high.n == 20 and icpo_high.optimum > icpo_high.behavior > 0

    def study_runs(name: str) -> list:
        return [r for r in every if r.data.tags.get("study") == name and r.data.tags.get("kind") != "sweep"]

    runs = study_runs("darkroom_iprl")
    parent = studies["darkroom_iprl"]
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
    runs = study_runs("dueling_bandit")
    parent = studies["dueling_bandit"]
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
    runs = study_runs("darkroom_tprl")
    parent = studies["darkroom_tprl"]
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {r.data.tags["algo"] for r in evals} == {"dp2t", "icrg"}
    for r in evals:
        assert r.data.tags["setting"] == "tprl" and r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        if r.data.tags["algo"] == "icrg":
            assert 0.0 <= r.data.metrics["pref_accuracy"] <= 1.0 and "reward_pearson" in r.data.metrics
    assert {"results.md", "returns_by_quality.png", "reward_estimates.png"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }
    assert "pref_accuracy_mean" in parent.data.metrics and "reward_pearson_dit_mean" in parent.data.metrics
    smoke = preset("smoke").tprl  # every hyperparameter is on the study run, these two among them
    assert parent.data.params["tprl.eta"] == str(smoke.eta) and parent.data.params["tprl.reward_gauge"] == "pair"

    # Meta-World reach: SAC experts, then DPT / DP²T / ICPO with return and success rate
    assert "| icpo | high |" in proc.stdout and "| sac_scratch | - |" in proc.stdout
    runs = study_runs("metaworld_iprl")
    parent = studies["metaworld_iprl"]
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

    # Meta-World T-PRL: ICRG and DP²T deployed in MuJoCo, on the I-PRL study's experts (trained once)
    assert "| metaworld_tprl | default | metaworld | tprl | icrg | high | return |" in proc.stdout
    runs = study_runs("metaworld_tprl")
    parent = studies["metaworld_tprl"]
    evals = [r for r in runs if r.data.tags.get("kind") == "eval"]
    assert {(r.data.tags["algo"], r.data.tags["quality"]) for r in evals} == {
        (a, q) for a in ("dp2t", "icrg") for q in ("low", "medium", "high")
    }
    for r in evals:
        assert r.data.tags["setting"] == "tprl" and r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        if r.data.tags["algo"] == "icrg":
            assert 0.0 <= r.data.metrics["pref_accuracy"] <= 1.0 and "reward_pearson" in r.data.metrics
    assert {"results.md", "returns_by_quality.png", "reward_estimates.png"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }
    assert parent.data.params["metaworld_tprl.pair_fraction"] == "0.5" and "pref_accuracy_mean" in parent.data.metrics
    experts_dir = tmp_path / "store" / "experts"
    assert len([d for d in experts_dir.iterdir() if (d / "manifest.json").is_file()]) == 4

    # one dataset folder per study, complete, with no staging folder left behind
    datasets = list((tmp_path / "store" / "datasets").iterdir())
    assert len(datasets) == 5 and all((d / "manifest.json").is_file() for d in datasets)
