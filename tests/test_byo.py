"""Bring-your-own preference data (docs/datasets.md): folders written by hand with pandas, checked row by
row, pretrained on and deployed from; and the research loop on one: a search on its validation tasks,
the held-out run of the best config, a re-evaluation of that run."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import job_env, short_tmp
from mlflow.tracking import MlflowClient

from icprl import studies
from icprl.config import ExperimentConfig, override, preset
from icprl.datasets import build
from icprl.store import io
from icprl.studies.base import Context

ROOT = Path(__file__).resolve().parents[1]
MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0]])
"""DarkRoom's actions as docs/datasets.md numbers them: +x, -x, +y, -y, stay."""


def _step(s: np.ndarray, a: int, size: int) -> np.ndarray:
    return np.clip(s + MOVES[a], 0, size - 1)


def _toward(s: np.ndarray, g: np.ndarray, size: int) -> np.ndarray:
    """How much each action shortens the Manhattan distance to the goal."""
    return np.array([np.abs(s - g).sum() - np.abs(_step(s, a, size) - g).sum() for a in range(5)])


def darkroom_folder(folder: Path, horizon: int = 12, size: int = 10, seed: int = 0) -> Path:
    """An I-PRL table written the way a user with their own labeller would: a scripted person who prefers
    the action that gets closer to the goal (10 % of labels wrong), epsilon-greedy walkers as behavior,
    plain Python lists in a DataFrame, ``to_parquet``."""
    rng = np.random.default_rng(seed)
    cells = rng.permutation(size * size)[:26]
    goals = np.stack([cells // size, cells % size], 1)
    plan = {"train": (range(0, 18), 4, ["mixed"]), "val": (range(18, 21), 4, ["mixed"]),
            "test": (range(21, 26), 1, ["low", "medium", "high"])}  # fmt: skip
    eps = {"low": 0.8, "medium": 0.5, "high": 0.2, "mixed": None}
    rows = []
    for split, (ids, per, qualities) in plan.items():
        for t in ids:
            for q in qualities:
                for _ in range(per):
                    e = eps[q] if eps[q] is not None else rng.uniform(0.1, 0.9)
                    g, s = goals[t], rng.integers(0, size, 2)
                    obs, nxt, a_, b_, lab, ret = [], [], [], [], [], 0.0
                    for _ in range(horizon):
                        gain = _toward(s, g, size)
                        a = int(rng.integers(5)) if rng.random() < e else int(np.argmax(gain))
                        b = int(rng.integers(5))
                        y = int(gain[a] >= gain[b]) if rng.random() > 0.1 else int(gain[a] < gain[b])
                        s2 = _step(s, a if y else b, size)
                        obs.append(s.tolist()), nxt.append(s2.tolist()), a_.append(a), b_.append(b), lab.append(y)
                        ret += float((s2 == g).all())
                        s = s2
                    q_obs = rng.integers(0, size, (5, 2))
                    rows.append({
                        "split": split, "task_id": t, "task": g.tolist(), "context_idx": len(rows), "quality": q,
                        "p": float(1 - e), "obs": obs, "next_obs": nxt,
                        "query_obs": q_obs.tolist(), "query_action": [int(np.argmax(_toward(x, g, size)))
                                                                      for x in q_obs],
                        "context_return": ret, "action_a": a_, "action_b": b_, "label": lab,
                    })  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_parquet(folder / "iprl.parquet")
    return folder


def _walk(s, g, e, horizon, size, rng):
    """An epsilon-greedy walker's trajectory: cells, actions, next cells, rewards (1 on the goal)."""
    obs, act, nxt, rew = [], [], [], []
    for _ in range(horizon):
        a = int(rng.integers(5)) if rng.random() < e else int(np.argmax(_toward(s, g, size)))
        s2 = _step(s, a, size)
        obs.append(s.tolist()), act.append(a), nxt.append(s2.tolist()), rew.append(float((s2 == g).all()))
        s = s2
    return obs, act, nxt, rew


def tprl_folder(folder: Path, horizon: int = 12, size: int = 10, seed: int = 0) -> Path:
    """Trajectory pairs by hand: two walks of one walker, the one that spent more steps on the goal
    preferred (ties by a coin), and a third walk as the behavior trajectory. The labeller saw the walks,
    not their rewards: ``reward_k`` and ``return_k`` are NaN (unknown) except trajectory 1's returns."""
    rng = np.random.default_rng(seed)
    cells = rng.permutation(size * size)[:20]
    goals = np.stack([cells // size, cells % size], 1)
    rows = []
    for t, split in enumerate(["train"] * 12 + ["val"] * 3 + ["test"] * 5):
        for c in range(6 if split != "test" else 2):
            e, g = rng.uniform(0.1, 0.9), goals[t]
            row = {"split": split, "task_id": t, "task": g.tolist(), "context_idx": c, "p": 1 - e,
                   "quality": "mixed" if split != "test" else ("low", "high")[c]}  # fmt: skip
            for k in ("1", "2", "3"):
                o, a, n, r = _walk(rng.integers(0, size, 2), g, e, horizon, size, rng)
                row |= {f"obs_{k}": o, f"action_{k}": a, f"next_obs_{k}": n, f"reward_{k}": r, f"return_{k}": sum(r)}
            r1, r2 = row["return_1"], row["return_2"]
            row["label"] = int(r1 > r2 or (r1 == r2 and rng.random() < 0.5))
            for k in ("1", "2", "3"):
                row[f"reward_{k}"] = [float("nan")] * horizon  # pandas writes these as nulls in the list
                row[f"return_{k}"] = row[f"return_{k}"] if k == "1" else float("nan")
            q_obs = rng.integers(0, size, (4, 2))
            row |= {"query_obs": q_obs.tolist(), "query_action": [int(np.argmax(_toward(x, g, size))) for x in q_obs]}
            rows.append(row)
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_parquet(folder / "tprl.parquet")
    return folder


def bandit_folder(folder: Path, horizon: int = 12, arms: int = 5, dim: int = 3, seed: int = 0) -> Path:
    """Comparisons of a linear dueling bandit by hand: features in arms.json, a theta per problem, uniform
    pairs labelled by Bradley-Terry on the true utilities."""
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(arms, dim)) / np.sqrt(dim)
    rows = []
    for t, split in enumerate(["train"] * 40 + ["val"] * 6 + ["test"] * 6):
        theta = rng.normal(size=dim)
        r = phi @ theta
        first, second = rng.integers(0, arms, horizon), rng.integers(0, arms, horizon)
        label = (rng.random(horizon) < 1 / (1 + np.exp(-(r[first] - r[second])))).astype(int)
        rows.append({"split": split, "task_id": t, "task": theta.tolist(), "context_idx": 0,
                     "kind": "uniform" if split != "test" else "people", "first": first.tolist(),
                     "second": second.tolist(), "label": label.tolist(), "optimal_arm": int(np.argmax(r))})  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_parquet(folder / "bandit.parquet")
    (folder / "arms.json").write_text(json.dumps({"phi": phi.tolist()}))
    return folder


def small(cfg: ExperimentConfig, **sets: object) -> ExperimentConfig:
    return override(cfg, {"env.horizon": 12, "algos": ["dp2t", "icpo"], **sets})


def _error(folder: Path, cfg: ExperimentConfig, study: str = "darkroom_iprl") -> str:
    with pytest.raises(io.DatasetError) as e:
        studies.get(study).import_data(cfg, str(folder), lambda m: None)
    return str(e.value)


def test_the_checks_name_the_file_the_column_and_the_row(tmp_path):
    cfg = small(preset("smoke"))
    good = darkroom_folder(tmp_path / "good")
    plan = studies.get("darkroom_iprl").import_data(cfg, str(good), lambda m: None)
    assert plan.digest.startswith("byo-") and plan.tables.keys() == {"iprl"}
    frame = pd.read_parquet(good / "iprl.parquet")
    file = tmp_path / "bad" / "iprl.parquet"
    file.parent.mkdir()

    def bad(edit, **sets) -> str:
        df = frame.copy()
        edit(df)
        df.to_parquet(file)
        return _error(file.parent, small(cfg, **sets))

    def short_obs(df):
        df.at[7, "obs"] = df.at[7, "obs"][:-1]

    def label_two(df):
        df.at[3, "label"] = [2, *df.at[3, "label"][1:]]

    def typo(df):
        df.loc[5, "split"] = "tset"

    def moved(df):
        df.loc[0, "task_id"] = 20  # a validation task's id on a training row

    def off_grid(df):
        df.at[9, "query_obs"] = [[3, 10], *df.at[9, "query_obs"][1:]]

    assert bad(short_obs) == (
        f"{file}: column 'obs', row 7: a list of 11 items, expected 12 (fixed_size_list<item: "
        "fixed_size_list<item: float>[2]>[12]); contexts are env.horizon = 12 steps (--set env.horizon=N for yours)"
    )
    assert bad(label_two).startswith(
        f"{file}: column 'label', row 3: [2"
    ) and "expected 0, 1, 0.5 (a tie) or NaN" in bad(label_two)
    assert bad(typo) == f"{file}, row 5: split 'tset', expected one of train, val, test"
    assert bad(moved) == (
        f"{file}, row 80: task_id 20 is in split 'val', and in 'train' at {file}, row 0; a task belongs to one split"
    )

    def numbered_otherwise(df):  # actions numbered stay, +x, -x, +y, -y: the moves no longer match
        df["action_a"] = [[(a + 1) % 5 for a in row] for row in df["action_a"]]
        df["action_b"] = [[(a + 1) % 5 for a in row] for row in df["action_b"]]

    assert bad(numbered_otherwise).startswith(f"{file}, row 0: step ") and "actions 0..4 are +x, -x, +y, -y" in bad(
        numbered_otherwise
    )
    assert f"{file}: column 'query_obs', row 9" in bad(off_grid) and "env.size = 10" in bad(off_grid)
    assert "expected 24" in bad(lambda df: None, **{"env.horizon": 24})
    assert bad(lambda df: df.drop(columns="label", inplace=True)) == f"{file}: missing column 'label' (expected " + (
        "fixed_size_list<item: float>[12])"
    )
    assert "no dpt.parquet (reward contexts), so DPT cannot be trained: --set algos=dp2t,icpo" in _error(
        good, small(cfg, algos=["dpt", "dp2t", "icpo"])
    )
    assert "does not take a brought dataset" in _error(good, cfg, "metaworld_iprl")
    split = tmp_path / "split"  # a table in several files: errors name the file and its own row
    (split / "iprl").mkdir(parents=True)
    frame.iloc[:50].to_parquet(split / "iprl" / "a.parquet")
    rest = frame.iloc[50:].copy()
    rest.loc[rest.index[3], "split"] = "tset"
    rest.to_parquet(split / "iprl" / "b.parquet")
    assert (
        _error(split, cfg) == f"{split / 'iprl' / 'b.parquet'}, row 3: split 'tset', expected one of train, val, test"
    )
    (tmp_path / "empty").mkdir()
    assert "no iprl.parquet (or iprl/*.parquet)" in _error(tmp_path / "empty", cfg)


def test_bandit_comparisons_by_hand_train_and_deploy(tmp_path):
    """A brought bandit dataset in-process: checked, written to the store, ICPO fitted, deployed on its
    held-out problems for the kind of contexts it has (``people``), DTS on the same comparisons."""
    cfg = override(preset("smoke"), {"bandit.horizon": 12, "bandit.n_arms": 5, "bandit.dim": 3})
    cfg = override(cfg, {"bandit.train.max_steps": 20, "bandit.algos": ["icpo"]})
    folder = bandit_folder(tmp_path / "bandit")
    study = studies.get("dueling_bandit")
    arms = json.loads((folder / "arms.json").read_text())
    (folder / "arms.json").write_text(json.dumps({"phi": arms["phi"][:4]}))
    assert "field 'phi' has shape (4, 3), expected (bandit.n_arms, bandit.dim) = (5, 3)" in _error(
        folder, cfg, "dueling_bandit"
    )
    (folder / "arms.json").write_text(json.dumps({"phi": list(reversed(arms["phi"]))}))  # arms in another order
    assert "optimal_arm" in _error(folder, cfg, "dueling_bandit") and "highest utility" in _error(
        folder, cfg, "dueling_bandit"
    )
    (folder / "arms.json").write_text(json.dumps(arms))
    plan = study.import_data(cfg, str(folder), lambda m: None)
    tables = {t: list(s) for t, s in plan.tables.items()}
    path = build.write_tables_local(plan.digest, tmp_path / "store", tables, plan.make_table, plan.manifest)
    manifest = io.read_manifest(path)
    assert manifest["kinds"] == ["people"] and manifest["source"]["kind"] == "imported"
    assert manifest["row_counts"] == {"bandit": 52} and len(manifest["splits"]["test"]) == 6
    reports = []
    ckpt = study.fit(cfg, "icpo", 0, Path(path), torch.device("cpu"), lambda m, c: reports.append(m))
    out = tmp_path / "ckpt"
    from icprl.pretrain import checkpoint

    checkpoint.save(ckpt, out)
    ev = study.evaluate(cfg, str(out), str(path), 0, "test")
    assert ev.values.shape == (6, 12) and set(ev.group) == {"people"} and np.isfinite(ev.values).all()
    assert reports and np.isfinite(reports[-1]["best_val_loss"])
    dts = study.baselines(cfg, str(path))[0]
    assert dts.fn(*dts.args)["people"].shape == (6, 12)


def test_trajectory_pairs_by_hand_train_icrg_and_deploy(tmp_path):
    """A brought T-PRL dataset in-process: ICRG's three stages on it, deployed on its held-out goals."""
    from icprl.pretrain import checkpoint

    cfg = override(preset("smoke"), {"env.horizon": 12, "tprl.algos": ["icrg"]})
    folder = tprl_folder(tmp_path / "pairs")
    study = studies.get("darkroom_tprl")
    plan = study.import_data(cfg, str(folder), lambda m: None)
    tables = {t: list(s) for t, s in plan.tables.items()}
    path = build.write_tables_local(plan.digest, tmp_path / "store", tables, plan.make_table, plan.manifest)
    assert io.read_manifest(path)["tprl"]["queries"] == 4
    seen: list[str] = []
    ck = study.fit(cfg, "icrg", 0, Path(path), torch.device("cpu"), lambda m, c: seen.append(m.get("stage", "")))
    assert {"reward", "values", "policy"} <= set(seen)
    checkpoint.save(ck, tmp_path / "ckpt")
    ev = study.evaluate(cfg, str(tmp_path / "ckpt"), str(path), 0)
    assert ev.values.shape == (10, cfg.eval.episodes_per_context) and set(ev.group) == {"low", "high"}
    # no true rewards: the metrics that need them are NaN, the agreement with the labels is not
    assert np.isnan(ev.metrics["reward_pearson"]) and np.isnan(ev.metrics["pref_accuracy"])
    assert 0.0 <= ev.metrics["pref_accuracy_all"] <= 1.0
    # the report takes the qualities the data has (here two, neither of them "medium")
    ctx = Context(cfg, "default", plan, str(path), io.read_manifest(path), {}, {("icrg", 0): str(tmp_path / "ckpt")},
                  {("icrg", 0): ev}, {}, tmp_path / "out", lambda m: None)  # fmt: skip
    (tmp_path / "out").mkdir()
    rows = {(r.algo, r.quality): r for r in study.report(ctx).rows if r.metric == "return"}
    assert set(rows) == {("icrg", "low"), ("icrg", "high")} and rows[("icrg", "high")].n == 5
    assert np.isnan(rows[("icrg", "high")].behavior)  # the pairs' own returns: trajectory 2's are unknown


@pytest.mark.slow
def test_research_loop_on_a_brought_dataset(tmp_path):
    """The README's research loop, as written, on a folder made by hand: ``--tune`` searches on the
    folder's validation goals (ASHA stops some fits), ``--config best_config.json`` trains and deploys on
    its held-out goals, ``jobs/evaluate.py --run`` deploys that run's fits again."""
    folder = darkroom_folder(tmp_path / "mine")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = job_env(short_tmp("icprl-byo-"))
    common = ["--preset", "smoke", "--storage", str(tmp_path / "store"), "--tracking-uri", uri, "--num-cpus", "2",
              "--dataset", str(folder), "--set", "env.horizon=12", "--set", "train.max_steps=60",
              "--set", "algos=dp2t,icpo"]  # fmt: skip
    space = tmp_path / "space.json"
    space.write_text(json.dumps({
        "study": "darkroom_iprl", "algo": "icpo",
        # optimizer settings only: ASHA compares validation losses of one objective (a searched lambda
        # would change what the loss measures, and the search would run without it)
        "space": {"train.lr": {"loguniform": [1e-4, 3e-3]}, "train.batch_size": {"choice": [8, 16, 32]}},
        "asha": {"grace_period": 15, "reduction_factor": 2},
    }))  # fmt: skip

    def job(*argv: str, script: str = "jobs/full_sweep.py") -> str:
        p = subprocess.run([sys.executable, script, *argv], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=900)  # fmt: skip
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        assert "PlacementGroupCleaner" not in p.stdout and "optuna" not in p.stdout.lower().replace("(optuna tpe", "")
        return p.stdout

    out = job(*common, "--tune", str(space), "--num-samples", "5")
    table = [ln for ln in out.splitlines() if ln.startswith("| ") and "train.lr" not in ln]
    assert len(table) == 5, out  # every trial: the fit's placement groups were given back
    assert any(ln.endswith("| yes |") for ln in table) and any(ln.endswith("| no |") for ln in table), out
    (best,) = re.findall(r"-> (\S+best_config\.json)", out)
    chosen = json.loads(Path(best).read_text())
    # the whole config of the search (its --set flags too), so the held-out run below is that config
    assert chosen["env.horizon"] == "12" and chosen["algos"] == "dp2t,icpo" and 1e-4 <= chosen["train.lr"] <= 3e-3
    assert chosen["train.batch_size"] in (8, 16, 32)
    assert f"--dataset {folder} --storage {tmp_path / 'store'} --tracking-uri {uri} --config {best}" in out

    out = job(*common, "--studies", "darkroom_iprl", "--config", best)
    assert "| method | low | medium | high |  (return, n = 5)" in out and "| icpo | " in out and "| dp2t | " in out
    (run_id,) = re.findall(r"DarkRoom I-PRL \(darkroom_iprl; MLflow run (\w+)", out)
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.data.tags["data_source"] == str(folder) and run.data.params["train.lr"] == str(chosen["train.lr"])
    assert run.data.tags["dataset"].startswith("byo-") if "dataset" in run.data.tags else True

    out = job("--run", run_id, "--tracking-uri", uri, "--num-cpus", "2", script="jobs/evaluate.py")
    # deployed from the store's copy of the folder, not from a dataset generated from the config
    assert (
        "| icpo | " in out and f"nested under {run_id}" in out and "/byo-" in out and f"(brought from {folder})" in out
    )
