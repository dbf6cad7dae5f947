"""Closed-form checks of the labelers, the losses and the statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from icprl.objectives.dpt import dpt_loss
from icprl.objectives.icpo import icpo_gaussian_loss, icpo_loss
from icprl.report.profile import StudyProfile, fit_profile, profile_table
from icprl.report.records import TrialTiming
from icprl.report.stats import summarize, summarize_curves
from icprl.tasks import preferences as labels


def sig(x):
    return 1 / (1 + math.exp(-x))


def test_bradley_terry_probability_and_frequency():
    p = labels.bt_probability(np.array([0.0, -1.0, -2.0]), np.array([-2.0, -1.0, 0.0]), temperature=1.0)
    np.testing.assert_allclose(p, [sig(2), 0.5, sig(-2)])
    p2 = labels.bt_probability(np.array([0.0]), np.array([-2.0]), temperature=2.0)
    np.testing.assert_allclose(p2, [sig(1)])
    y = labels.bt_labels(np.zeros(200_000), np.full(200_000, -2.0), 1.0, np.random.default_rng(0))
    assert y.dtype == np.int8
    assert abs(y.mean() - sig(2)) < 0.005
    with pytest.raises(ValueError, match="temperature"):
        labels.bt_probability(np.zeros(1), np.zeros(1), 0.0)


def test_dpt_loss_hand_computed():
    logits = torch.tensor([[[0.0, 0.0, math.log(2.0)], [1.0, 0.0, 0.0]]])  # (B=1, Q=2, A=3)
    target = torch.tensor([[2, 1]])
    want = -(math.log(2 / 4) + math.log(1 / (math.e + 2))) / 2
    assert dpt_loss(logits, target).item() == pytest.approx(want, rel=1e-6)
    with pytest.raises(ValueError):
        dpt_loss(logits, torch.tensor([2, 1]))


def test_icpo_loss_hand_computed():
    # two steps: a preferred (y=1) then b preferred (y=0); third step masked (same actions)
    logp_a = torch.log(torch.tensor([[0.5, 0.2, 0.3]]))
    logp_b = torch.log(torch.tensor([[0.1, 0.6, 0.3]]))
    label = torch.tensor([[1, 0, 1]], dtype=torch.int8)
    mask = torch.tensor([[True, True, False]])
    beta, lam = 2.0, 0.5
    step1 = -math.log(sig(beta * (math.log(0.5) - lam * math.log(0.1))))
    step2 = -math.log(sig(beta * (math.log(0.6) - lam * math.log(0.2))))
    got = icpo_loss(logp_a, logp_b, label, beta, lam, mask).item()
    assert got == pytest.approx((step1 + step2) / 2, rel=1e-6)
    unmasked = icpo_loss(logp_a, logp_b, label, beta, lam).item()
    step3 = -math.log(sig(beta * (1 - lam) * math.log(0.3)))
    assert unmasked == pytest.approx((step1 + step2 + step3) / 3, rel=1e-6)


def test_icpo_loss_gradient_raises_preferred_action():
    logits = torch.zeros(1, 1, 5, requires_grad=True)
    logp = torch.log_softmax(logits, -1)
    loss = icpo_loss(logp[..., 0], logp[..., 1], torch.ones(1, 1), beta=1.0, lam=0.1)
    loss.backward()
    assert logits.grad[0, 0, 0] < 0 < logits.grad[0, 0, 1]  # descent raises a+, lowers a-


def test_icpo_gaussian_loss_hand_computed():
    mean = torch.tensor([[[0.0, 0.0]]])
    pos, neg = torch.tensor([[[1.0, 0.0]]]), torch.tensor([[[0.0, 2.0]]])
    beta, gamma = 1.0, 0.5
    want = -math.log(sig(beta / (2 * gamma) * (4.0 - 1.0)))
    assert icpo_gaussian_loss(mean, pos, neg, beta, gamma).item() == pytest.approx(want, rel=1e-6)


def test_summary_is_rliables_stratified_bootstrap_with_the_iqm():
    # IQM of 1..8: the middle half 3, 4, 5, 6 -> 4.5; one score: an interval of no width
    s = summarize(np.arange(1.0, 9.0))
    assert (s.mean, s.iqm, s.n) == (4.5, 4.5, 8) and s.ci_low < 4.5 < s.ci_high
    assert summarize(np.array([7.0]))[:4] == (7.0, 7.0, 7.0, 7.0)
    # the tasks are strata: seeds that agree on every task leave nothing to resample, however far
    # apart the tasks are (a bootstrap over all 30 units would give a wide interval)
    agree = np.tile(np.array([0.0, 50.0, 100.0]), (10, 1))  # (runs, tasks)
    same = summarize(agree)
    assert same.ci_low == pytest.approx(50.0) and same.ci_high == pytest.approx(50.0) and same.n == 30
    pooled = summarize(agree.ravel())
    assert pooled.ci_high - pooled.ci_low > 20
    # seeded: the same interval twice, and the caller's numpy global generator left as it was
    x = np.random.default_rng(3).normal(size=(3, 20))
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    assert summarize(x) == summarize(x)
    assert (np.random.get_state()[1] == before).all()
    # a single seed: its tasks are resampled (the interval has width)
    one = summarize(x[:1])
    assert one.ci_low < one.mean < one.ci_high
    # a figure not measured stays NaN (its mean would be), with no interval
    assert all(math.isnan(v) for v in summarize(np.array([1.0, np.nan]))[:4])


def test_vectorised_interval_is_rliables_stratified_bootstrap(monkeypatch):
    """The interval drawn all at once (report.stats) against rliable's own StratifiedBootstrap
    (percentile method), 20,000 resamples each: the endpoints agree to 3 % of the interval's width
    (their Monte Carlo spread is about 0.5 %), for seeds x tasks, one stratum, and curves."""
    from rliable import library

    from icprl.report import stats

    monkeypatch.setattr(stats, "BOOTSTRAP_REPS", 20_000)
    rng = np.random.default_rng(7)
    for x in (rng.normal(size=(3, 20)), rng.exponential(size=(10, 3)), rng.normal(size=(12, 1)),
              rng.normal(size=(3, 6, 4)) + np.arange(4)):  # fmt: skip
        state = np.random.get_state()
        np.random.seed(0)
        statistic = (lambda s: np.array([s.mean()])) if x.ndim == 2 else (lambda s: s.mean(axis=(0, 1)))
        ref = library.get_interval_estimates({"x": x}, statistic, reps=20_000)[1]["x"].reshape(2, -1)
        np.random.set_state(state)
        ours = stats._mean_interval(x).reshape(2, -1)
        width = ref[1] - ref[0]
        assert (width > 0).all() and (np.abs(ours - ref) <= 0.03 * width).all(), (x.shape, ours, ref)


def test_curve_summary_bootstraps_only_the_asked_horizons():
    x = np.random.default_rng(0).normal(size=(3, 10, 6)) + np.arange(6)  # (runs, problems, H)
    mean, low, high = summarize_curves(x, np.array([0, 5]))
    assert mean == pytest.approx(x.mean(axis=(0, 1)))
    assert np.isnan(low[1:5]).all() and (low[[0, 5]] < mean[[0, 5]]).all() and (high[[0, 5]] > mean[[0, 5]]).all()
    at_last = summarize(x[:, :, 5])
    assert (low[5], high[5]) == pytest.approx((at_last.ci_low, at_last.ci_high), abs=0.1)


def test_profile_splits_a_fit_into_train_start_load_steps_validation():
    """A fit of 10 s wall whose worker took 6 s (3 s of steps, 1 s of validation): 4 s of Train
    start-up and end, 2 s of loading; a reused fit counts its deployment only."""
    f = fit_profile("icpo", 0, TrialTiming(10.0, 0.5, worker_seconds=6.0, steps_seconds=3.0, val_seconds=1.0))
    assert (f.train_overhead, f.load_seconds, f.steps_seconds, f.val_seconds) == (4.0, 2.0, 3.0, 1.0)
    old = fit_profile("dpt", 0, TrialTiming(None, 0.25))
    assert old.steps_seconds == 0.0 and math.isnan(old.train_overhead)
    p = StudyProfile("darkroom_iprl", "default", 0.0, 5.0, (f, old), 0.0, 1.5)
    assert p.fit_sums() == {"train": 4.0, "load": 2.0, "steps": 3.0, "validation": 1.0, "deploy": 0.75}
    md = profile_table([p], sweep_seconds=40.0, trials_seconds=20.0, cpus=2)
    row = next(ln for ln in md.splitlines() if ln.startswith("| darkroom_iprl"))
    assert row == "| darkroom_iprl | 0.0 | 5.0 | 1 (+1 reused) | 4.0 | 2.0 | 3.0 | 1.0 | 0.8 | 0.0 | 1.5 |"
    # 40 s = 5 (data) + 20 (trials) + 1.5 (report) + 13.5 (the rest); 10.75 trial-seconds, 4 of Train's
    assert "experts and data 5.0 s (12 %)" in md and "the rest (Ray start" in md and "14 s (34 %)" in md
    assert "sum to 11 trial-seconds" in md and "Train's start-up and end 4.0 (37 %)" in md


def test_estimate_runs_shared_deployments_beside_the_reports():
    """After the trials the driver writes reports one after another while the deployments of shared
    fits run on the cluster's CPUs: the phase takes the longer of the two."""
    from icprl import estimate

    a = estimate.StudyCost(1.0, (), 0, (), report_seconds=4.0)
    b = estimate.StudyCost(1.0, (), 0, (), report_seconds=2.0, remote_seconds=20.0)
    assert estimate.sweep_seconds([a, b], 2, 1.0, set())["report"] == 10.0  # 20 s of deployments on 2 CPUs
    assert estimate.sweep_seconds([a, b], 8, 1.0, set())["report"] == 6.0  # the reports' 4 + 2 s


def test_a_step_prices_the_context_and_each_query_apart():
    """The two-pass transformer's step: with no queries, the context's FLOPs and the per-layer overhead
    alone; each query adds its weights' FLOPs, its attention over the context and the query-pass
    scores' own cost, the same for every query (linear in Q), and a longer context makes each
    query dearer."""
    from icprl import estimate
    from icprl.config import ModelConfig

    m = ModelConfig(n_layer=4, n_head=2, n_embd=32)
    b, c = 32, 150
    base = estimate.step_seconds(m, b, c, 0)
    flops = 6 * b * c * 12 * 4 * 32 * 32 + 6 * b * 4 * 32 * c * c
    assert base == pytest.approx(estimate.STEP_OVERHEAD * 4 + flops / estimate.FLOPS)
    one = estimate.step_seconds(m, b, c, 1) - base
    per_query = (6 * b * 12 * 4 * 32 * 32 + 6 * b * 4 * 32 * c) / estimate.FLOPS
    assert one == pytest.approx(per_query + estimate.QUERY_SCORE_SECONDS * b * 4 * 2 * (c + 1))
    assert estimate.step_seconds(m, b, c, 50) - base == pytest.approx(50 * one)
    assert estimate.step_seconds(m, b, 2 * c, 1) - estimate.step_seconds(m, b, 2 * c, 0) > one


def test_the_step_model_matches_the_sweeps_it_was_fitted_to():
    """Every step the constants were fitted to (inside laptop sweeps, two fits side by side on 2 cores)
    is priced within 25 % of what it measured, so a change of formula or constant that no longer fits
    them fails here rather than in a user's start line."""
    from icprl import estimate

    assert len(estimate.CALIBRATION) >= 6
    for c in estimate.CALIBRATION:
        priced = estimate.step_seconds(c.model, c.batch, c.context, c.queries)
        assert priced == pytest.approx(c.seconds, rel=0.25), c.what


def test_a_stores_records_price_their_own_fits_and_pace_the_others():
    """``calibrate``: a fit with a record costs what it took, one ``--resume`` reuses its evaluation, and
    every other fit the model's time times its study's measured fits' median ratio, or all studies'
    where its own has none (here 0.5 and 1.5 of the model for two fits of 100 modelled seconds: 1.0; with a
    third at 0.8: 0.8)."""
    from icprl import estimate
    from icprl.config import ModelConfig, TrainConfig

    stage = estimate.Stage.of("dpt", ModelConfig(n_layer=1, n_head=1, n_embd=8), TrainConfig(max_steps=1), 4, 1)
    trial = estimate.TrialCost("dpt", 0, (stage,), 0.0)
    model = trial.modelled
    trials = tuple(estimate.TrialCost(a, s, (stage,), 0.0) for a in ("dpt", "icpo") for s in (0, 1))
    costs = [estimate.StudyCost(1.0, (), 0, trials), estimate.StudyCost(1.0, (), 0, trials[:1])]
    measured = {(0, "dpt", 0): 0.5 * model, (0, "dpt", 1): 1.5 * model}
    priced, cal = estimate.calibrate(costs, measured, {(1, "dpt", 0): 3.0})
    assert cal == estimate.Calibration(measured=2, reused=1, factor=1.0, scaled=2, paces={"": 1.0})
    assert [t.seconds for t in priced[0].trials] == pytest.approx([0.5 * model, 1.5 * model, model, model])
    assert priced[1].trials[0].seconds == 3.0  # reused: its evaluation only
    measured[(0, "icpo", 0)] = 0.8 * model
    priced, cal = estimate.calibrate(costs, measured, {})
    assert cal.factor == pytest.approx(0.8) and (cal.measured, cal.reused, cal.scaled) == (3, 0, 2)
    assert priced[0].trials[3].seconds == pytest.approx(0.8 * model)
    assert priced[1].trials[0].seconds == pytest.approx(0.8 * model)  # a record is its study run's own
    measured[(1, "dpt", 0)] = 2.0 * model  # study b's own pace: its fits no longer take study a's
    costs.append(estimate.StudyCost(1.0, (), 0, trials[:1]))
    priced, cal = estimate.calibrate(costs, measured, {}, ["a", "b", "c"])
    assert cal.paces == pytest.approx({"a": 0.8, "c": 1.15})  # c has no record: every study's median
    assert [t.seconds for t in priced[0].trials] == pytest.approx([0.5 * model, 1.5 * model, 0.8 * model, 0.8 * model])
    assert priced[2].trials[0].seconds == pytest.approx(1.15 * model)
    assert estimate.calibrate(costs[:2], {}, {})[1] == estimate.Calibration(scaled=5, paces={"": 1.0})  # the model
