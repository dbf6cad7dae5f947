"""The paper check (``--preset paper --check``), as a user runs it, in its reduced CI form (one study),
and its pure parts (what it asserts, how it extrapolates) with figures worked out by hand."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import job_env, short_tmp

from icprl import studies
from icprl.app import scale
from icprl.config import preset, presets

ROOT = Path(__file__).resolve().parents[1]


def test_check_keeps_per_task_sizes_and_models_and_cuts_tasks_and_steps():
    full = preset("paper")
    cut = presets.check(full)
    assert cut.preset == "paper-check" and cut.seeds == (0,)
    assert cut.data.contexts_per_task == full.data.contexts_per_task == 1000
    assert cut.model == full.model and cut.metaworld.model == full.metaworld.model
    assert cut.bandit.horizon == full.bandit.horizon and cut.bandit.dpt_queries == full.bandit.dpt_queries
    assert cut.train.max_steps == 2 and cut.metaworld.sac.max_steps == 300
    assert cut.metaworld_tprl.pairs_per_task == round(full.metaworld_tprl.pairs_per_task * presets.CHECK_PAIR_FRACTION)
    # the rows each study expects: DarkRoom 4 + 1 pretraining goals x 1000, 1 held-out goal x 3 qualities
    assert studies.get("darkroom_iprl").rows(cut)["iprl"] == {"train": 4000, "val": 1000, "test": 3}
    assert studies.get("darkroom_iprl").rows(full)["iprl"] == {"train": 72_000, "val": 8000, "test": 600}
    assert studies.get("metaworld_tprl").rows(cut)["mwtprl"] == {"train": 500, "val": 500, "test": 3}


def test_shapes_are_read_from_nested_state_dicts():
    def blocks(n, width, prefix=""):
        return {f"{prefix}blocks.{i}.qkv.weight": torch.zeros(3 * width, width) for i in range(n)}

    state = {"reward": blocks(4, 32, "net."), "policy": {**blocks(6, 256), "head.weight": torch.zeros(5, 256)}}
    assert sorted(scale._shapes(state)) == [("policy/model", 6, 256), ("reward/net", 4, 32)]
    assert scale._count(state) == 4 * 96 * 32 + 6 * 768 * 256 + 5 * 256


def test_projection_formulas_by_hand():
    fit = scale.FitFigures("icpo", 0, 1, 2, 1.5, 10.0, 40.0, 900.0, 0.5, 1000)
    f = scale.StudyFigures(
        "darkroom_iprl", {"iprl": {"train": 100, "val": 10, "test": 3}}, {}, {"iprl": {"train": 1000, "val": 50,
        "test": 6}}, 1, 20.0, 5.0, None, [fit], 1.0, 100.0, 6, 100, 10,
    )  # fmt: skip
    p = scale.project(f, preset("paper"), cpus=2)
    # data: the 5 s the dataset took to generate x (1056 / 113) rows x 2 CPUs (not the 20 s the study's data step
    # took this time); fit: 100 steps x 1.5 s + 10 validations x 10 s x 5 + (40 - 3 - 10) x 10
    assert p["data_core_seconds"] == pytest.approx(5 * 1056 / 113 * 2)
    assert p["fit_seconds_max"] == pytest.approx(150 + 500 + 270)
    assert scale.study_seconds(p, 4) == pytest.approx(p["data_core_seconds"] / 4 + 2 * 920)
    # the validation timed on 4 of the split's 10 rows (train.val_rows): its pass over the split is 10 / 4 of
    # the 10 s, 25 s, in the projection; what the check's own pass took, 10 s, leaves the fit's other time
    capped = scale.FitFigures("icpo", 0, 1, 2, 1.5, 10.0, 40.0, 900.0, 0.5, 1000, val_seconds_full=25.0)
    p = scale.project(dataclasses.replace(f, fits=[capped]), preset("paper"), cpus=2)
    assert p["fit_seconds_max"] == pytest.approx(150 + 10 * 25 * 5 + 270)
    # ICRG: three stages of one pass each in the check, ``val_seconds`` their sum (10 s): 30 validations of 10 / 3 s
    icrg = scale.FitFigures("icrg", 0, 3, 6, 1.0, 10.0, 40.0, 900.0, 0.5, 1000)
    p = scale.project(dataclasses.replace(f, fits=[icrg]), preset("paper"), cpus=2)
    assert p["fit_seconds_max"] == pytest.approx(3 * 100 * 1.0 + 30 * (10 / 3) * 5 + (40 - 6 - 10) * 10)


@pytest.mark.slow
def test_paper_check_of_one_study_from_an_empty_store(tmp_path):
    """What ``.ci/run`` runs of the paper path: DarkRoom I-PRL at paper size per task and model, 2 steps
    (DPT and ICPO: one round of two fits on 2 cores; DP²T's fit is DPT's with the preference context)."""
    tmp = short_tmp("icprl-check-")
    cmd = [
        sys.executable, str(ROOT / "jobs" / "full_sweep.py"), "--preset", "paper", "--check", "--studies",
        "darkroom_iprl", "--set", "algos=dpt,icpo", "--num-cpus", "2", "--storage", str(tmp_path / "store"),
        "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}",
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=tmp_path, env=job_env(tmp), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "Checks: all passed" in done.stdout and "Paper check on 2 CPUs" in done.stdout
    (js,) = (tmp_path / "store" / "logs").glob("sweep-paper-check-*/paper_check.json")
    fig = json.loads(js.read_text())["studies"][0]
    assert fig["rows"] == {
        "iprl": {"train": 4000, "val": 1000, "test": 3},
        "dpt": {"train": 4000, "val": 1000, "test": 3},
    }
    assert fig["full_rows"]["iprl"] == {"train": 72_000, "val": 8000, "test": 600}
    assert {f["algo"] for f in fig["fits"]} == {"dpt", "icpo"} and not fig["problems"]  # one round of 2 fits
    assert all(f["steps"] == 2 and f["step_seconds"] > 0 and f["peak_rss_mb"] > 100 for f in fig["fits"])
    assert all(f["parameters"] > 4_000_000 for f in fig["fits"])  # 6 x 256: the paper's model
    assert fig["eval_peak_rss_mb"] > 100 and fig["projection"]["fit_seconds_max"] > 0
