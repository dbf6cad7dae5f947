"""A smoke sweep killed part-way finishes with --resume without retraining what had finished."""

from __future__ import annotations

import os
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
    finished, deadline = [], time.time() + 300
    assert first.stdout is not None
    for line in first.stdout:
        if "train: finished" in line:
            finished.append(line.split("train: finished darkroom_iprl ")[1].split(" (")[0])  # e.g. "dpt seed 0"
            break
        assert time.time() < deadline, "the first fit never finished"
    os.killpg(first.pid, signal.SIGKILL)  # the driver and the Ray it started, mid-sweep
    first.wait(timeout=60)
    assert finished

    proc = subprocess.run(cmd + ["--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    for job in finished:
        assert f"train: reused darkroom_iprl {job} from" in out
        assert f"train: started darkroom_iprl {job}" not in out
    assert "| darkroom | iprl | icpo | high |" in out
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl-darkroom-iprl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'study'")
    assert [p.info.status for p in parents] == ["FINISHED"]  # the killed run logged nothing half-way
    datasets = [d for d in (tmp_path / "store" / "datasets").iterdir() if not d.name.startswith(".")]
    assert len(datasets) == 1
