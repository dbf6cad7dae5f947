"""T-PRL: eq. 10, DIT's returns-to-go and weights, the reward estimator on a two-task toy, and the
T-PRL data and stages on a real smoke dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from icprl.behavior import darkroom as beh
from icprl.config import ModelConfig, TrainConfig, preset
from icprl.datasets import build
from icprl.datasets import pairs as dpairs
from icprl.datasets import tprl as tdata
from icprl.deploy.preferences import preference_metrics
from icprl.models import reward_labels
from icprl.models.tprl import GridCodec, RewardEstimator
from icprl.objectives import icrg
from icprl.pretrain import checkpoint
from icprl.pretrain import icrg as picrg
from icprl.pretrain.fit import fit_module
from icprl.store import io
from icprl.studies import darkroom_tprl
from icprl.tasks import darkroom as dr


def test_pair_reward_loss_hand_computed():
    pos = torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    neg = torch.tensor([[0.0, 0.5, 0.0], [1.0, 1.0, 0.0]])
    # sums: 1.5 vs 0.5 -> d = 1; 0 vs 2 -> d = -2
    want = -(math.log(1 / (1 + math.exp(-1.0))) + math.log(1 / (1 + math.exp(2.0)))) / 2
    assert icrg.pair_reward_loss(pos, neg).item() == pytest.approx(want, rel=1e-6)
    with pytest.raises(ValueError):
        icrg.pair_reward_loss(pos, neg[:, :2])


def test_returns_to_go_and_dit_weights_on_a_small_trajectory():
    r = torch.tensor([[0.0, 1.0, 0.0, 2.0]])
    g = icrg.returns_to_go(r, 0.5)
    # G_3 = 2, G_2 = 0 + 0.5 * 2 = 1, G_1 = 1 + 0.5 = 1.5, G_0 = 0 + 0.75
    torch.testing.assert_close(g, torch.tensor([[0.75, 1.5, 1.0, 2.0]]))
    torch.testing.assert_close(icrg.returns_to_go(r, 1.0), torch.tensor([[3.0, 3.0, 2.0, 2.0]]))
    adv = torch.tensor([[0.0, math.log(3.0)]])
    w = icrg.dit_weights(adv, eta=1.0, clip=100.0)
    torch.testing.assert_close(w, torch.tensor([[0.5, 1.5]]))  # exp(A) = 1, 3; mean 2
    big = icrg.dit_weights(torch.tensor([[0.0, 0.0, 1000.0]]), eta=1.0, clip=2.5)
    assert torch.isfinite(big).all() and big.max().item() == pytest.approx(2.5)  # no overflow, clipped
    torch.testing.assert_close(icrg.dit_weights(adv * 10, eta=10.0, clip=100.0), w)  # only A / eta matters
    logits = torch.log(torch.tensor([[[0.25, 0.75], [0.5, 0.5]]]))
    nll = icrg.weighted_nll(logits, torch.tensor([[1, 0]]), torch.tensor([[2.0, 1.0]]))
    assert nll.item() == pytest.approx(-(2 * math.log(0.75) + math.log(0.5)) / 2)


def _toy_pairs(goals: np.ndarray, n: int, seed: int) -> dpairs.PairBatch:
    """Pairs of DarkRoom rollouts (mixture p ~ U(0, 1)) on the given goals, labelled by true return."""
    rng = np.random.default_rng(seed)
    g = goals[rng.integers(0, len(goals), n)]
    out = {}
    for k in ("1", "2", "3"):
        ro = beh.rollout_mixed(g, rng.random(n), 20, 5, "random", rng)
        out |= {
            f"obs_{k}": ro.states,
            f"action_{k}": ro.actions,
            f"next_obs_{k}": ro.next_states,
            f"reward_{k}": ro.rewards,
        }
    label = (out["reward_1"].sum(1) > out["reward_2"].sum(1)).astype(np.int64)
    t = lambda x, dt=torch.float32: torch.as_tensor(np.asarray(x)).to(dt)  # noqa: E731
    fields = {name: t(v, torch.long if name.startswith("action") else torch.float32) for name, v in out.items()}
    q = torch.zeros(n, 1, 2)
    return dpairs.PairBatch(**fields, label=t(label), query_obs=q, query_action=torch.zeros(n, 1, dtype=torch.long)), g


@pytest.mark.slow
def test_reward_estimator_learns_a_two_task_toy():
    """Two goals; R_psi conditioned on one pair of a task must rank the other pairs of that task."""
    goals = np.array([[0, 0], [4, 4]])
    b, g = _toy_pairs(goals, 600, 0)
    task = (g[:, 0] == 4).astype(np.int64)
    partner = np.empty(len(task), np.int64)
    for t in (0, 1):
        rows = np.flatnonzero(task == t)
        partner[rows] = np.roll(rows, -1)
    torch.manual_seed(0)
    model = RewardEstimator(GridCodec(5, dr.N_ACTIONS), 20, ModelConfig(n_layer=2, n_head=2, n_embd=32))
    data = picrg.reward_data(b, partner)
    tc = TrainConfig(lr=2e-3, batch_size=32, max_steps=400, eval_every=400, patience=1)
    fit_module(
        model, lambda m, d, _: picrg.reward_loss(m, model, d), data, data, tc, 0, torch.device("cpu"), lambda *a: None
    )
    test, tg = _toy_pairs(goals, 200, 1)
    ttask = (tg[:, 0] == 4).astype(np.int64)
    meta = tdata.Meta(ttask, np.array(["x"] * 200), np.zeros(200, np.int64), np.zeros(200))
    metrics = preference_metrics(model, test, meta)
    assert metrics["pref_accuracy"] >= 0.9, metrics
    assert metrics["reward_hat_goal"] > metrics["reward_hat_other"]


class _SumCore(torch.nn.Module):
    """A stand-in R_psi: reward = x-coordinate of the query cell + the context's first preferred cell's
    x (a per-context constant, the offset eq. 10 cannot see) + 10 * the query's action."""

    def context_tokens(self, pos, neg):
        return pos[0][:, :1, :1]  # (B, 1, 1): x of the preferred trajectory's first cell

    def forward(self, tokens, obs, action):
        return obs[..., 0] + tokens[:, :, 0] + 10 * action.float()

    def encode_context(self, tokens):
        return tokens

    rewards_cached = forward


def test_cached_rewards_equal_one_joint_pass_per_trajectory():
    """reward_labels encodes each conditioning pair once and scores every query trajectory against
    it; that must be R_psi's joint (context + queries) pass, across chunks of rows."""
    torch.manual_seed(0)
    size, h, n = 5, 7, 9
    core = RewardEstimator(GridCodec(size, 5), h, ModelConfig(n_layer=2, n_head=2, n_embd=16)).eval()

    def traj():
        return dpairs.Traj(torch.randint(0, size, (n, h, 2)).float(), torch.randint(0, 5, (n, h)),
                           torch.randint(0, size, (n, h, 2)).float())  # fmt: skip

    t1, t2, t3 = traj(), traj(), traj()
    z = torch.zeros(n, h)
    b = dpairs.PairBatch(*t1, *t2, *t3, torch.randint(0, 2, (n,)), z, z, z, z, z)
    pos, neg = b.ordered()
    with torch.no_grad():
        tokens = core.context_tokens(tuple(pos), tuple(neg))
        joint = {k: core(tokens, t.obs, t.action) for k, t in (("pos", pos), ("neg", neg), ("t3", t3), ("t1", t1))}
    (r3, r1), gauge = reward_labels.score(core, b, (t3, t1), gauge=True, chunk=4)
    torch.testing.assert_close(r3, joint["t3"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(r1, joint["t1"], atol=1e-5, rtol=1e-5)
    own = torch.cat([joint["pos"], joint["neg"]], 1).mean(1, keepdim=True)
    torch.testing.assert_close(gauge, own, atol=1e-5, rtol=1e-5)
    (gauged,) = reward_labels.label_rewards(core, b, (t3,), "pair")
    torch.testing.assert_close(gauged, joint["t3"] - own, atol=1e-5, rtol=1e-5)
    # one conditioning pair (row 2) for every row: encoded once and broadcast, as row 2 repeated
    one = b.__class__(*(x[2:3] for x in b))
    rep = b.__class__(*(x[[2] * n] for x in b))
    shared = reward_labels.score_shared(core, one, (t3, t1), chunk=4)
    for got, want in zip(shared, reward_labels.score(core, rep, (t3, t1))[0], strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_conditioning_rows_take_the_first_pairs_of_each_quality():
    task = np.array([0] * 7 + [1] * 2)
    quality = np.array(["low", "medium", "high"] * 3)  # cycling, as the validation pairs
    got = [(rows.tolist(), cond.tolist()) for rows, cond in dpairs.conditioning_rows(task, quality, 2)]
    assert got == [([0, 1, 2, 3, 4, 5, 6], [0, 1, 2, 3, 4, 5]), ([7, 8], [7, 8])]
    assert [c.tolist() for _, c in dpairs.conditioning_rows(task, quality)] == [list(range(7)), [7, 8]]


def test_pair_gauge_removes_the_per_context_offset():
    b, _ = _toy_pairs(np.array([[0, 0], [4, 4]]), 6, 3)
    core = _SumCore()
    pos, neg = b.ordered()
    (raw,) = reward_labels.label_rewards(core, b, (b.traj(3),), "none")
    torch.testing.assert_close(raw, b.obs_3[..., 0] + pos.obs[:, :1, 0] + 10 * b.action_3.float())
    # the gauge: mean reward over the context pair's own 2 H steps
    want = torch.cat([pos.obs[..., 0] + 10 * pos.action, neg.obs[..., 0] + 10 * neg.action], 1).float().mean(1)
    torch.testing.assert_close(reward_labels.pair_gauge(core, b)[:, 0], want + pos.obs[:, 0, 0])
    gauged, gauged_1 = reward_labels.label_rewards(core, b, (b.traj(3), b.traj(1)), "pair")
    torch.testing.assert_close(gauged, raw - (want + pos.obs[:, 0, 0])[:, None])
    # the context's offset is gone: the gauged labels no longer depend on it
    torch.testing.assert_close(gauged, b.obs_3[..., 0] + 10 * b.action_3.float() - want[:, None])
    torch.testing.assert_close(gauged_1, b.obs_1[..., 0] + 10 * b.action_1.float() - want[:, None])
    with pytest.raises(ValueError, match="reward_gauge"):
        reward_labels.label_rewards(core, b, (b.traj(3),), "trajectory")


def test_partner_sampler_draws_uniformly_from_the_other_rows_of_the_task():
    task = np.array([3, 1, 3, 2, 1, 3, 3])  # rows need not be grouped; task 2 has a single row
    rows = torch.arange(len(task)).repeat(300)
    got = picrg.PartnerSampler(task, seed=0)(rows).numpy()
    r = rows.numpy()
    assert (task[got] == task[r]).all()
    alone = task[r] == 2
    assert (got[~alone] != r[~alone]).all() and (got[alone] == 3).all()
    counts = np.bincount(got[r == 0], minlength=len(task))  # row 0's task-mates: rows 2, 5 and 6
    assert set(np.flatnonzero(counts)) == {2, 5, 6} and counts[[2, 5, 6]].min() > 70, counts
    assert (np.bincount(got[r == 1], minlength=len(task)) == np.eye(len(task))[4] * 300).all()
    np.testing.assert_array_equal(picrg.PartnerSampler(task, seed=0)(rows).numpy(), got)  # seeded


@pytest.fixture(scope="module")
def smoke_tprl(tmp_path_factory):
    cfg = preset("smoke")
    p, make = tdata.plan(cfg)
    return cfg, build.write_tables_local(
        p.digest, tmp_path_factory.mktemp("tprl"), {tdata.TABLE: list(p.shards)}, make, p.manifest
    )


def test_tprl_rows_labels_and_partners(smoke_tprl):
    cfg, ds = smoke_tprl
    b, m = tdata.load(ds, "train")
    r1, r2 = b.reward_1.sum(1), b.reward_2.sum(1)
    decided = (r1 - r2).abs() > 10  # BT on returns at temperature 1: a gap of 10 is decided
    assert decided.any() and torch.equal(b.label[decided].bool(), (r1 > r2)[decided])
    assert all(m.task_id[m.partner] == m.task_id) and all(m.partner != np.arange(len(m.partner)))
    pos, neg = b.ordered()
    torch.testing.assert_close(pos.obs[b.label.bool()], b.obs_1[b.label.bool()])
    torch.testing.assert_close(neg.obs[b.label.bool()], b.obs_2[b.label.bool()])
    _, tm = tdata.load(ds, "test")
    assert sorted(set(tm.quality)) == ["high", "low", "medium"]
    # the true reward is the goal indicator of the next cell (DarkRoom), stored only for metrics
    goals = np.asarray(build.plan(cfg.env, cfg.data).goals)[m.task_id]
    nxt = b.next_obs_3.long().numpy()
    want = np.stack([dr.rewards(nxt[:, h], goals) for h in range(nxt.shape[1])], 1)
    np.testing.assert_allclose(b.reward_3.numpy(), want)


def test_icrg_stages_and_deployment_run(smoke_tprl, tmp_path):
    cfg, ds = smoke_tprl
    seen: list[str] = []
    ck = darkroom_tprl.STUDY.fit(cfg, "icrg", 0, ds, torch.device("cpu"), lambda m, c: seen.append(m.get("stage", "")))
    assert {"reward", "values", "policy"} <= set(seen)
    assert set(ck["state_dict"]) == {"reward", "qv", "policy"} and ck["best_step"] > 0
    checkpoint.save(ck, tmp_path)
    e = darkroom_tprl.STUDY.evaluate(cfg, str(tmp_path), str(ds), 0)
    assert e.values.shape == (len(e.task_id), cfg.eval.episodes_per_context)
    assert 0.0 <= e.metrics["pref_accuracy"] <= 1.0 and -1.0 <= e.metrics["reward_pearson"] <= 1.0
    assert -1.0 <= e.metrics["reward_pearson_dit"] <= 1.0
    # the checkpoint's gauge labels the behavior trajectory: its own config, not the caller's
    assert ck["config"]["tprl"]["reward_gauge"] == cfg.tprl.reward_gauge == "pair"


def test_icrg_trains_in_its_own_precision_under_the_name_of_that_training(smoke_tprl, tmp_path):
    """``tprl.per_algo.icrg.precision=bf16``: ICRG's three stages run in bf16 and DP²T stays fp32; ICRG's
    fit is named as ``tprl.train.precision=bf16``'s, DP²T's as the default's. Its checkpoint deploys
    on the validation tasks (``--eval-split validation``) as on the held-out ones."""
    import dataclasses

    from icprl.app import cli
    from icprl.config import config_hash, one_fit, override

    cfg, ds = smoke_tprl
    own = override(cfg, {"tprl.per_algo.icrg.precision": "bf16"})
    shared = override(cfg, {"tprl.train.precision": "bf16"})

    def name(c, algo):
        f = one_fit(c, "tprl.algos", algo)
        return config_hash(f.env, f.data, f.tprl)

    assert name(own, "icrg") == name(shared, "icrg") != name(cfg, "icrg")
    assert name(own, "dp2t") == name(cfg, "dp2t") != name(shared, "dp2t")
    assert own.tprl.train_of("icrg") == dataclasses.replace(cfg.tprl.train, precision="bf16")
    assert own.tprl.train_of("dp2t") == cfg.tprl.train
    bad = override(cfg, {"tprl.per_algo.dp2t.max_steps": -3})
    assert cli.check(bad, "darkroom_tprl") == "tprl.per_algo.dp2t.max_steps = -3: must be >= 1, or 0 for tprl.train's"
    dev = torch.device("cpu")
    ck = darkroom_tprl.STUDY.fit(own, "icrg", 0, ds, dev, lambda m, c: None)
    assert ck["bf16"] == 1.0 and {s["bf16"] for s in ck["stages"].values()} == {1.0}
    assert darkroom_tprl.STUDY.fit(own, "dp2t", 0, ds, dev, lambda m, c: None)["bf16"] == 0.0
    checkpoint.save(ck, tmp_path)
    manifest = io.read_manifest(ds)
    for split in ("val", "test"):
        e = darkroom_tprl.STUDY.evaluate(own, str(tmp_path), str(ds), 0, split)
        assert set(e.task_id) == set(manifest["splits"][split])
        assert sorted(set(e.group)) == ["high", "low", "medium"]
        assert 0.0 <= e.metrics["pref_accuracy"] <= 1.0
    acc, n = darkroom_tprl.bayes_reference(str(ds), cfg, "val")
    assert n > 0 and 0.5 <= acc <= 1.0


def test_bayes_bound_closed_form_pieces():
    from icprl.report import bayes_bound as tb

    # returns under every goal of a 3x3 grid: next cells (0,0), (1,1), (1,1)
    r = tb.goal_returns(np.array([[[0, 0], [1, 1], [1, 1]]]), 3)
    assert r.shape == (1, 9) and r[0, 4] == 2 and r[0, 0] == 1 and r[0].sum() == 3
    # one step from (0, 0) moving +x on a 2x2 grid, p = 0.5: +x is optimal for goals (1, 0), (1, 1)
    ll = tb.action_log_likelihood(np.array([[[0, 0]]]), np.array([[0]]), [0.5], 2)
    np.testing.assert_allclose(np.exp(ll[0]), [0.1, 0.1, 0.6, 0.6])  # goals (0,0), (0,1), (1,0), (1,1)
    # p unknown: the mean of the likelihoods over the mixtures
    ll2 = tb.action_log_likelihood(np.array([[[0, 0]]]), np.array([[0]]), [0.5, 0.0], 2)
    np.testing.assert_allclose(np.exp(ll2[0]), [(0.1 + 0.2) / 2] * 2 + [(0.6 + 0.2) / 2] * 2)


def test_bayes_bound_finds_the_goal_a_pair_dwells_on():
    from icprl.report import bayes_bound as tb

    size, h = 5, 12
    stay = lambda cell: (np.tile(cell, (1, h, 1)), np.full((1, h), 4), np.tile(cell, (1, h, 1)))  # noqa: E731
    o1, a1, n1 = stay([3, 2])  # preferred: stays on one cell
    o2, a2, n2 = stay([0, 0])
    post = tb.goal_posterior((o1, o2), (a1, a2), (n1, n2), np.array([1]), [0.8], size, 1.0)
    assert post.shape == (1, size * size) and post[0, 3 * size + 2] > 0.999
    # ranking other pairs by that posterior: the trajectory ending on (3, 2) wins; a tie is skipped
    nxt = np.array([[[3, 2]] * h, [[1, 1]] * h, [[1, 1]] * h])  # rows 1-3: trajectory 1
    nxt2 = np.array([[[1, 1]] * h, [[3, 2]] * h, [[1, 1]] * h])  # trajectory 2
    posterior = np.vstack([post, post, post, post])
    r1 = tb.goal_returns(np.vstack([n1, nxt]), size)
    r2 = tb.goal_returns(np.vstack([n2, nxt2]), size)
    true1, true2 = r1[:, 3 * size + 2], r2[:, 3 * size + 2]
    acc, n = tb.bayes_pref_accuracy(posterior, r1, r2, true1, true2, np.zeros(4, np.int64))
    assert (acc, n) == (1.0, 9)  # 4 conditioning rows x 3 others, minus the 3 scorings of the tie row


def test_bayes_reference_on_the_smoke_data(smoke_tprl):
    cfg, ds = smoke_tprl
    acc, n = darkroom_tprl.bayes_reference(str(ds), cfg)
    assert n > 0 and 0.8 <= acc <= 1.0  # the context's actions all but give the goal away
