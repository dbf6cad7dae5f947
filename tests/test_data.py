"""Context datasets: Parquet round trip, schema errors, reuse, atomicity, determinism, the Ray path."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import ray

from icprl.datasets import build, loader
from icprl.runtime import cluster
from icprl.runtime import data as ray_data
from icprl.store import io, schema
from icprl.studies import darkroom_iprl
from icprl.tasks import darkroom as dr


def test_pyarrow_alone_reads_every_file(smoke_dataset, smoke_cfg):
    manifest = json.loads((smoke_dataset / "manifest.json").read_text())
    h, q = smoke_cfg.env.horizon, manifest["dims"]["n_queries"]
    for table in schema.TABLES:
        tab = pq.read_table(smoke_dataset / table)  # plain pyarrow, no icprl or Ray code
        assert tab.num_rows == manifest["row_counts"][table]
        obs = schema.column_numpy(tab, "obs")
        assert obs.shape == (tab.num_rows, h, 2)
        assert schema.column_numpy(tab, "query_obs").shape == (tab.num_rows, q, 2)
        assert obs.min() >= 0 and obs.max() <= smoke_cfg.env.size - 1


def test_iprl_rows_follow_the_preferred_action(smoke_dataset, smoke_cfg):
    tab = io.read_table(smoke_dataset, "iprl", "train")
    obs, nxt = schema.column_numpy(tab, "obs").astype(int), schema.column_numpy(tab, "next_obs").astype(int)
    a, b = schema.column_numpy(tab, "action_a"), schema.column_numpy(tab, "action_b")
    y = schema.column_numpy(tab, "label")
    chosen = np.where(y == 1, a, b)
    n, h = chosen.shape
    stepped = dr.step_states(obs.reshape(-1, 2), chosen.reshape(-1).astype(int), smoke_cfg.env.size)
    np.testing.assert_array_equal(stepped.reshape(n, h, 2), nxt)
    np.testing.assert_array_equal(obs[:, 1:], nxt[:, :-1])
    # labels are informative: with A* gaps of 1-2 the preferred action has the higher advantage mostly
    goals = schema.column_numpy(tab, "task").astype(int)
    steps_left = np.tile(h - np.arange(h), n)
    adv = dr.optimal_advantage(obs.reshape(-1, 2), np.repeat(goals, h, 0), steps_left, smoke_cfg.env.size)
    rows = np.arange(n * h)
    da = adv[rows, a.reshape(-1)] - adv[rows, b.reshape(-1)]
    assert (y.reshape(-1)[da > 0] == 1).mean() > 0.7
    assert (y.reshape(-1)[da < 0] == 0).mean() > 0.7
    qa = schema.column_numpy(tab, "query_action")
    qo = schema.column_numpy(tab, "query_obs").astype(int)
    np.testing.assert_array_equal(
        qa.reshape(-1), dr.optimal_action(qo.reshape(-1, 2), np.repeat(goals, qa.shape[1], 0))
    )


def test_splits_and_qualities(smoke_dataset, smoke_cfg):
    m = io.read_manifest(smoke_dataset)
    assert set(m["splits"]) == {"train", "val", "test"}
    assert len(m["splits"]["test"]) == smoke_cfg.env.n_test_tasks
    assert not set(m["splits"]["test"]) & set(m["splits"]["train"] + m["splits"]["val"])
    for q in ("low", "medium", "high"):
        assert {"p", "measured_fraction", "target"} <= set(m["calibration"][q])
    test = io.read_table(smoke_dataset, "dpt", "test")
    assert sorted(set(test.column("quality").to_pylist())) == ["high", "low", "medium"]
    batch, meta = loader.load(smoke_dataset, "dpt", "test")
    assert len(batch) == test.num_rows and batch.action is not None and batch.action_a is None


def test_reuse_same_config(tmp_path, smoke_cfg):
    plan = build.plan(smoke_cfg.env, smoke_cfg.data)
    first = build.write_local(plan, tmp_path)
    stamp = (first / "manifest.json").stat().st_mtime_ns
    again = build.write_local(build.plan(smoke_cfg.env, smoke_cfg.data), tmp_path)
    assert again == first and (first / "manifest.json").stat().st_mtime_ns == stamp
    other = dataclasses.replace(smoke_cfg.data, seed=1)
    assert build.plan(smoke_cfg.env, other).digest != plan.digest


def test_same_seed_same_content_hash(tmp_path, smoke_cfg):
    a = build.write_local(build.plan(smoke_cfg.env, smoke_cfg.data), tmp_path / "a")
    b = build.write_local(build.plan(smoke_cfg.env, smoke_cfg.data), tmp_path / "b")
    assert io.content_hash(a) == io.content_hash(b)
    c = build.write_local(build.plan(smoke_cfg.env, dataclasses.replace(smoke_cfg.data, seed=5)), tmp_path / "c")
    assert io.content_hash(c) != io.content_hash(a)


def test_wrong_schema_names_file_and_column(tmp_path, smoke_dataset):
    ds = tmp_path / "ds"
    shutil.copytree(smoke_dataset, ds)
    victim = sorted((ds / "iprl").glob("*.parquet"))[0]
    tab = pq.read_table(victim)
    bad = tab.set_column(
        tab.schema.get_field_index("label"), "label", pa.array([[0.5] * 3] * tab.num_rows, type=pa.list_(pa.float64()))
    )
    pq.write_table(bad, victim)
    with pytest.raises(io.DatasetError, match=rf"{victim.name}.*column 'label'"):
        io.read_table(ds, "iprl")
    pq.write_table(tab.drop_columns(["query_obs"]), victim)
    with pytest.raises(io.DatasetError, match=rf"{victim.name}.*missing column 'query_obs'"):
        io.read_table(ds, "iprl")


def test_wrong_version_names_manifest_field(tmp_path, smoke_dataset):
    ds = tmp_path / "ds"
    shutil.copytree(smoke_dataset, ds)
    m = json.loads((ds / "manifest.json").read_text())
    m["schema_version"] = 999
    (ds / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(io.DatasetError, match=r"manifest.json.*'schema_version' is 999"):
        io.read_table(ds, "dpt")


def test_incomplete_directory_is_never_read(tmp_path, smoke_cfg):
    plan = build.plan(smoke_cfg.env, smoke_cfg.data)
    tmp = io.new_tmp_dir(tmp_path, plan.digest)  # a writer that died before its commit
    (tmp / "iprl").mkdir()
    assert not io.is_complete(io.final_dir(tmp_path, plan.digest))
    with pytest.raises(io.DatasetError, match="no manifest"):
        io.read_table(tmp, "iprl")
    out = build.write_local(plan, tmp_path)
    assert io.is_complete(out) and out.name == plan.digest
    # a staging folder of a live writer (this process) is left alone
    assert tmp.exists()


@pytest.fixture(scope="module")
def local_ray():
    cluster.init_ray(num_cpus=2)
    yield
    ray.shutdown()


def test_ray_data_path_matches_local_path(tmp_path, smoke_cfg, smoke_dataset, local_ray):
    plan = darkroom_iprl.STUDY.data(smoke_cfg, {}, lambda s: None)
    out = ray_data.build_at(plan, tmp_path, workers=2)
    assert io.read_manifest(out)["row_counts"] == io.read_manifest(smoke_dataset)["row_counts"]
    assert io.content_hash(out) == io.content_hash(smoke_dataset)
    assert ray_data.build_at(plan, tmp_path) == out  # reused, not rebuilt
    assert not list(tmp_path.glob(".tmp-*"))


def _max_overlap(spans: list[tuple[float, float]]) -> int:
    running = peak = 0
    for _, step in sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans]):
        running += step
        peak = max(peak, running)
    return peak


def test_ray_data_runs_at_most_workers_shards_at_once(tmp_path, local_ray):
    """One task more than ``workers`` is submitted (it waits in Ray's queue, not on the driver), and each
    asks for its share of the CPUs, so ``workers=1`` on two CPUs still generates one shard at a time."""
    log = tmp_path / "spans"
    log.mkdir()

    def make(i: int) -> pa.Table:
        start = time.time()
        time.sleep(0.3)
        (log / f"{i}").write_text(json.dumps([os.getpid(), start, time.time()]))
        return pa.table({"shard": [i]})

    for workers in (1, 2):
        for f in log.iterdir():
            f.unlink()
        out = ray_data.build_tables(
            f"w{workers}",
            tmp_path / "data",
            {"t": list(range(6))},
            make,
            lambda c, s: {"schema_version": schema.SCHEMA_VERSION, "row_counts": c},
            workers,
        )
        assert io.read_manifest(out)["row_counts"] == {"t": 6}
        spans = [json.loads(f.read_text()) for f in log.iterdir()]
        assert len(spans) == 6 and len({pid for pid, _, _ in spans}) <= workers, spans
        assert _max_overlap([(a, b) for _, a, b in spans]) == workers, spans


@ray.remote(num_cpus=1)
def _pid() -> int:
    return os.getpid()


@ray.remote(num_cpus=1)
class _Holder:
    def ping(self) -> int:
        return 1


def test_an_idle_worker_outlives_actors_that_hold_every_cpu(local_ray):
    """Ray keeps only as many idle workers as there are free CPUs by default: while the SAC experts' two
    actors held a laptop's 2 CPUs, it killed the DarkRoom data's workers and the Meta-World data paid two
    new ones. Our local Ray keeps one idle worker per CPU, so the next tasks run in the same processes."""
    first = set(ray.get([_pid.remote() for _ in range(2)]))
    holders = [_Holder.remote() for _ in range(2)]
    ray.get([h.ping.remote() for h in holders])
    time.sleep(3)  # Ray kills idle workers beyond its limit once they have been idle for 1 s
    for h in holders:
        ray.kill(h)
    again = set(ray.get([_pid.remote() for _ in range(2)]))
    assert again & first, (first, again)


@ray.remote(num_cpus=1)
def _env(names: tuple[str, ...]) -> dict[str, str | None]:
    return {n: os.environ.get(n) for n in names}


def test_local_workers_inherit_our_variables_without_a_runtime_env(local_ray, monkeypatch):
    """A local Ray's workers get the variables through the environment it starts with (a runtime_env
    started each worker through Ray's runtime-env setup: twice the CPU); this process keeps its own."""
    seen = ray.get(_env.remote(("OMP_NUM_THREADS", "PYTHONHASHSEED", "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER")))
    assert seen == {"OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0", "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0"}
    assert not ray.get_runtime_context().runtime_env.get("env_vars")
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("PYTHONHASHSEED", raising=False)
    with cluster._environment({"OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}):
        assert (os.environ["OMP_NUM_THREADS"], os.environ["PYTHONHASHSEED"]) == ("1", "0")
    assert os.environ["OMP_NUM_THREADS"] == "7" and "PYTHONHASHSEED" not in os.environ


def test_online_share_contexts_look_like_an_online_window(tmp_path, smoke_cfg):
    """``data.online_share``: that share of each pretraining task's contexts pairs two mixture draws and
    crosses a reset; the rest, the held-out contexts and (at 0) the dataset's name are eq. 2's."""
    data = dataclasses.replace(smoke_cfg.data, online_share=0.5)
    plan = build.plan(smoke_cfg.env, data)
    assert plan.digest != build.plan(smoke_cfg.env, smoke_cfg.data).digest
    assert build.plan(smoke_cfg.env, dataclasses.replace(data, online_share=0.0)).digest == (
        build.plan(smoke_cfg.env, smoke_cfg.data).digest
    )  # at its default the setting names nothing differently: old stores keep their datasets and fits
    path = build.write_local(plan, tmp_path)
    assert io.read_manifest(path)["data"]["online_share"] == 0.5
    tab = io.read_table(path, "iprl", "train")
    h, size = smoke_cfg.env.horizon, smoke_cfg.env.size
    obs, nxt = schema.column_numpy(tab, "obs").astype(int), schema.column_numpy(tab, "next_obs").astype(int)
    a, b, y = (schema.column_numpy(tab, c) for c in ("action_a", "action_b", "label"))
    ctx = np.asarray(tab.column("context_idx").to_pylist())
    on = ctx < round(0.5 * smoke_cfg.data.contexts_per_task)
    assert 0 < on.sum() < len(on)
    # every step still follows the preferred action, online contexts included
    stepped = dr.step_states(obs.reshape(-1, 2), np.where(y == 1, a, b).reshape(-1).astype(int), size)
    np.testing.assert_array_equal(stepped.reshape(nxt.shape), nxt)
    # eq. 2's contexts are one episode; most online ones jump once, at the reset, where s' is not the next s
    jumps = (obs[:, 1:] != nxt[:, :-1]).any(-1).sum(1)
    assert (jumps[~on] == 0).all() and set(jumps[on]) <= {0, 1} and (jumps[on] == 1).mean() > 0.5
    # the second action of an online pair is a mixture draw: it is optimal as often as the first
    goals = np.repeat(schema.column_numpy(tab, "task").astype(int), h, 0)
    best = dr.optimal_action(obs.reshape(-1, 2), goals).reshape(obs.shape[:2])
    fa, fb = (a == best)[on].mean(), (b == best)[on].mean()
    assert abs(fa - fb) < 0.05 and (b == best)[~on].mean() < fa - 0.1
    test = io.read_table(path, "iprl", "test")  # held-out contexts: always eq. 2's
    to, tn = schema.column_numpy(test, "obs").astype(int), schema.column_numpy(test, "next_obs").astype(int)
    np.testing.assert_array_equal(to[:, 1:], tn[:, :-1])
