"""Search spaces: config overrides by dotted path, and the tune_spaces files as config variants."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from icprl import spaces
from icprl.config import override, preset

ROOT = Path(__file__).resolve().parents[1]


def test_override_by_dotted_path():
    cfg = preset("smoke")
    out = override(cfg, {"train.lam": 5, "algos": ["icpo"], "bandit.train.beta": 2.0})
    assert out.train.lam == 5.0 and out.algos == ("icpo",) and out.bandit.train.beta == 2.0
    assert cfg.train.lam == 0.1  # the original is untouched (frozen)
    with pytest.raises(ValueError, match="'train.lambda'"):
        override(cfg, {"train.lambda": 1.0})
    with pytest.raises(ValueError, match="'train.lam' is a float"):
        override(cfg, {"train.lam": "big"})
    with pytest.raises(ValueError, match="no section 'nope'"):
        override(cfg, {"nope.x": 1})


def test_every_shipped_space_expands_against_the_config():
    cfg = preset("smoke")
    files = sorted((ROOT / "tune_spaces").glob("*.json"))
    assert {spaces.load(f)["study"] for f in files} == {
        "darkroom_iprl",
        "darkroom_tprl",
        "dueling_bandit",
        "metaworld_iprl",
        "metaworld_tprl",
    }
    for f in files:
        ((label, default),) = spaces.variants(cfg, f)
        assert label == "default"
        for name in json.loads(f.read_text()).get("ablations", {}):
            assert len(spaces.variants(cfg, f, name)) >= 3
    lam = spaces.variants(cfg, ROOT / "tune_spaces" / "darkroom_iprl.json", "lambda_nonpreferred")
    assert [(label, v.train.lam, v.algos) for label, v in lam] == [
        ("train.lam=0.1", 0.1, ("icpo",)),
        ("train.lam=1.0", 1.0, ("icpo",)),
        ("train.lam=5.0", 5.0, ("icpo",)),
    ]


def test_bad_space_files_name_the_file_and_field(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"study": "darkroom_iprl", "axes": {}, "ablations": {"x": {"train.gamma": [1.0]}}}))
    with pytest.raises(ValueError, match=r"bad.json.*'train.gamma'"):
        spaces.variants(preset("smoke"), bad, "x")
    with pytest.raises(ValueError, match=r"bad.json: no ablation 'y'"):
        spaces.variants(preset("smoke"), bad, "y")
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        spaces.load(bad)


@pytest.mark.slow
def test_ablation_grid_runs_end_to_end(tmp_path):
    import subprocess

    from conftest import job_env, sweep_command
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    space = str(ROOT / "tune_spaces" / "darkroom_iprl.json")
    cmd = sweep_command(
        tmp_path, uri, "--studies", "darkroom_iprl", "--space", space, "--ablation", "lambda_nonpreferred"
    )
    proc = subprocess.run(cmd, cwd=tmp_path, env=job_env(), capture_output=True, text=True, timeout=700)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icprl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'study'")
    (sweep_run,) = client.search_runs([exp.experiment_id], "tags.kind = 'sweep'")
    assert all(p.data.tags["mlflow.parentRunId"] == sweep_run.info.run_id for p in parents)
    figures = {f.path for f in client.list_artifacts(sweep_run.info.run_id, "figures")}
    assert "figures/fig9_ablation.png" in figures  # ICPO by lambda, as the paper's Figure 9
    assert sorted(p.data.params["train.lam"] for p in parents) == ["0.1", "1.0", "5.0"]
    assert {p.data.tags["variant"] for p in parents} == {"train.lam=0.1", "train.lam=1.0", "train.lam=5.0"}
    assert all(
        p.data.tags["ablation"] == "lambda_nonpreferred" and p.data.params["algos"] == '["icpo"]' for p in parents
    )
    datasets = [d for d in (tmp_path / "store" / "datasets").iterdir() if not d.name.startswith(".")]
    assert len(datasets) == 1  # built once, reused by every variant
