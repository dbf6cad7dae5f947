"""Dueling bandits: problems, the weak-regret metric, and Double Thompson Sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from icprl.behavior.dts import DoubleThompsonSampling
from icprl.tasks import dueling_bandit as db


def test_problems_shared_features_disjoint_draws():
    phi = db.arm_features(20, 10, feature_seed=0)
    assert phi.shape == (20, 10)
    np.testing.assert_array_equal(phi, db.arm_features(20, 10, feature_seed=0))
    train, test = db.problems(50, 10, seed=0, stream=0), db.problems(50, 10, seed=0, stream=1)
    assert not np.isclose(train[:, None, :], test[None, :, :]).all(-1).any()
    assert abs(phi.var() - 0.1) < 0.03 and abs(np.concatenate([train, test]).var() - 0.1) < 0.03


def test_weak_regret_hand_computed():
    r = np.array([[0.1, 0.5, -0.2], [1.0, 0.0, 0.3]])
    first, second = np.array([[0, 2], [1, 0]]), np.array([[2, 1], [2, 0]])
    want = np.array([[min(0.4, 0.7), min(0.7, 0.0)], [min(1.0, 0.7), 0.0]])
    np.testing.assert_allclose(db.weak_regret(r, first, second), want)


def test_pair_generators():
    rng = np.random.default_rng(0)
    a, b = db.uniform_pairs(100, 200, 20, rng)
    assert (a != b).all() and a.min() == 0 and b.max() == 19
    counts = np.bincount(a.ravel(), minlength=20)
    assert counts.min() > 0.8 * counts.mean()
    a, b = db.dirichlet_pairs(50, 200, 20, rng)
    assert a.shape == (50, 200) and 0 <= a.min() and a.max() < 20
    # each context concentrates on its own behavior policy: far from uniform
    top = np.array([np.bincount(row, minlength=20).max() for row in a])
    assert np.median(top) > 2 * 200 / 20


def test_dts_bounds_and_candidates_three_arms():
    dts = DoubleThompsonSampling(3, alpha=0.51, seed=0)
    # arm 0 beat arm 1 three times and lost once; arm 2 never played against arm 1
    for first, second, won in [(0, 1, True)] * 3 + [(0, 1, False)] + [(0, 2, True), (2, 0, True)]:
        dts.update(first, second, won)
    assert dts.t == 6
    upper, lower = dts.bounds()
    c01 = math.sqrt(0.51 * math.log(6) / 4)
    c02 = math.sqrt(0.51 * math.log(6) / 2)
    assert upper[0, 1] == pytest.approx(0.75 + c01) and lower[0, 1] == pytest.approx(0.75 - c01)
    assert upper[1, 0] == pytest.approx(0.25 + c01) and lower[1, 0] == pytest.approx(0.25 - c01)
    assert upper[0, 2] == pytest.approx(0.5 + c02) and lower[2, 0] == pytest.approx(0.5 - c02)
    assert upper[1, 2] == 1.0 and lower[1, 2] == 0.0  # never compared
    assert np.all(np.diag(upper) == 0.5) and np.all(np.diag(lower) == 0.5)
    # Copeland upper scores: arm 0 -> U01 > .5, U02 > .5: 2; arm 1 -> U10 = .25 + .56 > .5, U12 = 1: 2;
    # arm 2 -> U20 > .5, U21 = 1: 2. All tie until the bounds tighten.
    assert c01 > 0.25
    np.testing.assert_array_equal(dts.candidates(), [0, 1, 2])
    for _ in range(40):
        dts.update(0, 1, True)
    # now U10 < 1/2: arm 1 loses its Copeland point against arm 0
    assert dts.bounds()[0][1, 0] < 0.5
    assert 1 not in dts.candidates()


def test_dts_exploits_a_clear_condorcet_winner():
    dts = DoubleThompsonSampling(3, seed=1)
    for _ in range(200):
        dts.update(0, 1, True)
        dts.update(0, 2, True)
        dts.update(1, 2, True)
    for _ in range(20):
        first, second = dts.select_pair()
        assert first == 0  # the Condorcet winner is the only candidate
        # P(i beats 0) samples from Beta(1, 201) for i != 0 are tiny, while theta2[0] = 1/2: it duels itself
        assert second == 0


def test_dts_online_regret_is_sublinear():
    rng = np.random.default_rng(0)
    r = np.array([[1.5, 0.0, 0.2, -0.3, 0.1, 0.4]])  # a clear winner
    dts = DoubleThompsonSampling(6, seed=0)
    regret = []
    for _ in range(3000):
        a, b = dts.select_pair()
        y = db.duel(r, np.array([a]), np.array([b]), rng)[0]
        dts.update(a, b, bool(y))
        regret.append(db.weak_regret(r, np.array([a]), np.array([b]))[0])
    regret = np.array(regret)
    early, late = regret[:300].mean(), regret[-300:].mean()
    assert late < 0.25 * early
    cum = np.cumsum(regret)
    assert cum[2999] < 1.5 * cum[1499]  # linear growth would double it


# ------------------------------------------------------------------------------ data and ICPO
import torch  # noqa: E402

from icprl.config import preset  # noqa: E402
from icprl.datasets import bandit as bdata  # noqa: E402
from icprl.datasets import build  # noqa: E402
from icprl.deploy.bandit import behavior_regret, dts_regret, policy_regret  # noqa: E402
from icprl.store import io  # noqa: E402
from icprl.studies import dueling_bandit  # noqa: E402


@pytest.fixture(scope="module")
def bandit_dataset(tmp_path_factory):
    cfg = preset("smoke").bandit
    p = bdata.plan(cfg)
    tables = {"bandit": list(p.shards)}
    return build.write_tables_local(p.digest, tmp_path_factory.mktemp("bandit"), tables, p.table, p.manifest)


def test_bandit_dataset_kinds_and_labels(bandit_dataset):
    cfg = preset("smoke").bandit
    train_b, thetas, phi = bdata.load(bandit_dataset, "train")
    assert len(train_b) == cfg.n_train and train_b.first.shape == (cfg.n_train, cfg.horizon)
    assert (train_b.first != train_b.second).all()  # uniform pairs are distinct
    r = db.arm_rewards(thetas, phi)
    np.testing.assert_array_equal(train_b.optimal_arm.numpy(), r.argmax(1))
    rows = np.arange(len(r))[:, None]
    gap = r[rows, train_b.first.numpy()] - r[rows, train_b.second.numpy()]
    y = train_b.label.numpy()
    assert y[gap > 0.3].mean() > 0.6 and y[gap < -0.3].mean() < 0.4  # Bradley-Terry on r(a) - r(a')
    test_ids = set(io.read_manifest(bandit_dataset)["splits"]["test"])
    for kind in bdata.KINDS:
        b, th, _ = bdata.load(bandit_dataset, "test", kind)
        assert len(b) == cfg.n_test
    assert not test_ids & set(io.read_manifest(bandit_dataset)["splits"]["train"])
    # DTS contexts are DTS's own online choices: it ends up comparing near-best arms
    b, th, ph = bdata.load(bandit_dataset, "test", "dts")
    early, late = behavior_regret(b, th, ph)[:, :20].mean(), behavior_regret(b, th, ph)[:, -50:].mean()
    assert late < early


def test_bandit_icpo_trains_and_deploys(bandit_dataset):
    cfg = preset("smoke")
    ck = dueling_bandit.STUDY.fit(cfg, "icpo", 0, bandit_dataset, torch.device("cpu"), lambda m, c: None)
    assert ck["study"] == "dueling_bandit" and ck["history"]
    policy = dueling_bandit.problem(cfg, "icpo", bandit_dataset, torch.device("cpu")).core
    policy.load_state_dict(ck["state_dict"])
    b, thetas, phi = bdata.load(bandit_dataset, "test", "uniform")
    reg = policy_regret(policy, b, thetas, phi, seed=0)
    assert reg.shape == (cfg.bandit.n_test, cfg.bandit.horizon) and (reg >= 0).all()
    dts = dts_regret(b, thetas, phi, 0.51, seed=0)
    assert dts.shape == reg.shape and (dts >= 0).all()
