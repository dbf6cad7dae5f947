"""A trial that keeps failing ends the sweep with one line: which trial, its error, where the full
traceback is; the sweep's MLflow run is marked FAILED and nothing prints a Python traceback."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import job_env, sweep_probe
from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_failing_trial_is_reported_in_one_line(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [sys.executable, str(ROOT / "jobs" / "full_sweep.py"), "--preset", "smoke", "--studies", "dueling_bandit",
           "--set", "bandit.algos=icpo", "--storage", str(tmp_path / "store"), "--tracking-uri", uri]  # fmt: skip
    env = {**job_env(), "ICPRL_FAIL_TRIAL": "dueling_bandit/icpo/0"}
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]
    assert "Traceback (most recent call last)" not in out
    errors = [ln for ln in proc.stdout.splitlines() if "ERROR: " in ln]
    assert len(errors) == 2, errors  # the live line when Tune gives up, then the sweep's verdict
    final = re.search(
        r"ERROR: trial dueling_bandit icpo seed 0 failed: RuntimeError: ICPRL_FAIL_TRIAL: dueling_bandit icpo seed 0 "
        r"fails on purpose \(traceback: (\S+error\.txt)\)$",
        errors[-1],
    )
    assert final, errors[-1]
    trace = Path(final.group(1)).read_text()  # Ray's remote traceback: the frames and the error
    assert 'trials.py", line' in trace and "fails on purpose" in trace and Path(final.group(1)).is_relative_to(tmp_path)
    assert "trial dueling_bandit icpo seed 0: retrying after a failure" in proc.stdout  # Tune retried it first
    client = MlflowClient(tracking_uri=uri)
    (sweep,) = client.search_runs([client.get_experiment_by_name("icprl").experiment_id], "tags.kind = 'sweep'")
    assert sweep.info.status == "FAILED"


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_ctrl_c_ends_the_sweep_in_one_line(tmp_path, sig):
    """Ctrl-C (SIGINT to the terminal's process group) mid-trials, or SIGTERM to the driver (``kill``,
    ``ray job stop``): exit status 130 or 143, a line that says what is kept and how to go on, no
    Python traceback nor Ray's C++ stack dump, and the sweep's MLflow run closed as KILLED."""
    import os
    import signal
    import time

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [sys.executable, str(ROOT / "jobs" / "full_sweep.py"), "--preset", "smoke", "--studies", "dueling_bandit",
           "--storage", str(tmp_path / "store"), "--tracking-uri", uri]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=job_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    seen, deadline = [], time.time() + 300
    for line in proc.stdout:
        seen.append(line)
        if "trial started: " in line:
            break
        assert time.time() < deadline, "no trial started"
    if sig == "SIGINT":  # the terminal's Ctrl-C: the whole group, local Ray's processes too
        os.killpg(proc.pid, signal.SIGINT)
    else:  # ``kill PID``; ``ray job stop`` signals the driver and its children, not a cluster's Ray
        os.kill(proc.pid, signal.SIGTERM)
    rest, _ = proc.communicate(timeout=120)
    out = "".join(seen) + rest
    assert proc.returncode == {"SIGINT": 130, "SIGTERM": 143}[sig], out[-3000:]
    assert "Traceback (most recent call last)" not in out and "received at time" not in out, out[-3000:]
    said = {"SIGINT": "Interrupted", "SIGTERM": "Stopped (SIGTERM)"}[sig]
    assert f"{said}. The experts and datasets it finished are reused by any later run" in out
    client = MlflowClient(tracking_uri=uri)
    (sweep,) = client.search_runs([client.get_experiment_by_name("icprl").experiment_id], "tags.kind = 'sweep'")
    assert sweep.info.status == "KILLED"


@pytest.mark.slow
def test_a_local_ray_whose_gcs_died_is_seen_as_unresponsive():
    """``ray_unresponsive``: False before Ray starts and while its GCS answers; True once the GCS server
    this process started is killed (as a SIGTERM to the whole process group does)."""
    probe = (
        "import os, signal\n"
        "from pathlib import Path\n"
        "from icprl.app import lifecycle\n"
        "assert not lifecycle.ray_unresponsive()\n"
        "import ray\n"
        "ray.init(num_cpus=1, include_dashboard=False)\n"
        "assert not lifecycle.ray_unresponsive(), 'a running Ray seen as dead'\n"
        "me = str(os.getpid())\n"
        "for stat in Path('/proc').glob('[0-9]*/stat'):\n"
        "    name, rest = stat.read_text().rsplit(')', 1)\n"
        "    if rest.split()[1] == me and name.endswith('(gcs_server'):\n"
        "        os.kill(int(stat.parent.name), signal.SIGKILL)\n"
        "assert lifecycle.ray_unresponsive(), 'a Ray without its GCS seen as alive'\n"
        "print('probed', flush=True)\n"
        "os._exit(0)\n"
    )
    p = sweep_probe(probe, timeout=180, env=job_env())
    assert p.returncode == 0 and "probed" in p.stdout, p.stdout[-2000:] + p.stderr[-2000:]


def test_the_exit_handlers_get_a_bound_and_a_sigterm_is_reported_as_one():
    """``exit_now`` ends the process with its code after ``bound`` seconds even when an exit handler hangs
    (Tune's waited 60 s on a dead GCS); a SIGTERM the driver received is reported as one (exit 143) even
    when a plain KeyboardInterrupt arrived first."""
    probe = (
        "import atexit, time\n"
        "from icprl.app import lifecycle\n"
        "lifecycle.SIGTERMS.append(15)\n"
        "code = lifecycle.interrupted(KeyboardInterrupt())\n"
        "atexit.register(lambda: (print('handler started', flush=True), time.sleep(600)))\n"
        "lifecycle.exit_now(code, bound=1.0)\n"
    )
    p = sweep_probe(probe)
    assert p.returncode == 143, p.stderr[-2000:]
    assert "handler started" in p.stdout and "Stopped (SIGTERM). The experts and datasets" in p.stderr
