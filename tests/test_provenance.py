"""Provenance of runs and the config a run logged, read back (``--from-run``)."""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import pytest
import torch

from icprl.app import provenance, rerun
from icprl.config import flatten, preset

ROOT = Path(__file__).resolve().parents[1]


def test_provenance_names_the_commit_the_tree_state_and_the_versions():
    tags = provenance.collect(["jobs/full_sweep.py", "--preset", "smoke"])
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout (CI's clean clone, a developer's tree)
        assert tags["git_commit"] == head.stdout.strip() and tags["git_dirty"] in ("true", "false")
    else:  # a copy without .git (what ``ray job submit`` uploads)
        assert tags["git_commit"] == "unknown" and tags["git_dirty"] == "unknown"
    assert tags["version.torch"] == torch.__version__ and tags["version.ray"] and tags["version.metaworld"]
    assert tags["command"].endswith("jobs/full_sweep.py --preset smoke")


def test_a_runs_params_give_back_its_config():
    cfg = dataclasses.replace(preset("smoke"), seeds=(3, 4))
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=7e-4, icpo_query_mask="leave_one_out"))
    params = {**flatten(cfg), "algo": "icpo", "seed": "3", "split": "test"}  # a train / eval run's extra params
    src = rerun.Source("r1", "darkroom_iprl", "train", params, {"git_commit": "a" * 40})
    assert rerun.config(src) == cfg


def test_rerun_is_refused_across_code_versions_unless_allowed():
    def src(**tags):
        return rerun.Source("r1", "darkroom_iprl", "study", {}, tags)

    assert rerun.code_problem(src(git_commit="a" * 40, git_dirty="false"), "a" * 40, False) is None
    moved = rerun.code_problem(src(git_commit="a" * 40), "b" * 40, False)
    assert "made at commit aaaaaaaaaaaa, this checkout is at bbbbbbbbbbbb" in moved and "git checkout" in moved
    assert "uncommitted changes" in rerun.code_problem(src(git_commit="a" * 40, git_dirty="true"), "a" * 40, False)
    assert "records no git commit" in rerun.code_problem(src(), "a" * 40, False)
    assert rerun.code_problem(src(git_commit="a" * 40), "b" * 40, True) is None


def test_reevaluation_rows_carry_the_contexts_behavior_and_the_goals_optimum():
    """Two seeds of one method on two goals of quality high: the mean return over both seeds' contexts,
    the contexts' own mean return as the behavior line, the goals' optimal return (closed form)."""
    import numpy as np

    from icprl.app import reevaluate
    from icprl.config import preset
    from icprl.report.records import Evaluation
    from icprl.tasks import registry

    cfg = preset("smoke")
    manifest = {"goals": [[0, 0], [9, 9], [3, 4]]}

    def ev(values):
        v = np.asarray(values, dtype=float)[:, None]
        return Evaluation(v, np.array([1, 2]), np.array(["high", "high"]), 1.0, 2, context_return=np.array([4.0, 6.0]))

    (row,) = reevaluate.rows("darkroom_iprl", {("icpo", 0): ev([1, 3]), ("icpo", 1): ev([5, 7])}, manifest, cfg)
    want = registry.get("darkroom").optimal_return(np.array([[9, 9], [3, 4]]), cfg.env).mean()
    assert (row.algo, row.quality, row.n, row.mean, row.behavior) == ("icpo", "high", 4, 4.0, 5.0)
    assert row.optimum == pytest.approx(want)
    # a fit's own figures (over all the split's contexts): a row per figure over the seeds, quality "all";
    # per-quality keys and figures some seed lacks are left out, and so is every figure when asked
    dual = {("icpo", s): dataclasses.replace(ev([1, 3]), metrics={"arm_norm": 0.5 + s, "arm_norm.high": 9.0,
                                                                  **({"extra": 1.0} if s else {})})
            for s in (0, 1)}  # fmt: skip
    ret, fig = reevaluate.rows("darkroom_iprl", dual, manifest, cfg)
    assert (fig.quality, fig.metric, fig.n, fig.mean) == ("all", "arm_norm", 2, 1.0) and ret.metric == "return"
    assert len(reevaluate.rows("darkroom_iprl", dual, manifest, cfg, fit_metrics=False)) == 1


def test_a_recorded_run_keeps_every_param_metric_step_and_artifact(tmp_path):
    """``Tracker.record`` packs a run into as few store calls as MLflow allows; nothing may be lost."""
    from icprl.config import TrackingConfig
    from icprl.tracking.mlflow_store import Tracker

    tr = Tracker(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'm.db'}"), "t")
    params = {f"group.key_{i}": str(i) for i in range(214)}
    history = [{"step": s, "train_loss": 1.0 / (s + 1), "val_loss": 2.0 / (s + 1)} for s in range(600)]
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "model.pt").write_text("weights")
    rid = tr.record("r", {"kind": "train"}, params, {"best_step": 7.0}, history, artifacts=[(tmp_path / "ck", "ck")])
    run = tr.client.get_run(rid)
    assert run.info.status == "FINISHED" and run.data.params == params and run.data.tags["kind"] == "train"
    assert run.data.metrics["best_step"] == 7.0 and run.data.metrics["val_loss"] == 2.0 / 600
    steps = tr.client.get_metric_history(rid, "train_loss")
    assert sorted((m.step, m.value) for m in steps) == [(s, 1.0 / (s + 1)) for s in range(600)]
    assert [f.path for f in tr.client.list_artifacts(rid, "ck")] == ["ck/model.pt"]
    # a record that fails on the way (here its artifact is gone) ends its run FAILED, not RUNNING
    with pytest.raises(OSError):
        tr.record("gone", {"kind": "train"}, params, {"best_step": 1.0}, artifacts=[(tmp_path / "no.pt", None)])
    (failed,) = tr.client.search_runs([tr.experiment_id], "tags.`mlflow.runName` = 'gone'")
    assert failed.info.status == "FAILED"


def test_reports_logged_in_the_background_process_arrive_whole_in_order_and_failures_come_back(tmp_path):
    """``ReportLogger`` logs a study's report from a spawned process: the runs nest, each report's folder
    is removed once logged, and a report that fails to log marks its
    run FAILED and raises at the future, after the reports before it were logged."""
    from mlflow.tracking import MlflowClient

    from icprl.report.records import RunRecord, StudyReport
    from icprl.tracking.background import ReportLogger
    from icprl.tracking.log import open_sweep

    cfg = dataclasses.replace(preset("smoke"), tracking=dataclasses.replace(preset("smoke").tracking,
                              tracking_uri=f"sqlite:///{tmp_path / 'm.db'}"))  # fmt: skip
    sweep = open_sweep(cfg.tracking, cfg.tracking.experiment, "sweep", "k", {}, resume=False)
    folders = []
    for k in range(2):
        folders.append(tmp_path / f"report{k}")
        folders[-1].mkdir()
        (folders[-1] / "fig.png").write_bytes(b"png")
    runs = (RunRecord("summary-icpo-high", {"kind": "summary", "algo": "icpo"}, {"return_mean": 3.5}),)
    good = StudyReport("darkroom_iprl", "darkroom", "iprl", "darkroom_iprl", "h", (), {}, runs,
                       {"results.md": "| a |"}, (folders[0] / "fig.png",))  # fmt: skip
    # a checkpoint that does not exist: its train run cannot be logged
    bad = dataclasses.replace(good, run_name="broken", checkpoints={("dpt", 0): str(tmp_path / "nowhere")},
                              figures=(folders[1] / "fig.png",))  # fmt: skip
    log = tmp_path / "logs" / "ray.log"
    with ReportLogger(log_file=log) as logger:
        first = logger.submit(good, cfg, {"variant": "default"}, sweep, 12.5, folders[0])
        second = logger.submit(bad, cfg, {}, sweep, None, folders[1])
        run_id, seconds = first.result()
        with pytest.raises(Exception, match="nowhere"):
            second.result()
    assert seconds > 0 and not folders[0].exists() and not folders[1].exists()
    client = MlflowClient(tracking_uri=cfg.tracking.tracking_uri)
    study = client.get_run(run_id)
    assert study.info.status == "FINISHED" and study.data.tags["mlflow.parentRunId"] == sweep
    assert study.data.metrics["study_seconds"] == 12.5 and study.data.params["train.beta"] == str(cfg.train.beta)
    assert {f.path for f in client.list_artifacts(run_id)} >= {"fig.png", "results.md"}
    (child,) = client.search_runs([study.info.experiment_id], f"tags.mlflow.parentRunId = '{run_id}'")
    assert child.data.metrics["return_mean"] == 3.5 and child.info.run_name == "summary-icpo-high"
    (broken,) = client.search_runs([study.info.experiment_id], "attributes.run_name = 'broken'")
    assert broken.info.status == "FAILED"


def test_the_report_logger_opens_the_store_when_it_starts(tmp_path):
    """A sweep starts its logger with the trials and the logger opens the MLflow store then (1.3 s of
    the first report's logging, after the trials, before): the experiment exists before any report."""
    from mlflow.tracking import MlflowClient

    from icprl.tracking.background import ReportLogger

    tracking = dataclasses.replace(
        preset("smoke").tracking, tracking_uri=f"sqlite:///{tmp_path / 'm.db'}", experiment="opened-early"
    )
    logger = ReportLogger()
    logger.start(tracking)
    logger.close()  # waits for the process's work: the store's opening
    assert MlflowClient(tracking_uri=tracking.tracking_uri).get_experiment_by_name("opened-early") is not None


def test_the_report_logger_ends_when_its_driver_is_killed(tmp_path):
    """A driver killed by SIGKILL (or ``ray job stop`` after its grace period) leaves no logger behind:
    the logger ignores SIGINT and SIGTERM, which are the driver's to handle, and ends with its parent."""
    import os
    import signal
    import subprocess
    import sys
    import time

    driver = subprocess.Popen(
        [sys.executable, "-c", (
            "import os, time\n"
            "from icprl.tracking.background import ReportLogger\n"
            "pool = ReportLogger().start()\n"
            "print(pool.submit(os.getpid).result(), flush=True)\n"
            "time.sleep(300)\n"
        )],
        stdout=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    logger = int(driver.stdout.readline())
    os.kill(logger, signal.SIGTERM)  # ignored: the driver's to handle
    time.sleep(0.5)
    os.kill(logger, 0)  # still there
    driver.kill()
    driver.wait(timeout=30)
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            os.kill(logger, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    os.kill(logger, signal.SIGKILL)
    raise AssertionError(f"the report logger {logger} outlived its driver by 30 s")
