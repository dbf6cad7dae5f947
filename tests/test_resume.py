"""A smoke sweep killed part-way finishes with --resume without redoing the trials that had finished;
in the resumed sweep one trial's process dies after its fit, and Tune's retry reuses that fit."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import time

import pytest
from conftest import job_env, sweep_command
from mlflow.tracking import MlflowClient


@pytest.mark.slow
def test_killed_sweep_resumes_without_redoing_finished_fits(tmp_path):
    env = job_env()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = sweep_command(tmp_path, uri, "--studies", "darkroom_iprl")
    first = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    deadline, seen = time.time() + 600, []
    for line in first.stdout:
        seen.append(line)
        if "trial: finished" in line:
            break
        assert time.time() < deadline, "the first trial never finished"
    os.killpg(first.pid, signal.SIGKILL)  # the driver and the Ray it started, mid-sweep
    first.wait(timeout=60)
    # the trials whose record was committed before the kill (one, or two that ended together)
    records = {
        f: pickle.loads(f.read_bytes())["job"] for f in sorted((tmp_path / "store" / "trials").glob("*/trial.pkl"))
    }
    assert 1 <= len(records) < 3, "".join(seen[-60:])
    finished = [f"{algo} seed {seed}" for algo, seed in records.values()]
    stamps = {f: f.stat().st_mtime_ns for f in records}

    # the resumed sweep: the ICPO trial's first attempt kills its own process right after its fit
    crash = {**env, "ICPRL_CRASH_AFTER_FIT": "darkroom_iprl/icpo/0"}
    proc = subprocess.run(cmd + ["--resume"], cwd=tmp_path, env=crash, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    for job in finished:
        assert f"trial: darkroom_iprl {job} finished before; not run again" in out
        assert f"trial: started darkroom_iprl {job}" not in out
    assert {f: f.stat().st_mtime_ns for f in records} == stamps  # their records were not rewritten
    assert "| darkroom | iprl | icpo | high |" in out
    assert "icpo seed 0" not in finished  # the grid's third trial: never among the first two
    assert "crash_after_fit: killing the trial process" in out
    assert "trial: retrying darkroom_iprl icpo seed 0" in out
    assert "[darkroom_iprl icpo seed 0] reusing the finished fit" in out
    icpo_runs = list((tmp_path / "store" / "ray_results").glob("darkroom-iprl-icpo-s0-*"))
    fits = [d for d in icpo_runs[0].glob("checkpoint_*") if d.is_dir()]
    assert len(icpo_runs) == 1 and len(fits) == 1  # fitted once, evaluated by the retry
    assert len(list((tmp_path / "store" / "trials").glob("*/trial.pkl"))) == 3
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'study'")
    assert [p.info.status for p in parents] == ["FINISHED"]  # the killed run logged no study half-way
    sweeps = {r.info.status: r for r in client.search_runs([exp.experiment_id], "tags.kind = 'sweep'")}
    assert set(sweeps) == {"KILLED", "FINISHED"}  # the killed driver's sweep run, closed by the resume
    assert sweeps["KILLED"].data.tags["resumed_by"] == sweeps["FINISHED"].info.run_id
    assert parents[0].data.tags["mlflow.parentRunId"] == sweeps["FINISHED"].info.run_id
    datasets = [d for d in (tmp_path / "store" / "datasets").iterdir() if not d.name.startswith(".")]
    assert len(datasets) == 1
