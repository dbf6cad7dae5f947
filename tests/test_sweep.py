"""The sweep level on its own: the combined table from each study's result, its CSV round trip, the
figures, and the sweep run's resume bookkeeping in a real MLflow store."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from icprl import studies
from icprl.config import QUALITIES, TrackingConfig, TrainConfig, preset, to_dict
from icprl.report import figures, tables
from icprl.report.records import ResultRow
from icprl.report.summaries import Curve, regret_rows
from icprl.runtime import trials
from icprl.studies import darkroom_iprl
from icprl.tracking import log as sweep


def _returns(study: str, variant: str, env: str, setting: str, algos: tuple[str, ...], bonus: float) -> list[ResultRow]:
    return [
        ResultRow(
            study,
            variant,
            env,
            setting,
            algo,
            q,
            "return",
            10.0 * i + bonus,
            8.5 * i + bonus,
            11.5 * i + bonus,
            10.0 * i + bonus,
            60,
            5.0 * i,
            94.47,
        )
        for algo in algos
        for i, q in enumerate(QUALITIES, start=1)
    ]


def _bandits() -> list[Curve]:
    h = np.linspace(0.4, 0.1, 200)
    return [
        Curve(algo, kind, h * (1.5 if algo == "behavior" else 1.0), h - 0.02, h + 0.02, h, 40)
        for algo in ("icpo", "dts", "behavior")
        for kind in ("uniform", "dirichlet", "dts")
    ]


def test_table_rows_csv_round_trip_and_figures(tmp_path):
    mw = _returns("metaworld_iprl", "default", "metaworld_reach", "iprl", ("icpo", "behavior"), 0.0)
    rows = (
        _returns("darkroom_iprl", "train.lam=0.1", "darkroom", "iprl", ("dp2t", "icpo"), 0.0)
        + _returns("darkroom_iprl", "train.lam=5.0", "darkroom", "iprl", ("dp2t", "icpo"), 3.0)
        + _returns("darkroom_tprl", "default", "darkroom", "tprl", ("dp2t", "icrg"), 0.0)
        + [ResultRow("darkroom_tprl", "default", "darkroom", "tprl", "icrg", "all", "pref_accuracy",
                     0.83, 0.8, 0.86, 0.84, 3, math.nan, 1.0)]
        + mw
        + [ResultRow("metaworld_iprl", "default", "metaworld_reach", "iprl", "sac_scratch", "-", "return",
                     1022.4, 1022.4, 1022.4, 1022.4, 3, math.nan, 827.5)]
        + regret_rows("dueling_bandit", "default", "dueling_bandit", "iprl", _bandits())
    )  # fmt: skip
    regret = {r.metric: r for r in rows if r.study == "dueling_bandit" and (r.algo, r.quality) == ("icpo", "dts")}
    assert list(regret) == [
        "weak_regret@h10",
        "weak_regret@h50",
        "weak_regret@h100",
        "weak_regret@h200",
    ]  # Figure 7's h
    last, h10 = regret["weak_regret@h200"], regret["weak_regret@h10"]
    assert last.mean == 0.1 and abs(last.behavior - 0.15) < 1e-12
    assert abs(h10.mean - np.linspace(0.4, 0.1, 200)[9]) < 1e-12 and abs(h10.behavior - 1.5 * h10.mean) < 1e-12
    assert not any(r.study == "dueling_bandit" and r.algo == "behavior" for r in rows)  # it is the column

    md, csv_path = tables.write_tables(rows, tmp_path)
    back = tables.read_csv(csv_path)
    assert len(back) == len(rows)
    for a, b in zip(back, rows, strict=True):
        assert a.study == b.study and a.n == b.n and (a.mean == b.mean or (math.isnan(a.mean) and math.isnan(b.mean)))
    assert (
        "| darkroom_tprl | default | darkroom | tprl | icrg | all | pref_accuracy | 0.83 [0.8, 0.86] | 0.84 | 3 |"
        in md.read_text()
    )

    curves = [{(c.algo, c.kind): (c.mean, c.ci_low, c.ci_high) for c in _bandits()}]
    titles = {"darkroom_iprl": "DarkRoom I-PRL"}
    made = {p.name for p in figures.figures(rows, titles, curves, tmp_path / "figures", "smoke")}
    # Figure 9 because DarkRoom I-PRL ran two variants; the SAC-from-scratch row (quality "-") is no bar
    assert made == {"fig2_iprl.png", "fig3_tprl.png", "fig7_bandits.png", "fig9_ablation.png"}
    assert all((tmp_path / "figures" / m).stat().st_size > 10_000 for m in made)
    # online variants: return against the queries each asked (a budget grid spreads them along x)
    k = np.arange(1, 6)
    asked = [("darkroom_iprl_online", {(f"online.queries_per_episode={q}", "icpo"): (q * k, 10 * k, 9 * k, 11 * k)})
             for q in (5, 100)]  # fmt: skip
    again = figures.figures(rows, titles, curves, tmp_path / "again", "smoke", asked)
    assert (tmp_path / "again" / "fig_online_queries.png") in again


def test_resumed_sweep_closes_the_killed_run(tmp_path):
    cfg = TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    key = sweep.sweep_key({"preset": "smoke", "studies": ["darkroom_iprl"]})
    assert key != sweep.sweep_key({"preset": "smoke", "studies": ["dueling_bandit"]})
    killed = sweep.open_sweep(cfg, "icprl", "sweep-a", key, {"preset": "smoke"}, resume=False)
    other = sweep.open_sweep(cfg, "icprl", "sweep-b", "another", {"preset": "smoke"}, resume=False)
    fresh = sweep.open_sweep(cfg, "icprl", "sweep-c", key, {"preset": "smoke"}, resume=True)
    sweep.close_sweep(cfg, "icprl", fresh, [], [], {}, tmp_path / "out", "smoke", {"sweep_seconds": 1.0})
    client = MlflowClient(tracking_uri=cfg.tracking_uri)
    k, o, f = (client.get_run(r) for r in (killed, other, fresh))
    assert k.info.status == "KILLED" and k.data.tags["resumed_by"] == fresh
    assert o.info.status == "RUNNING" and "resumed_by" not in o.data.tags  # another sweep is left alone
    assert f.info.status == "FINISHED" and f.data.tags["resumes"] == killed and f.data.metrics["sweep_seconds"] == 1.0


def test_sweep_cli_refuses_bad_input_before_starting_anything(tmp_path):
    import subprocess
    import sys

    from conftest import job_env

    job = [sys.executable, str(Path(__file__).resolve().parents[1] / "jobs" / "full_sweep.py")]
    for extra, message in (
        (["--storage", "nosuch://bucket/icprl"], "--storage: storage 'nosuch://bucket/icprl': cannot open it"),
        (["--storage", "s3://bucket/icprl?endpoint_override=x"], "query parameters are not supported"),
        (["--studies", "darkroom_iprl,nope"], "--studies 'darkroom_iprl,nope': unknown ['nope']"),
    ):
        proc = subprocess.run(job + extra, cwd=tmp_path, env=job_env(), capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and message in proc.stderr
    assert list(tmp_path.iterdir()) == []  # no store, no MLflow database written


def test_trials_refuse_a_fit_without_train_workers():
    """Train's local mode (num_workers=0) raises inside a Tune trial: refused up front, by study."""
    batch = trials.TrialBatch(
        {}, [("dpt", 0)], "nowhere", "cpu", darkroom_iprl.STUDY, TrainConfig(num_workers=0), {}, print
    )
    with pytest.raises(ValueError, match=r"darkroom_iprl: train.num_workers = 0"):
        trials.run_trials([batch])


def test_packs_put_every_job_in_one_trial_in_order():
    grid = [{"run_name": f"r{i}"} for i in range(5)]
    assert trials.packs(grid, pack=False) == [[g] for g in grid]
    assert trials.packs(grid, pack=True) == [grid]
    assert trials.packs(grid[:1], pack=True) == [grid[:1]]
    assert trials.packs([], pack=True) == []  # never an empty pack


def test_unpacked_trials_start_longest_first_as_the_estimate_schedules_them():
    """The laptop DarkRoom studies: T-PRL's ICRG fits (three stages, about 42 min each by the estimate)
    go ahead of its DP²T fits (8 min) and of I-PRL's, ICPO's (5.5 min: its 50 queries a row) before
    DPT's (4 min); the smoke preset's fits tie in whole minutes, so they keep the sweep's order."""
    cfg = to_dict(preset("laptop"))

    def batch(c: dict, name: str, algos: tuple[str, ...], seeds: tuple[int, ...], tag: str) -> trials.TrialBatch:
        jobs = [(a, s) for a in algos for s in seeds]
        names = {j: f"{tag}{j[0]}-{j[1]}" for j in jobs}
        return trials.TrialBatch(c, jobs, "nowhere", "cpu", studies.get(name), TrainConfig(), names, print)

    batches = [
        batch(cfg, "darkroom_iprl", ("dpt", "icpo"), (0, 1), "i-"),
        batch(cfg, "darkroom_tprl", ("dp2t", "icrg"), (0, 1), "t-"),
    ]
    grid = [
        {"batch": i, "algo": j[0], "seed": j[1], "run_name": b.names[j]} for i, b in enumerate(batches) for j in b.jobs
    ]
    order = [g["run_name"] for g in trials.longest_first(grid, batches)]
    assert order[:4] == ["t-icrg-0", "t-icrg-1", "t-dp2t-0", "t-dp2t-1"], order
    assert order[4:] == ["i-icpo-0", "i-icpo-1", "i-dpt-0", "i-dpt-1"], order
    planned = trials.planned_seconds(batches)  # the console's ETA reads the same prices
    assert planned["t-icrg-0"] > 4 * planned["t-dp2t-0"] > 4 * planned["i-dpt-0"] > 0, planned
    small = [batch(to_dict(preset("smoke")), "darkroom_iprl", ("dpt", "dp2t", "icpo"), (0,), "")]
    grid = [{"batch": 0, "algo": a, "seed": 0, "run_name": f"{a}-0"} for a in ("dpt", "dp2t", "icpo")]
    assert trials.longest_first(grid, small) == grid  # seconds apart: the same minute


def test_studies_report_in_the_order_their_remote_work_is_done():
    """After the trials each study waits only for its own baselines and shared deployments
    (driver.ready_order): one with nothing to wait for goes first, a slow one last."""
    import time

    import ray

    from icprl.runtime import cluster, driver

    @ray.remote(num_cpus=1)
    def sleep(seconds: float) -> float:
        time.sleep(seconds)
        return seconds

    cluster.init_ray(num_cpus=2)
    try:
        slow, fast = sleep.remote(3.0), sleep.remote(0.2)
        ray.get(sleep.remote(0.0))  # the workers are up
        order, seen = [], []
        for i in driver.ready_order({0: [slow], 1: [], 2: [fast], 3: [fast, slow]}):
            order.append(i)
            seen.append(ray.wait([slow], timeout=0)[0] != [])
        assert order == [1, 2, 0, 3]
        assert seen == [False, False, True, True]  # 0 and 3 came once the slow task had finished
        assert list(driver.ready_order({})) == [] and list(driver.ready_order({1: [], 0: []})) == [0, 1]
    finally:
        ray.shutdown()
