"""Object-store storage (``--storage s3://...``) against a real S3 server (moto's) on loopback.

Every S3 call goes over HTTP through pyarrow's S3 client (and Ray Train's and Tune's, which use the
same), exactly as against AWS; the endpoint comes from ``AWS_ENDPOINT_URL``.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess

import pytest
import ray
from conftest import job_env, sweep_command

from icprl.behavior import sac_experts
from icprl.behavior.expert import Expert
from icprl.config import MetaWorldConfig, SACConfig
from icprl.runtime import cluster, experts
from icprl.runtime import data as ray_data
from icprl.runtime import trials as records
from icprl.store import io, storage
from icprl.studies import darkroom_iprl
from icprl.tasks import metaworld_reach as mw

BUCKET = "icprl-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on loopback with one bucket; the AWS_* variables point every client at it
    (this process and the Ray workers it starts, which inherit its environment)."""
    boto3 = pytest.importorskip("boto3")
    server_mod = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per S3 request otherwise
    port = _free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_EC2_METADATA_DISABLED": "true",
        "ICPRL_CACHE": str(tmp_path_factory.mktemp("cache")),
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"]).create_bucket(Bucket=BUCKET)
    yield env
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


def test_refs_files_and_folders_round_trip(s3, tmp_path):
    root = storage.root(f"s3://{BUCKET}/unit/")
    assert root == f"s3://{BUCKET}/unit" and storage.join(root, "a", "b") == f"s3://{BUCKET}/unit/a/b"
    with pytest.raises(storage.StorageError, match="'relative/dir' is a relative path"):
        storage.root("relative/dir")  # resolved at the CLI (icprl.locations), never against a cwd
    with pytest.raises(storage.StorageError, match="query parameters"):
        storage.root(f"s3://{BUCKET}/x?endpoint_override=localhost")
    with pytest.raises(storage.StorageError, match="nosuch://b/k"):
        storage.filesystem("nosuch://b/k")

    storage.write_bytes(storage.join(root, "f.bin"), b"abc")
    assert storage.read_bytes(storage.join(root, "f.bin")) == b"abc"
    with pytest.raises(storage.StorageError, match="missing.bin: no such file"):
        storage.read_bytes(storage.join(root, "missing.bin"))

    src = tmp_path / "folder"
    (src / "sub").mkdir(parents=True)
    (src / "sub" / "x.txt").write_text("x")
    (src / io.MANIFEST).write_text("{}")
    ref = storage.publish(src, storage.join(root, "folder"), last=io.MANIFEST)
    assert storage.subdirs(root) == ["folder"] and storage.files(ref) == [storage.join(ref, io.MANIFEST)]
    copy = storage.local(ref, last=io.MANIFEST)
    assert copy.is_relative_to(s3["ICPRL_CACHE"]) and (copy / "sub" / "x.txt").read_text() == "x"
    assert storage.local(ref) == copy  # downloaded once

    # a folder whose completion mark never arrived (a killed upload) is refused, by name
    storage.write_bytes(storage.join(root, "partial", "part-0.parquet"), b"...")
    with pytest.raises(storage.StorageError, match=r"partial: no manifest.json"):
        storage.local(storage.join(root, "partial"), last=io.MANIFEST)
    storage.delete(storage.join(root, "partial"))
    assert not storage.exists(storage.join(root, "partial", "part-0.parquet"))


@pytest.fixture(scope="module")
def ray_local(s3):
    cluster.init_ray(num_cpus=2)  # after the AWS_* variables: the workers inherit them
    yield
    ray.shutdown()


def test_ray_data_writes_a_dataset_to_the_bucket(s3, ray_local, smoke_cfg, smoke_dataset):
    plan = darkroom_iprl.STUDY.data(smoke_cfg, {}, lambda s: None)
    root = f"s3://{BUCKET}/datasets"
    ref = ray_data.build_at(plan, root, workers=2)
    assert ref == f"{root}/{plan.digest}" and storage.exists(storage.join(ref, io.MANIFEST))
    assert not [d for d in storage.subdirs(root) if d.startswith(".tmp-")]  # staging removed
    # the same rows as the in-process writer's, read back from this node's copy
    assert io.content_hash(ref) == io.content_hash(smoke_dataset)
    assert ray_data.build_at(plan, root) == ref  # complete: reused, not rebuilt


def test_experts_are_trained_into_the_bucket_and_loaded_from_it(s3, ray_local):
    m = MetaWorldConfig(
        horizon=20, n_tasks=4, n_test_tasks=1, n_val_tasks=1, sac=SACConfig(max_steps=100, eval_every=50)
    )
    task = mw.task_vectors(m.env_name, m.n_tasks, m.split_seed)[:1]
    root = f"s3://{BUCKET}/experts"
    lines: list[str] = []
    paths = experts.train_experts(m, task, root, lines.append)
    ref = paths[0]
    assert ref == f"{root}/{sac_experts.expert_digest(m, task[0])}" and io.is_complete(ref)
    assert not list((storage.cache_dir() / "staging").glob("*"))  # the local staging folder is gone
    expert = Expert.load(ref)  # through this node's copy
    assert expert.manifest["hash"] == storage.name(ref) and set(expert.actors) == {
        f"{f:g}" for f in m.checkpoint_fractions
    }
    lines.clear()
    assert experts.train_experts(m, task, root, lines.append) == paths
    assert lines == [f"experts: 1 cached, 0 to train under {root}"]


@pytest.mark.slow
def test_smoke_study_runs_on_the_bucket(s3, tmp_path, smoke_cfg):
    """The sweep job with ``--storage s3://...``: data from Ray Data tasks, Ray Train checkpoints,
    Tune state and trial records all on the bucket; evaluation reads them back, and so do
    ``--resume``'s readers (``read_trial``, ``finished_checkpoint``; the kill-and-resume path
    itself is tests/test_resume.py's)."""
    uri = f"s3://{BUCKET}/store"
    cmd = sweep_command(tmp_path, f"sqlite:///{tmp_path / 'mlflow.db'}", "--studies", "darkroom_iprl", "--storage", uri)
    env = {**job_env(), **s3}
    first = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "Results (mean ± 95% CI" in first.stdout
    assert not (tmp_path / "store").exists()  # nothing went to the local default
    trials = storage.subdirs(storage.join(uri, "trials"))
    n = len(smoke_cfg.algos) * len(smoke_cfg.seeds)
    assert len(trials) == n
    for t in trials:
        rec = records.read_trial(uri, t)
        assert rec["checkpoint"].startswith(f"{uri}/ray_results/{t}/checkpoint_")
    assert records.finished_checkpoint(uri, trials[0]) == records.read_trial(uri, trials[0])["checkpoint"]
    assert storage.subdirs(storage.join(uri, "tune"))
