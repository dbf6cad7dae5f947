"""The smoke job end to end, as a user runs it: a real local Ray, real Parquet, a real MLflow store."""

from __future__ import annotations

import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import fresh_copy, job_env, short_tmp, written_files
from mlflow.tracking import MlflowClient

from icprl import studies as registry
from icprl.app import provenance
from icprl.config import preset
from icprl.pretrain import checkpoint
from icprl.report import tables as sweep

FORBIDDEN = ("trial.pkl", "policy.pt", "mlflow.db", "fit_done")
"""Files of a store (trial records, checkpoints, MLflow; datasets are their .parquet files): only where
the user said. (The studies stage copies of their tables and manifests in temporary folders for
MLflow to upload; those are not stores.)"""


@pytest.mark.slow
@pytest.mark.timeout(1500)  # two sweeps (fresh, then --resume); 600 s ran out on a slow machine, 2026-12-17
def test_full_sweep_smoke(tmp_path):
    """The README's main command as a new user runs it: from a fresh copy of the repo, no flag but
    ``--preset smoke``; then the same command with ``--resume`` reuses every trial."""
    repo = fresh_copy(tmp_path / "repo")
    before = written_files(repo)
    tmp = short_tmp("icprl-smoke-")  # Ray's session folders, where the old default stranded results
    env = job_env(tmp)
    proc = subprocess.run(
        [sys.executable, "jobs/full_sweep.py", "--preset", "smoke"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    out = proc.stdout
    assert proc.returncode == 0, out[-3000:] + proc.stderr[-3000:]
    uri, store = f"sqlite:///{repo / 'mlflow.db'}", repo / "icprl_store"

    # a console a person can read: each trial's start and end, the tables, the MLflow command
    lines = out.splitlines()
    beats = [ln for ln in lines if re.search(r"\] trials \d+/12 done, running: ", ln)]  # one per 2 min: machine-paced
    assert len(lines) - len(beats) < 170 and len(beats) <= 6, f"{len(lines)} lines:\n{out}"
    assert sum("trial started: " in ln for ln in lines) == 12 and sum("trial finished: " in ln for ln in lines) == 12
    assert "estimated time: about" in out and "PlacementGroupCleaner" not in out and "TrainController" not in out
    assert f"See the runs: mlflow ui --backend-store-uri {uri}" in out
    for title in registry.REGISTRY.values():  # the paper-shaped table of every study
        assert f"{title.title} ({title.name}; MLflow run " in out
    assert "| method | low | medium | high |  (return, n = 20)" in out and "| icpo | " in out
    assert "| method | context | h10 | h50 | h100 | h200 |  (weak regret, n = 20)" in out
    assert "| method | kind | ep1 | ep2 |  (return, n = 20)" in out and "| icpo | eval | " in out  # online, K = 2
    assert "darkroom_iprl_online: deployed 3 fit(s) of variant default" in out  # darkroom_iprl's, not retrained
    assert "dueling_bandit_online: deployed 2 fit(s) of variant default" in out and "| icpo | online | " in out
    assert "darkroom_tprl_online: deployed 2 fit(s) of variant default" in out and "| icrg | eval | " in out
    (log,) = re.findall(r"Ray's own output: (\S+)", out)
    ray_log = Path(log).read_text()  # the rest went to the log file under the store
    assert Path(log).is_relative_to(store) and "Reporting training result" in ray_log
    assert "TrainController" in ray_log and "Starting execution of Dataset" in ray_log
    assert ray_log.count("step 10 train") == len(set(re.findall(r"\[[^\]]+ seed 0\] step 10 train.*", ray_log)))

    # everything was written under the folder the command ran in, and nothing in Ray's session folders
    new = written_files(repo) - before
    assert all(f.startswith(("icprl_store/", "mlruns/")) or f == "mlflow.db" for f in new), sorted(new)[:20]
    stranded = [
        f for f in written_files(tmp) if Path(f).name in FORBIDDEN or f.endswith(".parquet") or "icprl_store" in f
    ]
    assert not stranded, stranded[:10]

    # every trial evaluated on one of the sweep's two evaluation actors (2 CPUs: two trials at once)
    records = [pickle.loads(f.read_bytes()) for f in store.glob("trials/*/trial.pkl")]
    assert len(records) == 12
    on = {r["evaluated_on"] for r in records}
    assert len(on) == 2 and all(n.startswith("icprl-evaluator-") for n in on), on
    stamps = {f: f.stat().st_mtime_ns for f in store.glob("trials/*/trial.pkl")}

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl")  # one experiment: sweep -> studies -> trials
    every = client.search_runs([exp.experiment_id], max_results=5000)
    assert all(r.info.status == "FINISHED" for r in every)
    sweeps = [r for r in every if r.data.tags.get("kind") == "sweep"]
    assert len(sweeps) == 1
    sweep_id = sweeps[0].info.run_id
    studies = {r.data.tags["study"]: r for r in every if r.data.tags.get("kind") == "study"}
    assert set(studies) == set(registry.NAMES)
    assert all(r.data.tags["mlflow.parentRunId"] == sweep_id for r in studies.values())
    sweep_files = {f.path for f in client.list_artifacts(sweep_id)} | {
        f.path for f in client.list_artifacts(sweep_id, "figures")
    }
    assert {"results.csv", "results.md", "profile.md"} <= sweep_files
    # where the time went: a row per study, every fit's Train start-up and end, steps and deployment
    assert "Where the time went (per study: " in out and "trial-seconds" in out
    profile = Path(client.download_artifacts(sweep_id, "profile.md", str(tmp_path))).read_text()
    rows = {ln.split(" | ")[0].strip("| *"): ln.split(" | ") for ln in profile.splitlines() if ln.startswith("| ")}
    assert set(rows) >= set(studies) | {"all"} and rows["all"][3] == "12", profile
    assert all(float(rows["all"][k]) > 0 for k in (4, 6, 8)), profile  # Train start+end, steps, deploy
    # experts; the baselines column is the wait for them after the trials (DTS runs beside the first
    # reports, so it may be over by then: its rows are checked below)
    assert float(rows["metaworld_iprl"][1]) > 0 and float(rows["dueling_bandit"][9]) >= 0, profile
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
        ("darkroom_iprl_online", "return@ep2"),
        ("dueling_bandit_online", "weak_regret@h200"),
        ("darkroom_tprl_online", "return@ep2"),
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
        for m in (
            "return_mean",
            "return_ci_low",
            "return_ci_high",
            "return_iqm",
            "behavior_return_mean",
            "optimal_return_mean",
        ):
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
    assert "| icpo | dts |" in out and "| dts | dirichlet |" in out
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
    assert "icrg (all): pref_accuracy " in out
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
    assert "sac_scratch (no context): return " in out and ", success " in out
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
        assert 0.0 < r.data.metrics["arm_norm"] <= 3**0.5 + 1e-6 and -1.0 <= r.data.metrics["arm_cosine"] <= 1.0
        # on its own episodes: against the expert's action there, and the gripper's distance to the goal
        m = r.data.metrics
        assert -1.0 <= m["visited_arm_cosine"] <= 1.0 and 0.0 <= m["min_distance"] <= m["final_distance"] < 1.0
        assert 0.0 <= m["nearest_step"] < 150 and 0.0 <= m["time_in_radius"] <= 1.0
    # ICPO trains its own length (the smoke preset's metaworld.per_algo.icpo: 12 steps, validated every
    # 4, its last kept); DPT the shared 10 steps, validated every 5
    trains = {r.data.tags["algo"]: r for r in runs if r.data.tags.get("kind") == "train"}
    assert [h.step for h in client.get_metric_history(trains["icpo"].info.run_id, "val_loss")] == [4, 8, 12]
    assert trains["icpo"].data.metrics["best_step"] == 12
    assert [h.step for h in client.get_metric_history(trains["dpt"].info.run_id, "val_loss")] == [5, 10]
    assert trains["icpo"].data.params["metaworld.per_algo.icpo.keep"] == "last"
    assert trains["icpo"].data.metrics["bf16"] == 0.0  # the precision each fit ran in (train.precision)
    # each method's mean action at the query states and on its own path, against the expert's, a line per method
    assert re.search(
        r"^icpo \(all\): arm_norm \S+, expert_arm_norm \S+, arm_cosine \S+, visited_arm_cosine \S+, "
        r"approach_arm_cosine \S+, min_distance \S+, nearest_step \S+, final_distance \S+, "
        r"time_in_radius \S+ \(n = 1\)$",
        out,
        re.M,
    )
    assert {"results.md", "results.csv", "returns_by_quality.png"} <= {
        f.path for f in client.list_artifacts(parent.info.run_id)
    }

    # Meta-World T-PRL: ICRG and DP²T deployed in MuJoCo, on the I-PRL study's experts (trained once)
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
    experts_dir = store / "experts"
    assert len([d for d in experts_dir.iterdir() if (d / "manifest.json").is_file()]) == 4

    # one dataset folder per study, complete, with no staging folder left behind
    datasets = list((store / "datasets").iterdir())
    assert len(datasets) == 5 and all((d / "manifest.json").is_file() for d in datasets)
    assert "logs/ray.log" in {f.path for f in client.list_artifacts(sweep_id, "logs")}

    # the same command with --resume: every trial is reused, none runs, the tables come back
    again = subprocess.run(
        [sys.executable, "jobs/full_sweep.py", "--preset", "smoke", "--resume"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    reused = [int(n) for n in re.findall(r"(\d+) trial\(s\) finished before, not run again", again.stdout)]
    assert sum(reused) == 12 and "trial started: " not in again.stdout
    assert {f: f.stat().st_mtime_ns for f in store.glob("trials/*/trial.pkl")} == stamps
    assert "| method | low | medium | high |  (return, n = 20)" in again.stdout

    # provenance on every run and checkpoint: the commit of the icprl that ran (the installed package's
    # checkout, not the folder the command ran in)
    commit = provenance.commit()
    for r in every:
        tags = r.data.tags
        assert tags["git_commit"] == commit and tags["git_dirty"] in ("true", "false", "unknown"), tags
        assert "jobs/full_sweep.py --preset smoke" in tags["command"] and tags["version.torch"] == torch.__version__
    ckpt = checkpoint.read(next(iter(records))["checkpoint"])
    assert ckpt["provenance"]["git_commit"] == commit and ckpt["provenance"]["version.ray"]

    # --from-run (its refusals across commits are tests/test_provenance.py's): the same config as the
    # study's own command line; with --resume every one of its trials is reused
    study_id = studies["darkroom_iprl"].info.run_id

    def job(*flags: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "jobs/full_sweep.py", *flags], cwd=repo, env=env, capture_output=True, text=True,
            timeout=600,
        )  # fmt: skip

    shown = job("--from-run", study_id, "--allow-code-change", "--show-config").stdout.splitlines()
    own = job("--preset", "smoke", "--studies", "darkroom_iprl", "--show-config").stdout.splitlines()
    assert shown == own and len(own) > 40
    rerun = job("--from-run", study_id, "--allow-code-change", "--resume")
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    assert "darkroom_iprl: 3 trial(s) finished before, not run again" in rerun.stdout
    assert "trial started: " not in rerun.stdout

    # jobs/evaluate.py: the study's three fits again, on the validation goals' high-quality contexts
    ev = subprocess.run(
        [sys.executable, "jobs/evaluate.py", "--run", study_id, "--split", "validation", "--quality", "high",
         "--episodes", "2"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert ev.returncode == 0, ev.stdout[-3000:] + ev.stderr[-3000:]
    # n = the 8 validation goals x 1 seed (the one statistic's units are tasks; 16 was its 2 high contexts each)
    assert "| method | low | medium | high |  (return, n = 8)" in ev.stdout and "| icpo | - | - | " in ev.stdout
    (nested,) = [
        r for r in client.search_runs([exp.experiment_id], "tags.reevaluation = 'true'")
        if r.data.tags["mlflow.parentRunId"] == study_id
    ]  # fmt: skip
    assert nested.data.params["split"] == "validation" and nested.data.params["eval.episodes_per_context"] == "2"
    assert "icpo.high.return" in nested.data.metrics and "medium" not in str(nested.data.metrics)
    bad = subprocess.run(
        [sys.executable, "jobs/evaluate.py", "--run", study_id, "--quality", "best"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert bad.returncode == 2 and "--quality 'best': unknown ['best']" in bad.stderr

    # the store: what is there and which runs use it; gc keeps what the last top-level run (the rerun) uses
    def store_cmd(*flags: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "icprl.app.store", *flags], cwd=repo, env=env, capture_output=True, text=True,
            timeout=300,
        )  # fmt: skip

    listed = store_cmd("ls").stdout
    dr_hash = studies["darkroom_iprl"].data.tags["dataset_hash"]
    assert f"datasets/{dr_hash}" in listed and "darkroom-iprl-smoke" in listed and "expert-task0" in listed
    assert "unused" not in listed.split("tune/")[0]  # every dataset, expert, checkpoint and record has its run
    dry = store_cmd("gc", "--keep-last", "1", "--dry-run").stdout
    assert f"datasets/{dr_hash}" not in dry and "experts/" in dry and "would be removed" in dry
    assert all(len(list((store / k).iterdir())) for k in ("experts", "datasets"))  # a dry run removes nothing
    store_cmd("gc", "--keep-last", "1")
    assert [d.name for d in (store / "datasets").iterdir()] == [dr_hash]
    assert not list((store / "experts").iterdir())
    assert (
        sorted(d.name for d in (store / "trials").iterdir())
        == sorted(d.name for d in (store / "trials").iterdir() if d.name.startswith("darkroom-iprl-"))
        and len(list((store / "trials").iterdir())) == 3
    )
    refused_rm = store_cmd("rm", dr_hash)
    assert refused_rm.returncode == 2 and "pass --force" in refused_rm.stderr
    again = job("--from-run", study_id, "--allow-code-change", "--resume")  # what gc kept is still enough
    assert again.returncode == 0 and "trial started: " not in again.stdout
