"""The sweep level on its own: the combined table from each study's result, its CSV round trip, the
figures, and the sweep run's resume bookkeeping in a real MLflow store."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from icprl import distributed, metaworld_study, study, sweep
from icprl.bandit_study import Curve
from icprl.config import QUALITIES, TrackingConfig, TrainConfig
from icprl.stats import Summary


def _darkroom(setting: str, bonus: float) -> SimpleNamespace:
    rows = tuple(
        study.Row("darkroom", setting, algo, q, 10.0 * i + bonus, 1.5, 60, 5.0 * i, 6.0, 94.47)
        for algo in ("dp2t", "icrg" if setting == "tprl" else "icpo")
        for i, q in enumerate(QUALITIES, start=1)
    )
    metrics = {"pref_accuracy": Summary(0.83, 0.03, 3)} if setting == "tprl" else {}
    return SimpleNamespace(rows=rows, reward_metrics=metrics)


def _metaworld() -> SimpleNamespace:
    rows = [
        metaworld_study.Row(a, q, Summary(700.0, 100.0, 9), Summary(0.3, 0.1, 9), 300.0, 0.1, 310.0, 827.5, 1022.4)
        for a in ("icpo", "behavior")
        for q in QUALITIES
    ]
    nan = Summary(math.nan, math.nan, 0)
    rows.append(metaworld_study.Row("sac_scratch", "-", Summary(1022.4, 0.0, 3), nan, *([math.nan] * 3), 827.5, 1.0))
    return SimpleNamespace(rows=tuple(rows))


def _bandits() -> SimpleNamespace:
    h = np.linspace(0.4, 0.1, 200)
    curves = tuple(
        Curve(algo, kind, h * (1.5 if algo == "behavior" else 1.0), np.full(200, 0.02), 40)
        for algo in ("icpo", "dts", "behavior")
        for kind in ("uniform", "dirichlet", "dts")
    )
    return SimpleNamespace(curves=curves)


def test_table_rows_csv_round_trip_and_figures(tmp_path):
    rows = (
        sweep.rows_of("darkroom_iprl", "train.lam=0.1", _darkroom("iprl", 0.0))
        + sweep.rows_of("darkroom_iprl", "train.lam=5.0", _darkroom("iprl", 3.0))
        + sweep.rows_of("darkroom_tprl", "default", _darkroom("tprl", 0.0))
        + sweep.rows_of("metaworld_iprl", "default", _metaworld())
        + sweep.rows_of("dueling_bandit", "default", _bandits())
    )
    icpo = next(
        r for r in rows if (r.study, r.variant, r.algo, r.quality) == ("darkroom_iprl", "train.lam=5.0", "icpo", "high")
    )
    assert (icpo.mean, icpo.ci95, icpo.n, icpo.behavior, icpo.optimum) == (33.0, 1.5, 60, 15.0, 94.47)
    pref = next(r for r in rows if r.metric == "pref_accuracy")
    assert (pref.algo, pref.quality, pref.mean, pref.n) == ("icrg", "all", 0.83, 3)
    success = next(r for r in rows if r.study == "metaworld_iprl" and r.metric == "success" and r.algo == "icpo")
    assert (success.mean, success.behavior, success.optimum) == (0.3, 0.1, 1.0)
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

    md, csv_path = sweep.write_tables(rows, tmp_path)
    back = sweep.read_csv(csv_path)
    assert len(back) == len(rows)
    for a, b in zip(back, rows, strict=True):
        assert a.study == b.study and a.n == b.n and (a.mean == b.mean or (math.isnan(a.mean) and math.isnan(b.mean)))
    assert (
        "| darkroom_tprl | default | darkroom | tprl | icrg | all | pref_accuracy | 0.83 ± 0.03 | 3 |" in md.read_text()
    )

    bandit = {"default": _bandits().curves}
    made = {p.name for p in sweep.figures(rows, bandit, tmp_path / "figures", "smoke")}
    # Figure 9 because DarkRoom I-PRL ran two variants; the SAC-from-scratch row (quality "-") is no bar
    assert made == {"fig2_iprl.png", "fig3_tprl.png", "fig7_bandits.png", "fig9_ablation.png"}
    assert all((tmp_path / "figures" / m).stat().st_size > 10_000 for m in made)


def test_resumed_sweep_closes_the_killed_run(tmp_path):
    cfg = TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    key = sweep.sweep_key({"preset": "smoke", "studies": ["darkroom_iprl"]})
    assert key != sweep.sweep_key({"preset": "smoke", "studies": ["dueling_bandit"]})
    killed = sweep.open_sweep(cfg, "icprl", "sweep-a", key, {"preset": "smoke"}, resume=False)
    other = sweep.open_sweep(cfg, "icprl", "sweep-b", "another", {"preset": "smoke"}, resume=False)
    fresh = sweep.open_sweep(cfg, "icprl", "sweep-c", key, {"preset": "smoke"}, resume=True)
    sweep.close_sweep(cfg, "icprl", fresh, [], {}, tmp_path / "out", "smoke", {"sweep_seconds": 1.0})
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
    batch = distributed.TrialBatch(
        {}, [("dpt", 0)], Path("nowhere"), "cpu", "darkroom_iprl", TrainConfig(num_workers=0), None, str, print
    )
    with pytest.raises(ValueError, match=r"darkroom_iprl: train.num_workers = 0"):
        distributed.run_trials([batch])
