"""A smoke sweep killed part-way finishes with --resume without retraining what had finished."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_killed_sweep_resumes_without_redoing_finished_fits(tmp_path):
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    env.pop("RAY_ADDRESS", None)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [
        sys.executable,
        str(ROOT / "jobs" / "full_sweep.py"),
        "--preset",
        "smoke",
        "--studies",
        "darkroom_iprl",
        "--num-cpus",
        "2",
        "--storage",
        str(tmp_path / "store"),
        "--tracking-uri",
        uri,
    ]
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
