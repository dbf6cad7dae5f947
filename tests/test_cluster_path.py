"""The cluster path as a user takes it: a real Ray head (`ray start --head` on loopback), the smoke
study submitted with `ray job submit`, logging to a real `mlflow server`, read back over REST. The
submitted sweep is an ablation grid (appendix L's λ), so the same job also checks that a grid runs
end to end: one study run per variant under the sweep run, one dataset, the Figure 9 equivalent."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from conftest import job_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, timeout: float = 10.0) -> dict:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read().decode())


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read().decode())


def _wait(url: str, seconds: float) -> None:
    deadline = time.time() + seconds
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except Exception:
            if time.time() > deadline:
                raise
            time.sleep(0.5)


@pytest.fixture(scope="module")
def env():
    return job_env()


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory, env):
    root = tmp_path_factory.mktemp("mlflow")
    port = _free_port()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
            "--backend-store-uri",
            f"sqlite:///{root / 'mlflow.db'}",
            "--artifacts-destination",
            str(root / "artifacts"),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    uri = f"http://127.0.0.1:{port}"
    try:
        _wait(f"{uri}/health", 90)
        yield uri
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


def _stop_head(temp_dir: str) -> None:
    """Stop the Ray processes of this test's head only: ``ray stop`` would kill every Ray of the
    user on the machine (an experiment running beside the tests included)."""
    import os
    import signal

    def ours() -> list[int]:
        pids = []
        for proc in Path("/proc").iterdir():
            try:
                if proc.name.isdigit() and temp_dir.encode() in (proc / "cmdline").read_bytes():
                    pids.append(int(proc.name))
            except OSError:
                continue
        return pids

    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        for pid in ours():
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.time() + wait
        while ours() and time.time() < deadline:
            time.sleep(0.2)


@pytest.fixture(scope="module")
def head_home(tmp_path_factory):
    """The head node's home folder: a submitted job with no --storage keeps its results under it."""
    return tmp_path_factory.mktemp("head-home")


@pytest.fixture(scope="module")
def ray_head(env, head_home):
    import tempfile

    port, dash = _free_port(), _free_port()
    ray = shutil.which("ray") or str(Path(sys.executable).parent / "ray")
    temp_dir = tempfile.mkdtemp(prefix="icprl-ray-", dir="/tmp")  # short: Ray puts sockets under it
    try:
        subprocess.run(
            [
                ray,
                "start",
                "--head",
                "--node-ip-address",
                "127.0.0.1",
                "--port",
                str(port),
                "--num-cpus",
                "2",
                "--include-dashboard=true",
                "--dashboard-host",
                "127.0.0.1",
                "--dashboard-port",
                str(dash),
                "--temp-dir",
                temp_dir,
                # the agents' default ports are taken when another Ray runs on this machine (then the
                # head never gets a job agent: "No available agent to submit job"): free ports
                *(
                    f"--{flag}={_free_port()}"
                    for flag in (
                        "dashboard-agent-listen-port",
                        "dashboard-agent-grpc-port",
                        "runtime-env-agent-port",
                        "metrics-export-port",
                        "ray-client-server-port",
                        "node-manager-port",
                        "object-manager-port",
                    )
                ),
                "--disable-usage-stats",
            ],
            check=True,
            env={**env, "HOME": str(head_home)},  # every Ray process of the head, and so the job's driver
            capture_output=True,
            timeout=120,
        )
        address = f"http://127.0.0.1:{dash}"
        _wait(f"{address}/api/version", 60)
        yield address, ray
    finally:
        _stop_head(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def submitted(ray_head, mlflow_server, head_home, env):
    """The smoke DarkRoom study's λ grid, submitted to the head as a job the README's way (from the
    repo root, ``--working-dir .``, no ``--storage``), logging to the MLflow server."""
    address, ray = ray_head
    store = head_home / "icprl_runs" / "icprl_store"  # the default of a submitted job: the head's home
    cmd = [ray, "job", "submit", "--address", address, "--working-dir", ".", "--", "python",
           "jobs/full_sweep.py", "--preset", "smoke", "--studies", "darkroom_iprl",
           "--tracking-uri", mlflow_server, "--space", "tune_spaces/darkroom_iprl.json",
           "--ablation", "lambda_nonpreferred"]  # fmt: skip
    # the head answers /api/version before its node's job agent is up; under load that took over a
    # minute, and until then a submission is refused with "No available agent" (nothing started)
    deadline = time.time() + 180
    while True:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        if "No available agent to submit job" not in proc.stdout + proc.stderr or time.time() > deadline:
            break
        time.sleep(3)
    return proc, mlflow_server, store


def test_ray_job_submit_smoke_sweep_succeeds(submitted):
    proc, _, store = submitted
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "succeeded" in proc.stdout + proc.stderr
    assert "| method | low | medium | high |  (return, n = 20)" in proc.stdout
    assert f"results in {store}" in proc.stdout  # not Ray's temporary copy of the working dir
    assert len(list(store.glob("trials/*/trial.pkl"))) == 3 and list(store.glob("logs/*/ray.log"))
    assert "TrainController" not in proc.stdout  # the job's console is as readable as a local run's


def _runs(uri: str) -> tuple[list[dict], list[dict]]:
    api = f"{uri}/api/2.0/mlflow"
    exp = _get(f"{api}/experiments/get-by-name?experiment_name=icprl")["experiment"]
    runs = _post(f"{api}/runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 500})["runs"]
    return runs, [{t["key"]: t["value"] for t in r["data"].get("tags", [])} for r in runs]


def _files(uri: str, run_id: str, path: str = "") -> set[str]:
    query = {"run_id": run_id, **({"path": path} if path else {})}
    return {f["path"] for f in _get(f"{uri}/api/2.0/mlflow/artifacts/list?" + urllib.parse.urlencode(query))["files"]}


def test_mlflow_server_holds_parent_child_runs_and_artifacts(submitted):
    proc, uri, _ = submitted
    assert proc.returncode == 0
    runs, tags = _runs(uri)
    sweeps = [r for r, t in zip(runs, tags, strict=True) if t.get("kind") == "sweep"]
    parents = [r for r, t in zip(runs, tags, strict=True) if t.get("kind") == "study"]
    assert len(sweeps) == 1 and len(parents) == 3  # one study run per grid variant
    sweep_id = sweeps[0]["info"]["run_id"]
    assert all(tags[runs.index(p)]["mlflow.parentRunId"] == sweep_id for p in parents)  # sweep -> study -> trials
    assert {"results.md", "results.csv", "figures"} <= _files(uri, sweep_id)
    parent_id = parents[0]["info"]["run_id"]
    children = [t for t in tags if t.get("mlflow.parentRunId") == parent_id]
    assert {t["kind"] for t in children} == {"train", "eval", "summary"}
    assert {t["algo"] for t in children if t["kind"] == "eval"} == {"icpo"}
    assert {"results.md", "results.csv", "returns_by_quality.png"} <= _files(uri, parent_id)
    with urllib.request.urlopen(
        f"{uri}/get-artifact?" + urllib.parse.urlencode({"path": "results.md", "run_uuid": parent_id}), timeout=10
    ) as r:
        text = r.read().decode()  # the paper-shaped table: methods x quality
        assert text.startswith("DarkRoom I-PRL (darkroom_iprl") and "| method | low | medium | high |" in text
        assert "| icpo | " in text


def test_ablation_grid_variants_share_one_dataset_and_get_figure_9(submitted):
    proc, uri, store = submitted
    assert proc.returncode == 0
    runs, tags = _runs(uri)
    parents = [(r, t) for r, t in zip(runs, tags, strict=True) if t.get("kind") == "study"]
    params = [{p["key"]: p["value"] for p in r["data"].get("params", [])} for r, _ in parents]
    assert sorted(p["train.lam"] for p in params) == ["0.1", "1.0", "5.0"]
    assert all(p["algos"] == '["icpo"]' for p in params)
    assert {t["variant"] for _, t in parents} == {"train.lam=0.1", "train.lam=1.0", "train.lam=5.0"}
    assert all(t["ablation"] == "lambda_nonpreferred" for _, t in parents)
    (sweep_id,) = [r["info"]["run_id"] for r, t in zip(runs, tags, strict=True) if t.get("kind") == "sweep"]
    assert "figures/fig9_ablation.png" in _files(uri, sweep_id, "figures")  # ICPO by lambda (Figure 9)
    datasets = [d for d in (store / "datasets").iterdir() if not d.name.startswith(".")]
    assert len(datasets) == 1  # built once, reused by every variant
