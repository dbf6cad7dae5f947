"""Scripted teachers (#19): each on hand-built pairs, their effect on losses, models and DTS, and that
datasets are keyed on them while fits ignore the deployment teacher."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import job_env, short_tmp
from mlflow.tracking import MlflowClient

from icprl import studies
from icprl.behavior.dts import DoubleThompsonSampling
from icprl.config import ModelConfig, config_hash, fit_config, override, preset
from icprl.datasets import bandit as bdata
from icprl.datasets import build, loader
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.objectives.icpo import icpo_loss
from icprl.report import figures
from icprl.report.records import ResultRow
from icprl.store import schema
from icprl.tasks import darkroom as dr
from icprl.tasks import teachers as tt

SPACES = Path(__file__).resolve().parents[1] / "tune_spaces"


def test_specs_parse_to_one_canonical_name_and_bad_ones_name_the_field():
    assert tt.parse("stochastic(1)") == tt.PAPER and tt.PAPER.is_default
    t = tt.parse(" mistake(0.10) + myopic(0.9)")
    assert t.name == "myopic(0.9)+stochastic(1)+mistake(0.1)"  # applied (and written) in one fixed order
    assert tt.parse(t.name) == t
    assert tt.parse("stochastic(inf)").name == "stochastic(inf)"
    for spec, needle in [
        ("mistake(2)", "data.teacher: mistake(2) in 'mistake(2)': expected a flip probability in [0, 1]"),
        ("noisy(0.1)", "'noisy(0.1)' in 'noisy(0.1)' is not a teacher"),
        ("mistake(a)", "'a' is not a number"),
        ("mistake(0.1)+mistake(0.2)", "mistake appears twice"),
        ("stochastic(0)", "expected a rationality > 0"),
        ("", "empty teacher spec"),
    ]:
        with pytest.raises(tt.TeacherError, match=None) as e:
            tt.parse(spec)
        assert needle in str(e.value), str(e.value)
    with pytest.raises(tt.TeacherError, match="eval.teacher: myopic.*T-PRL studies only"):
        tt.pair("stochastic(1)", "myopic(0.9)", "iprl")
    with pytest.raises(tt.TeacherError, match="data.teacher: equal/skip apply to I-PRL studies only"):
        tt.pair("equal(0.1)", "", "tprl")
    with pytest.raises(tt.TeacherError, match="equal/skip need the study's utility scale"):
        tt.pair("skip(0.1)", "", "iprl", scale_known=False)


def test_mistake_flips_the_share_it_says_over_ten_thousand_labels():
    rng = np.random.default_rng(0)
    u_a, u_b = rng.normal(size=10_000), rng.normal(size=10_000)
    clean = tt.clean_labels(u_a, u_b)
    sure = tt.labels(tt.parse("stochastic(inf)"), u_a, u_b, np.random.default_rng(1))
    np.testing.assert_array_equal(sure, clean)  # infinite rationality: always the better side
    noisy = tt.labels(tt.parse("stochastic(inf)+mistake(0.2)"), u_a, u_b, np.random.default_rng(1))
    stats = tt.label_stats(noisy, clean)
    assert abs(stats["flip_rate"] - 0.2) <= 0.01, stats
    assert stats["tie_fraction"] == stats["skip_fraction"] == 0.0 and stats["pairs"] == 10_000
    # the paper's labeller draws exactly as before this change: one uniform per pair, y = u < sigmoid(d)
    d = u_a - u_b
    expected = (np.random.default_rng(2).random(10_000) < 1 / (1 + np.exp(-d))).astype(np.float32)
    np.testing.assert_array_equal(tt.labels(tt.PAPER, u_a, u_b, np.random.default_rng(2)), expected)


def test_myopic_ranks_a_late_reward_above_an_early_one_of_equal_return():
    early, late = np.array([[1.0, 0, 0, 0]]), np.array([[0, 0, 0, 1.0]])
    t = tt.parse("myopic(0.9)+stochastic(inf)")
    assert t.utility(early)[0] == pytest.approx(0.9**3) and t.utility(late)[0] == pytest.approx(1.0)
    assert tt.labels(t, t.utility(late), t.utility(early), np.random.default_rng(0))[0] == 1.0
    assert tt.parse("myopic(1)").utility(early)[0] == tt.parse("stochastic(1)").utility(late)[0] == 1.0


def test_equal_ties_close_pairs_and_skip_drops_pairs_that_clear_no_threshold():
    scale = tt.Scale(diff=2.0, floor=-4.0)
    u_a, u_b = np.array([0.0, 0.0, -3.9, -4.0]), np.array([-0.1, -1.0, -4.0, -3.5])
    eq = tt.labels(tt.parse("stochastic(inf)+equal(0.1)"), u_a, u_b, np.random.default_rng(0), scale=scale)
    np.testing.assert_array_equal(eq, [0.5, 1.0, 0.5, 0.0])  # |d| < 0.1 x 2.0 is a tie
    sk = tt.labels(tt.parse("stochastic(inf)+skip(0.1)"), u_a, u_b, np.random.default_rng(0), scale=scale)
    assert sk[0] == 1 and sk[1] == 1 and math.isnan(sk[2]) and sk[3] == 0  # max < -4 + 0.2 is skipped
    stats = tt.label_stats(sk, tt.clean_labels(u_a, u_b))
    assert stats["skip_fraction"] == 0.25 and stats["flip_rate"] == 0.0
    assert tt.label_stats(eq, tt.clean_labels(u_a, u_b))["tie_fraction"] == 0.5
    np.testing.assert_array_equal(tt.executed(np.array([1.0, 0.0, 0.5, np.nan]), 7, 9), [7, 9, 7, 7])
    assert tt.Scale.of(np.array([0.0, -2.0]), np.array([-1.0, 0.0])) == tt.Scale(1.5, -1.5)
    with pytest.raises(ValueError, match="needs the utility scale"):
        tt.labels(tt.parse("equal(0.1)"), u_a, u_b, np.random.default_rng(0))


def test_label_counts_add_over_shards_to_the_statistics_of_the_whole():
    # one flip, one tie, one skip, one pair whose noiseless label is a tie (not decided), two right
    y = np.array([1.0, 0.5, np.nan, 0.0, 1.0, 0.0], np.float32)
    c = np.array([0.0, 1.0, 1.0, 0.5, 1.0, 0.0], np.float32)
    assert tt.label_counts(y, c) == {"pairs": 6, "decided": 3, "flips": 1, "ties": 1, "skips": 1}
    assert tt.label_stats(y, c) == {"pairs": 6, "flip_rate": 1 / 3, "tie_fraction": 1 / 6, "skip_fraction": 1 / 6}
    rng = np.random.default_rng(0)
    y = rng.choice([0.0, 0.5, 1.0, np.nan], size=(300, 7)).astype(np.float32)
    c = rng.choice([0.0, 0.5, 1.0], size=(300, 7)).astype(np.float32)
    parts = [tt.label_counts(y[a:b], c[a:b]) for a, b in ((0, 10), (10, 11), (11, 300))]
    summed = {k: sum(p[k] for p in parts) for k in parts[0]}
    assert tt.stats_of_counts(summed) == tt.label_stats(y, c)


def test_a_tie_weighs_both_orders_of_eq_9_and_dts_counts_half_a_win_each():
    la, lb = torch.tensor([[-0.5]]), torch.tensor([[-2.0]])
    a_wins = icpo_loss(la, lb, torch.ones(1, 1), 2.0, 0.5)
    b_wins = icpo_loss(la, lb, torch.zeros(1, 1), 2.0, 0.5)
    assert a_wins.item() == pytest.approx(-math.log(1 / (1 + math.exp(-2.0 * (-0.5 + 0.5 * 2.0)))))
    tie = icpo_loss(la, lb, torch.full((1, 1), 0.5), 2.0, 0.5)
    assert tie.item() == pytest.approx(0.5 * (a_wins.item() + b_wins.item()))
    dts = DoubleThompsonSampling(3, seed=0)
    dts.update(0, 1, 0.5)
    dts.update(0, 2, float("nan"))  # skipped: not recorded
    dts.update(2, 1, 1.0)
    np.testing.assert_array_equal(dts.wins, [[0, 0.5, 0], [0.5, 0, 0], [0, 1, 0]])


def test_a_skipped_step_is_left_out_of_what_the_policy_sees():
    torch.manual_seed(0)
    spec = PolicySpec("iprl", grid_size=3, n_actions=5, horizon=6)
    policy = DiscretePolicy(spec, ModelConfig(n_layer=2, n_head=2, n_embd=16)).eval()
    gen = torch.Generator().manual_seed(1)
    b = loader.ContextBatch(
        obs=torch.randint(0, 3, (2, 6, 2), generator=gen).float(),
        next_obs=torch.randint(0, 3, (2, 6, 2), generator=gen).float(),
        query_obs=torch.randint(0, 3, (2, 4, 2), generator=gen).float(),
        query_action=torch.zeros(2, 4, dtype=torch.long),
        action_a=torch.randint(0, 5, (2, 6), generator=gen),
        action_b=torch.randint(0, 5, (2, 6), generator=gen),
        label=torch.tensor([[1.0, 0, float("nan"), 1, 0.5, 1], [0, 1, 1, 1, 0, 1]]),
    )
    keep = loader.kept_steps(b.label)
    assert keep is not None and keep.sum().item() == 11
    visible = torch.ones(4, 6, dtype=torch.bool)
    out = policy(policy.context_tokens(b), b.query_obs, visible, keep)
    other = loader.ContextBatch(**{**b._asdict(), "action_a": b.action_a.clone(), "obs": b.obs.clone()})
    other.action_a[0, 2], other.obs[0, 2] = (b.action_a[0, 2] + 1) % 5, (b.obs[0, 2] + 1) % 3  # the skipped step
    again = policy(policy.context_tokens(other), other.query_obs, visible, loader.kept_steps(other.label))
    torch.testing.assert_close(out, again)  # what a skipped step holds changes nothing
    cache = policy.encode_context(policy.context_tokens(b), keep)
    cached = policy.logits_cached(cache, b.query_obs[:, :1], keep)
    torch.testing.assert_close(cached[:, 0], out[:, 0], rtol=1e-4, atol=1e-5)  # the KV cache agrees
    assert loader.kept_steps(torch.ones(2, 6)) is None  # nothing skipped: the unmasked path


def test_datasets_are_keyed_on_the_teachers_and_fits_only_on_the_pretraining_one():
    cfg = preset("smoke")
    base = build.plan(cfg.env, cfg.data)
    mistake = override(cfg, {"data.teacher": "mistake(0.2)"})
    deploy = override(cfg, {"eval.teacher": "mistake(0.2)"})
    same = override(cfg, {"eval.teacher": "stochastic(1)"})
    digests = {build.plan(c.env, c.data, c.eval.teacher).digest for c in (mistake, deploy)}
    assert base.digest not in digests and len(digests) == 2
    assert build.plan(same.env, same.data, same.eval.teacher).digest == base.digest
    assert config_hash(fit_config(deploy)) == config_hash(fit_config(cfg)) != config_hash(fit_config(mistake))
    study = studies.get("darkroom_iprl")
    clean, noisy = (study.trials(c, None).names for c in (cfg, mistake))
    assert clean[("dpt", 0)] == noisy[("dpt", 0)] and clean[("icpo", 0)] != noisy[("icpo", 0)]  # DPT sees rewards
    assert study.trials(deploy, None).names == clean
    bc = cfg.bandit
    keys = {
        bdata.plan(bc, *t).digest for t in (("stochastic(1)", ""), ("mistake(0.1)", ""), ("stochastic(1)", "skip(0.1)"))
    }
    assert len(keys) == 3


def test_the_manifest_measures_each_teacher_on_the_written_tables(tmp_path):
    cfg = preset("smoke")
    data = dataclasses.replace(cfg.data, teacher="mistake(0.3)+equal(0.1)")
    out = build.write_local(build.plan(cfg.env, data, "skip(0.1)"), tmp_path)
    m = json.loads((out / "manifest.json").read_text())
    assert m["teachers"]["pretrain"] == "stochastic(1)+mistake(0.3)+equal(0.1)"
    assert m["teachers"]["deploy"] == "stochastic(1)+skip(0.1)" and m["teachers"]["scale"]["diff"] > 0
    s = m["label_stats"]["iprl"]
    assert s["train"]["tie_fraction"] > 0 and s["train"]["skip_fraction"] == 0
    assert s["test"]["skip_fraction"] > 0 and s["test"]["tie_fraction"] == 0
    clean = build.write_local(build.plan(cfg.env, cfg.data), tmp_path / "clean")
    flip = json.loads((clean / "manifest.json").read_text())["label_stats"]["iprl"]["train"]["flip_rate"]
    # mistake(0.3) on top of the paper's labeller: f -> f (1 - 0.3) + (1 - f) 0.3
    assert s["train"]["flip_rate"] == pytest.approx(flip * 0.7 + (1 - flip) * 0.3, abs=0.02)
    b, _ = loader.load(out, "iprl", "test")
    assert torch.isnan(b.label).any() and loader.kept_steps(b.label) is not None
    # the step follows the preferred action, the behavior's own (action_a) on a tie or a skip
    moved = tt.executed(b.label.numpy(), b.action_a.numpy(), b.action_b.numpy())
    nxt = dr.step_states(b.obs.numpy().reshape(-1, 2).astype(np.int64), moved.reshape(-1), cfg.env.size)
    np.testing.assert_array_equal(nxt, b.next_obs.numpy().reshape(-1, 2))
    assert schema.CLEAN_LABEL not in loader._FIELDS["iprl"]  # learners never read the noiseless label


def test_every_teacher_grid_point_is_a_valid_config_of_its_study():
    """One point of every teacher grid of every search-space file, planned at the smoke preset (the I-PRL
    DarkRoom and bandit ones also generate a shard in this process)."""
    cfg = preset("smoke")
    seen = 0
    for f in sorted(SPACES.glob("*.json")):
        space = json.loads(f.read_text())
        for name, grid in space.get("ablations", {}).items():
            if not name.startswith("teacher_"):
                continue
            key = next(k for k in grid if k != "algo")
            variant = override(cfg, {key: grid[key][-1]})
            setting = studies.get(space["study"]).setting
            scaled = space["study"] in ("darkroom_iprl", "dueling_bandit")
            tt.pair(variant.data.teacher, variant.eval.teacher, setting, scale_known=scaled)
            if space["study"] == "darkroom_iprl":
                p = build.plan(variant.env, variant.data, variant.eval.teacher)
                spec = next(s for s in p.specs if s.table == "iprl" and s.split == "test")
                assert build.run_spec(p, spec).num_rows > 0
            if space["study"] == "dueling_bandit":
                p = bdata.plan(variant.bandit, variant.data.teacher, variant.eval.teacher)
                assert p.table(next(s for s in p.shards if s.split == "test")).num_rows > 0
            seen += 1
    assert seen >= 30


def test_a_teacher_grid_gets_its_noise_figure(tmp_path):
    rows = [
        ResultRow(
            "darkroom_iprl", f"data.teacher={t}", "darkroom", "iprl", a, q, "return", m, m - 1, m + 1, m, 60, 30.0, 90.0
        )
        for t, m in (("stochastic(1)", 80.0), ("mistake(0.2)", 60.0))
        for a in ("dpt", "icpo")
        for q in ("low", "medium", "high")
    ]
    other = [dataclasses.replace(r, variant="train.lam=1.0") for r in rows]  # not a teacher grid: no figure
    made = figures.noise_figures(rows + other, {"darkroom_iprl": "DarkRoom I-PRL"}, tmp_path, "smoke")
    assert made == [tmp_path / "fig_teachers_darkroom_iprl.png"] and made[0].stat().st_size > 10_000
    assert figures.noise_figures(other, {}, tmp_path, "smoke") == []


@pytest.mark.slow
def test_a_teacher_grid_runs_through_the_sweep(tmp_path):
    """The skip grid of DarkRoom I-PRL and the bandits at the smoke preset: the skip teacher labels
    pretraining and deployment pairs, DPT's fits (reward contexts) are shared across the variants, every
    run is tagged with its teachers and each study gets its noise figure."""
    repo = Path(__file__).resolve().parents[1]
    spaces = []
    for study, algos in (("darkroom_iprl", ["dpt", "icpo"]), ("dueling_bandit", ["icpo"])):  # fewer fits: CI time
        space = json.loads((SPACES / f"{study}.json").read_text())
        space["ablations"]["teacher_skip"]["algo"] = algos
        (tmp_path / f"{study}.json").write_text(json.dumps(space))
        spaces += ["--space", str(tmp_path / f"{study}.json")]
    cmd = [
        sys.executable, str(repo / "jobs/full_sweep.py"), "--preset", "smoke",
        "--studies", "darkroom_iprl,dueling_bandit", "--ablation", "teacher_skip", *spaces,
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=tmp_path, env=job_env(short_tmp("icprl-teach-")), capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    out = proc.stdout
    assert proc.returncode == 0, out[-3000:] + proc.stderr[-3000:]
    assert sum("trial started: " in ln for ln in out.splitlines()) == 5  # DarkRoom 2 + 1 (DPT shared), bandits 1 + 1
    assert "darkroom_iprl[data.teacher=skip(0.1)]: deployed 1 fit(s) of variant data.teacher=stochastic(1)" in out
    for d in (tmp_path / "icprl_store" / "datasets").iterdir():
        m = json.loads((d / "manifest.json").read_text())
        skipped = {s: v["skip_fraction"] for t in m["label_stats"].values() for s, v in t.items()}
        if "skip" in m["teachers"]["pretrain"]:
            assert min(skipped.values()) > 0, m["label_stats"]
        else:
            assert max(skipped.values()) == 0 and m["teachers"]["pretrain"] == "stochastic(1)"
    (log,) = {p.parent.parent for p in (tmp_path / "icprl_store" / "logs").rglob("fig_teachers_*.png")}
    assert {p.name for p in (log / "figures").glob("fig_teachers_*.png")} == {
        "fig_teachers_darkroom_iprl.png", "fig_teachers_dueling_bandit.png",
    }  # fmt: skip
    runs = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").search_runs(
        [MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").get_experiment_by_name("icprl").experiment_id],
        "tags.kind = 'study'",
    )
    assert sorted((r.data.tags["study"], r.data.tags["teacher"], r.data.tags["eval_teacher"]) for r in runs) == [
        ("darkroom_iprl", "stochastic(1)", "stochastic(1)"),
        ("darkroom_iprl", "stochastic(1)+skip(0.1)", "stochastic(1)+skip(0.1)"),
        ("dueling_bandit", "stochastic(1)", "stochastic(1)"),
        ("dueling_bandit", "stochastic(1)+skip(0.1)", "stochastic(1)+skip(0.1)"),
    ]
