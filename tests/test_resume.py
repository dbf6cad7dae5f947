"""A smoke sweep killed part-way finishes with --resume without redoing the trials that had finished;
in the resumed sweep one trial's process dies after its fit, and Tune's retry reuses that fit. A packed
sweep's trial (several fits on one TorchTrainer) dies after its fits, and its retry reuses them all."""

from __future__ import annotations

import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
from conftest import fresh_copy, job_env
from mlflow.tracking import MlflowClient

SETS = ["--set", "train.max_steps=24", "--set", "eval.action_selection=sample"]
"""Two settings changed with ``--set`` in both sweeps below (so their tables can be compared)."""
TABLE = re.compile(r"^\| (?:dpt|dp2t|icpo) \|.*$", re.M)


class Resumed(NamedTuple):
    repo: Path
    finished: list[str]
    """Its trials whose records were written before the kill."""
    stamps: dict[Path, int]
    out: str
    """What the resumed sweep printed."""


@pytest.fixture(scope="module")
def resumed(tmp_path_factory) -> Resumed:
    """An unpacked smoke sweep (one fit per trial, as the laptop and paper presets run) from a fresh copy
    with the default locations, SIGKILLed with its Ray after its first trial; then the same command with
    ``--resume``, in which the ICPO trial's first attempt kills its own process right after its fit."""
    tmp_path = tmp_path_factory.mktemp("resume")
    repo = fresh_copy(tmp_path / "repo")
    env = job_env()
    store = repo / "icprl_store"
    cmd = [sys.executable, "jobs/full_sweep.py", "--preset", "smoke", "--studies", "darkroom_iprl", *SETS,
           "--set", "pack_fits=false"]  # fmt: skip
    first = subprocess.Popen(
        cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    deadline, seen = time.time() + 600, []
    for line in first.stdout:
        seen.append(line)
        if "trial finished: " in line:
            break
        assert time.time() < deadline, "the first trial never finished"
    os.killpg(first.pid, signal.SIGKILL)  # the driver and the Ray it started, mid-sweep
    first.wait(timeout=60)
    # the trials whose record was committed before the kill (one, or two that ended together)
    records = {f: pickle.loads(f.read_bytes())["job"] for f in sorted((store / "trials").glob("*/trial.pkl"))}
    assert 1 <= len(records) < 3, "".join(seen[-60:])
    finished = [f"{algo} seed {seed}" for algo, seed in records.values()]
    stamps = {f: f.stat().st_mtime_ns for f in records}
    crash = {**env, "ICPRL_CRASH_AFTER_FIT": "darkroom_iprl/icpo/0"}
    proc = subprocess.run(cmd + ["--resume"], cwd=repo, env=crash, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return Resumed(repo, finished, stamps, proc.stdout)


@pytest.mark.slow
def test_killed_sweep_resumes_without_redoing_finished_fits(resumed):
    repo, finished, stamps, out = resumed.repo, resumed.finished, resumed.stamps, resumed.out
    uri, store = f"sqlite:///{repo / 'mlflow.db'}", repo / "icprl_store"
    # the trials recorded before the kill (a trial that was writing its record as the driver died
    # may have finished too: Ray's worker processes outlive the driver by a moment)
    (reused,) = re.findall(r"darkroom_iprl: \d trial\(s\) finished before, not run again: (.*)", out)
    assert set(finished) <= set(reused.split(", "))
    for job in reused.split(", "):
        assert f"trial started: darkroom_iprl {job}" not in out
    # the start line prices them (and any fit that finished unevaluated) at their evaluation, the rest at
    # the model's time scaled by how long the recorded ones took
    line = re.search(
        r"estimated time: .*fits: (\d+) reused by --resume, their evaluation only(, the other (\d+) at)?", out
    )
    assert line and int(line[1]) >= len(reused.split(", ")) and int(line[1]) + int(line[3] or 0) == 3, out[:3000]
    assert {f: f.stat().st_mtime_ns for f in stamps} == stamps  # their records were not rewritten
    assert "| method | low | medium | high |  (return, n = 20)" in out
    assert "icpo seed 0" not in reused  # the grid's third trial: never among the first two
    assert "trial darkroom_iprl icpo seed 0: retrying after a failure" in out
    (log,) = re.findall(r"Ray's own output: (\S+)", out)  # what the trial processes printed
    ray_log = Path(log).read_text()
    assert "crash_after_fit: killing the trial process" in ray_log
    assert "[darkroom_iprl icpo seed 0] reusing the finished fit" in ray_log
    icpo_runs = list((store / "ray_results").glob("darkroom-iprl-icpo-s0-*"))
    fits = [d for d in icpo_runs[0].glob("checkpoint_*") if d.is_dir()]
    assert len(icpo_runs) == 1 and len(fits) == 1  # fitted once, evaluated by the retry
    assert len(list((store / "trials").glob("*/trial.pkl"))) == 3
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'study'")
    assert [p.info.status for p in parents] == ["FINISHED"]  # the killed run logged no study half-way
    sweeps = {r.info.status: r for r in client.search_runs([exp.experiment_id], "tags.kind = 'sweep'")}
    assert set(sweeps) == {"KILLED", "FINISHED"}  # the killed driver's sweep run, closed by the resume
    assert sweeps["KILLED"].data.tags["resumed_by"] == sweeps["FINISHED"].info.run_id
    assert parents[0].data.tags["mlflow.parentRunId"] == sweeps["FINISHED"].info.run_id
    # the --set values are the run's settings: in its params, its fits and its sweep's tag
    assert (
        parents[0].data.params["train.max_steps"] == "24"
        and parents[0].data.params["eval.action_selection"] == "sample"
    )
    assert (
        sweeps["FINISHED"].data.tags["overrides"] == "train.max_steps=24 eval.action_selection=sample pack_fits=false"
    )
    trains = client.search_runs([exp.experiment_id], "tags.kind = 'train'")
    assert {int(m.step) for t in trains for m in client.get_metric_history(t.info.run_id, "val_loss")} == {15, 24}
    datasets = [d for d in (store / "datasets").iterdir() if not d.name.startswith(".")]
    assert len(datasets) == 1


@pytest.mark.slow
def test_a_packed_trial_killed_after_its_fits_reuses_them_all(tmp_path, resumed):
    """The smoke preset packs its fits (``pack_fits``): DarkRoom I-PRL's three jobs go into one trial.
    Its process dies after the fits; its retry trains nothing, evaluates all three from their
    checkpoints, and the tables equal the unpacked, killed and resumed sweep's of the same settings."""
    repo = fresh_copy(tmp_path / "repo")
    env = {**job_env(), "ICPRL_CRASH_AFTER_FIT": "darkroom_iprl/icpo/0"}
    base = [sys.executable, "jobs/full_sweep.py", "--preset", "smoke", "--studies", "darkroom_iprl", *SETS]
    proc = subprocess.run(base, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "retrying after a failure" in out
    (log,) = re.findall(r"Ray's own output: (\S+)", out)
    ray_log = Path(log).read_text()
    assert "crash_after_fit: killing the trial process" in ray_log
    for algo in ("dpt", "dp2t", "icpo"):
        assert f"[darkroom_iprl {algo} seed 0] reusing the finished fit" in ray_log
    store = repo / "icprl_store"
    # each packed fit's checkpoint moved to its own run's folder, as a lone fit leaves it; the pack's is gone
    assert not list((store / "ray_results").glob("*-pack*"))
    recs = [pickle.loads(f.read_bytes()) for f in (store / "trials").glob("*/trial.pkl")]
    assert sorted(r["job"] for r in recs) == [("dp2t", 0), ("dpt", 0), ("icpo", 0)]
    for r in recs:
        ck = Path(r["checkpoint"])
        assert ck.parent.parent == store / "ray_results"
        assert [d.name for d in ck.parent.glob("checkpoint_*") if d.is_dir()] == [ck.name]  # fitted once
        assert (store / "trials" / ck.parent.name / "trial.pkl").is_file()  # the record's folder: the same name
    assert TABLE.findall(out) and TABLE.findall(out) == TABLE.findall(resumed.out)
