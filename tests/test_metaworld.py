"""Meta-World reach: the fixed task split, the SAC-expert helpers and cache, the critic advantage,
the Gaussian policy, and the data and objectives on a real (tiny) expert."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import ray
import torch

from icprl import estimate
from icprl.behavior import expert as ex
from icprl.behavior import sac_experts as se
from icprl.behavior import sac_schedule as ss
from icprl.config import (
    MetaWorldConfig,
    ModelConfig,
    SACConfig,
    config_hash,
    fit_train,
    hash_view,
    one_fit,
    override,
    preset,
    settings,
    to_dict,
)
from icprl.datasets import metaworld as mwdata
from icprl.datasets import mw_labels
from icprl.deploy import metaworld as metaworld_deploy
from icprl.models import transformer as tfm
from icprl.models.gaussian import GaussianPolicy
from icprl.objectives.dpt import dpt_gaussian_loss
from icprl.pretrain import losses
from icprl.runtime import cluster, experts
from icprl.store import io
from icprl.studies import metaworld_iprl
from icprl.tasks import metaworld_reach as mw

TINY = MetaWorldConfig(
    horizon=20,
    n_tasks=4,
    n_test_tasks=1,
    n_val_tasks=1,
    sac=SACConfig(max_steps=200, eval_every=100, learning_starts=50),
    contexts_per_task=3,
    eval_contexts_per_task=1,
    queries_per_context=4,
    advantage_samples=4,
)


@pytest.fixture(scope="module")
def ray_local():
    cluster.init_ray(num_cpus=2)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def tiny_expert(tmp_path_factory):
    """A real (barely trained) SAC expert of task 0, trained in-process."""
    import tempfile

    task = mw.task_vectors(TINY.env_name, TINY.n_tasks, TINY.split_seed)[0]
    litter = lambda: set(Path(tempfile.gettempdir()).glob("SB3-*"))  # noqa: E731
    before = litter()
    path = se.train_expert(TINY, 0, task, tmp_path_factory.mktemp("experts"), progress=lambda s: None)
    assert litter() <= before, "SB3 left a log folder in the temp directory"
    return path, task


# ------------------------------------------------------------------------------------------- tasks
def test_ml1_goals_are_drawn_once_per_machine_and_redrawn_when_unreadable(tmp_path, monkeypatch):
    fresh = mw.ml1_goals("reach-v3", 0, tmp_path)  # drawn by ML1, written
    (f,) = tmp_path.iterdir()
    assert f.name.startswith("reach-v3-split0-metaworld") and f.suffix == ".npy"
    np.testing.assert_array_equal(np.load(f), fresh)

    def no_ml1(*a, **k):
        raise AssertionError("ML1 drawn again")

    import metaworld  # the module ml1_goals loads (lazily) when it draws

    monkeypatch.setattr(metaworld, "ML1", no_ml1)
    np.testing.assert_array_equal(mw.ml1_goals("reach-v3", 0, tmp_path), fresh)  # read back, not drawn
    monkeypatch.undo()
    f.write_bytes(b"half a file")
    np.testing.assert_array_equal(mw.ml1_goals("reach-v3", 0, tmp_path), fresh)  # drawn again, rewritten
    np.testing.assert_array_equal(np.load(f), fresh)
    assert [p.name for p in tmp_path.iterdir()] == [f.name]  # no temporary file left


def test_task_split_is_fixed_and_goals_hidden():
    a = mw.task_vectors("reach-v3", 50, 0)
    b = mw.task_vectors.__wrapped__("reach-v3", 50, 0)  # not the lru-cached array
    np.testing.assert_array_equal(a, b)
    assert a.shape == (50, 6) and len({tuple(g) for g in a[:, 3:]}) == 50  # 50 distinct goals
    assert not np.array_equal(mw.task_vectors("reach-v3", 50, 1), a)  # another split seed, another order
    split = mw.task_split(50, 5, 4)
    assert [len(split[k]) for k in ("train", "val", "test")] == [41, 4, 5]
    assert set(split["train"]).isdisjoint(split["test"]) and set(split["val"]).isdisjoint(split["test"])
    assert split == mw.task_split(50, 5, 4)
    env = mw.make_env("reach-v3", a[0], 7)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and np.all(obs[-3:] == 0)  # goal hidden
    shown, _ = mw.make_env("reach-v3", a[0], 7, goal_visible=True).reset(seed=0)
    np.testing.assert_allclose(shown[list(mw.GOAL)], mw.goal(a[0]), atol=1e-6)  # the goal, where the datasets keep it
    np.testing.assert_allclose(mw.hide_goal(shown[None])[0], obs, rtol=1e-6)  # what the experts see
    steps = 0
    while True:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            break
    assert steps == 7  # our horizon, not Meta-World's 500
    with pytest.raises(ValueError, match="n_tasks"):
        mw.task_vectors("reach-v3", 51, 0)
    with pytest.raises(ValueError, match="n_test_tasks"):
        mw.task_split(5, 3, 2)


# ----------------------------------------------------------------------------------- pure helpers
def test_advantage_estimator_on_a_closed_form_critic():
    # Q(s, a) = -||a - s||^2; pi(.|s) = N(m, sigma^2 I) in d dims, so
    # E_pi[Q(s, a')] = -(||m - s||^2 + d sigma^2) and A(s, a) = ||m - s||^2 + d sigma^2 - ||a - s||^2
    d, sigma = 3, 0.5
    gen = torch.Generator().manual_seed(0)
    obs = torch.tensor([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    m = torch.tensor([0.2, 0.1, -0.3])
    acts = torch.tensor([[0.5, 0.5, 0.5], [1.0, -1.0, 0.5]])

    def q(o, a):
        return -(a - o).pow(2).sum(-1)

    def sample(o):
        return m + sigma * torch.randn(o.shape[0], d, generator=gen)

    got = ex.critic_advantage(q, sample, obs, acts, n_samples=200_000)
    want = (m - obs).pow(2).sum(-1) + d * sigma**2 - (acts - obs).pow(2).sum(-1)
    torch.testing.assert_close(got, want, atol=0.01, rtol=0)
    # a deterministic policy: exactly Q(s, a) - Q(s, m)
    exact = ex.critic_advantage(q, lambda o: m.expand(o.shape[0], d), obs, acts, n_samples=1)
    torch.testing.assert_close(exact, q(obs, acts) - q(obs, m.expand(2, d)))
    with pytest.raises(ValueError, match="advantage_samples"):
        ex.critic_advantage(q, sample, obs, acts, 0)


def test_snapshot_choice_convergence_and_scratch_baseline():
    returns = [100.0, 300.0, 450.0, 800.0, 1000.0, 990.0]
    assert ss.converged_return(returns) == pytest.approx((800 + 1000 + 990) / 3)
    assert ss.choose_snapshots(returns, 1000.0, (0.2, 0.3, 0.5, 0.8)) == [0, 1, 2, 3]
    assert ss.choose_snapshots([5.0, 5.0], 10.0, (0.5,)) == [0]  # ties: the earliest
    succ = [0, 0, 0, 1, 1, 1]
    assert not ss.has_converged(returns, succ, 0, 0.02)  # fixed budget
    assert ss.has_converged(returns, succ, 1, 0.02)  # 990 <= 1000 * 1.02, and it succeeded
    assert not ss.has_converged(returns, succ, 3, 0.02)  # 1000 improved on 450 by far
    assert not ss.has_converged(returns, [0, 0, 0, 1, 1, 0], 1, 0.02)  # last one failed
    rates = [0, 0, 0, 0.9, 1.0, 0.9]  # success rates of stochastic evaluations
    assert ss.has_converged(returns, rates, 1, 0.02, bar=0.9) and not ss.has_converged(returns, rates, 1, 0.02)
    assert not ss.has_converged(returns, [0, 0, 0, 1, 1, 0.8], 1, 0.02, bar=0.9)
    hist = [
        {"step": s, "return": r, "success": float(s >= 300)} for s, r in zip(range(0, 600, 100), returns, strict=True)
    ]
    assert se.scratch_baseline(hist, 250) == {"return": 450.0, "success": 0.0, "step": 200}
    assert se.scratch_baseline(hist, 10_000)["return"] == 1000.0
    with pytest.raises(ValueError):
        se.scratch_baseline(hist[1:], 50)


def test_branch_points_bracket_the_jump_past_each_target():
    returns = [100.0, 150.0, 400.0, 950.0, 1000.0]  # 400 -> 950 jumps past 80 % of 1000
    trained = [1, 2, 3, 4]
    chosen = ss.choose_snapshots([returns[i] for i in trained], 1000.0, (0.2, 0.4, 0.8))
    chosen = [trained[i] for i in chosen]
    assert chosen == [1, 2, 3]
    # 0.2 is 5 pp off (kept at tol 0.05), 0.4 exact, 0.8 is 15 pp off: branch from 400 towards 950
    assert ss.branch_points(returns, trained, chosen, 1000.0, (0.2, 0.4, 0.8), 0.05) == [None, None, (2, 3)]
    # a tighter tolerance: 0.2 branches from the untrained step-0 evaluation towards the first above 200
    assert ss.branch_points(returns, trained, chosen, 1000.0, (0.2, 0.4, 0.8), 0.01) == [(1, 2), None, (2, 3)]
    assert ss.branch_points(returns, trained, [4], 1000.0, (1.5,), 0.05) == [None]  # never reached


def test_best_window_is_the_highest_mean_success_then_return():
    returns = [100.0, 900.0, 950.0, 940.0, 700.0, 1000.0, 600.0]
    succ = [0.0, 1.0, 0.9, 1.0, 0.2, 1.0, 0.0]
    assert ss.best_window_end(returns, succ, 1, 3) == 3  # 1.0, 0.9, 1.0 beats every later window
    assert ss.best_window_end(returns, succ, 1, 1) == 5  # ties at success 1.0: the higher return
    assert ss.best_window_end(returns, [1.0] * 7, 1, 2) == 3  # success even: 945 beats 850, 825, 800
    assert ss.best_window_end(returns, succ, 4, 3) == 6  # only 4-6 from index 4
    assert ss.best_window_end(returns, succ, 6, 3) == 6  # fewer eligible than a window: the last
    assert ss.best_window_end([5.0, 5.0], [1.0, 1.0], 0, 1) == 1  # exact ties: the latest
    with pytest.raises(ValueError, match="best_window"):
        ss.best_window_end(returns, succ, 1, 0)
    with pytest.raises(ValueError, match="as many"):
        ss.best_window_end(returns, succ[:3], 1, 1)


def test_an_unconverged_run_keeps_its_best_window(tmp_path):
    """A run with a stopping rule it never meets saves the networks of its best evaluation window,
    not its last: the saved actor replays that evaluation's deterministic episode to the bit, the
    converged return is the window's, and every behavior snapshot comes from before it."""
    task = mw.task_vectors(TINY.env_name, TINY.n_tasks, TINY.split_seed)[0]
    sac = dataclasses.replace(
        TINY.sac,
        max_steps=500,
        dense_eval_every=100,
        converge_patience=1,
        converge_min_steps=10**6,
        best_window=1,
        seed=1,
    )
    path = se.train_expert(dataclasses.replace(TINY, sac=sac), 0, task, tmp_path, progress=lambda s: None)
    man, hist = io.read_manifest(path), ex.Expert.load(path).history()
    assert [h["step"] for h in hist] == [0, 100, 200, 300, 400, 500] and not man["converged"]
    best = max(range(1, 6), key=lambda i: (hist[i]["success"], hist[i]["return"], i))  # trained: step > 50
    assert best < 5, "this seed's best evaluation is its last: the test would not tell the rules apart"
    assert man["kept_step"] == hist[best]["step"] and man["steps"] == 500
    assert man["converged_return"] == hist[best]["return"]
    assert all(c["step"] <= hist[best]["step"] for c in man["checkpoints"].values())
    expert = ex.Expert.load(path)
    det, _ = mw.episodes(expert.act, [mw.make_env(TINY.env_name, task, TINY.horizon)])
    assert det[0] == hist[best]["det_return"] != hist[5]["det_return"]


def test_the_retry_rules_and_the_kept_attempt():
    assert ss.needs_retry(0.83, 0.9) and not ss.needs_retry(0.9, 0.9) and not ss.needs_retry(1.0, 0.9)
    assert ss.best_attempt([0.5, 0.9], [1300.0, 1000.0]) == 1  # success first
    assert ss.best_attempt([0.9, 0.9], [1000.0, 1300.0]) == 1  # then return
    assert ss.best_attempt([0.9, 0.9], [1000.0, 1000.0]) == 0  # then the first
    with pytest.raises(ValueError, match="one return per attempt"):
        ss.best_attempt([0.5], [])
    assert SACConfig(retries=-1).problem() == "sac.retries = -1: must be >= 0"
    # attempt 0 is the expert without retries (cached experts stay cached); attempt 1 is the next seed
    with_retry = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, retries=2))
    task = np.zeros(6)
    assert se.expert_digest(with_retry, task) == se.expert_digest(TINY, task)
    seed1 = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, seed=1))
    assert se.expert_digest(with_retry, task, 1) == se.expert_digest(seed1, task) != se.expert_digest(TINY, task)
    assert "retries" not in hash_view(SACConfig, to_dict(SACConfig()))  # 0: no digest changes
    assert mwdata.data_fields(with_retry, mwdata.DATA_FIELDS)["sac"]["retries"] == 2  # datasets: a new one


def test_an_expert_that_misses_is_trained_again_with_the_next_seed(tiny_expert):
    """With ``sac.retries`` an expert whose attempt 0 misses the success bar is trained again from
    scratch with the next seed, attempt 0 coming from the cache; the kept attempt is the better one, a
    second call finds it without training, and SAC from scratch reads attempt 0's run."""
    path, task = tiny_expert
    first = io.read_manifest(path)
    assert first["converged_success"] < TINY.sac.converge_success  # 200 steps: attempt 0 misses
    m = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, retries=1))
    assert se.cached_expert(m, task, path.parent) is None  # attempt 1 is still to train
    lines: list[str] = []
    kept = se.train_expert(m, 0, task, path.parent, progress=lines.append)
    assert "cache hit" in lines[0] and "training again from scratch with seed 1" in lines[1]
    second = io.read_manifest(path.parent / se.expert_digest(m, task, 1))
    assert second["sac"]["seed"] == 1 and second["task_id"] == 0
    assert (second["converged_success"], second["converged_return"]) != (
        first["converged_success"],
        first["converged_return"],
    ), "both seeds gave the same run: the test would not tell which one is kept"
    better = max((first, second), key=lambda e: (e["converged_success"], e["converged_return"]))
    assert io.read_manifest(kept)["hash"] == better["hash"] and f"seed {better['sac']['seed']} of 2" in lines[-1]
    assert se.cached_expert(m, task, path.parent) == kept
    again: list[str] = []
    assert se.train_expert(m, 0, task, path.parent, progress=again.append) == kept
    assert all("cache hit" in s for s in again if "step" in s) and not any("step 100" in s for s in again)
    retry = path.parent / se.expert_digest(m, task, 1)
    assert se.first_attempt(m, {**second, "path": str(retry)}) == path  # the baseline's run is seed 0's
    assert se.first_attempt(m, {**first, "path": str(path)}) == str(path)


def test_learning_rate_falls_linearly_to_its_final_value():
    assert ss.learning_rate_at(1e-3, 0.0, 700, 1000) == 1e-3  # constant by default
    assert ss.learning_rate_at(1e-3, 1e-4, 0, 1000) == 1e-3
    assert ss.learning_rate_at(1e-3, 1e-4, 500, 1000) == pytest.approx(5.5e-4)
    assert ss.learning_rate_at(1e-3, 1e-4, 1000, 1000) == pytest.approx(1e-4)
    assert ss.learning_rate_at(1e-3, 1e-4, 5000, 1000) == pytest.approx(1e-4)  # refinement past the budget
    assert SACConfig(final_learning_rate=2e-3).problem() == (
        "sac.final_learning_rate = 0.002: must be 0 (off) or in (0, sac.learning_rate = 0.001]"
    )
    # left at 0 it is not hashed: the experts trained before the field existed stay cached
    assert "final_learning_rate" not in hash_view(SACConfig, to_dict(SACConfig()))
    assert "final_learning_rate" not in mwdata.data_fields(TINY, mwdata.DATA_FIELDS)["sac"]  # nor a dataset's
    tuned = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, final_learning_rate=1e-4))
    assert mwdata.data_fields(tuned, mwdata.DATA_FIELDS)["sac"]["final_learning_rate"] == 1e-4
    assert se.expert_digest(TINY, np.zeros(6)) != se.expert_digest(
        dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, final_learning_rate=1e-4)), np.zeros(6)
    )


def test_an_expert_trains_at_the_scheduled_learning_rate(tmp_path):
    """SB3's optimizers end at the rate of the last chunk's first step (they are saved with the model)."""
    from stable_baselines3 import SAC

    task = mw.task_vectors(TINY.env_name, TINY.n_tasks, TINY.split_seed)[0]
    sac = dataclasses.replace(TINY.sac, max_steps=300, final_learning_rate=1e-4, refine_every=0)
    path = se.train_expert(dataclasses.replace(TINY, sac=sac), 0, task, tmp_path, progress=lambda s: None)
    model = SAC.load(Path(path) / ex.MODEL_FILE, device="cpu")
    want = ss.learning_rate_at(sac.learning_rate, 1e-4, 200, 300)  # the last chunk: steps 200-300
    for opt in (model.actor.optimizer, model.critic.optimizer):
        assert [g["lr"] for g in opt.param_groups] == [pytest.approx(want)]


def test_each_algorithm_trains_its_own_length_under_the_name_of_the_training_it_gets():
    cfg = preset("laptop")
    at_default = preset("laptop").metaworld.train
    assert "per_algo" not in hash_view(MetaWorldConfig, to_dict(MetaWorldConfig()))  # default: renames no fit
    sets = ["metaworld.per_algo.icpo.max_steps=5000", "metaworld.per_algo.icpo.eval_every=250"]
    own = settings.apply(cfg, [*sets, "metaworld.per_algo.icpo.keep=best"])
    assert own.metaworld.train_of("icpo") == dataclasses.replace(
        at_default, max_steps=5000, eval_every=250, keep="best"
    )
    assert own.metaworld.train_of("dpt") == at_default and own.metaworld.train == at_default
    assert fit_train(own, "metaworld.train", "icpo").max_steps == 5000
    assert fit_train(own, "metaworld.train", "dp2t").max_steps == at_default.max_steps
    shared = override(
        cfg, {"metaworld.train.max_steps": 5000, "metaworld.train.eval_every": 250, "metaworld.train.keep": "best"}
    )

    def name(c, algo):
        return config_hash(one_fit(c, "metaworld.algos", algo).metaworld)

    # the same training set either way is one fit; ICPO's entry leaves DPT's and DP²T's fits as they were
    assert name(own, "icpo") == name(shared, "icpo") != name(cfg, "icpo")
    assert name(own, "dpt") == name(cfg, "dpt") != name(shared, "dpt")
    assert name(own, "dp2t") == name(cfg, "dp2t")
    # the cost estimate reads each algorithm's own length
    steps = {t.algo: t.stages[0].max_steps for t in metaworld_iprl.STUDY.cost(own).trials}
    assert steps == {"dpt": at_default.max_steps, "dp2t": at_default.max_steps, "icpo": 5000}
    bad = override(cfg, {"metaworld.per_algo.dp2t.patience": -1})
    assert bad.metaworld.length_problem() == (
        "metaworld.per_algo.dp2t.patience = -1: must be >= 1, or 0 for metaworld.train's"
    )


def test_evaluation_steps_are_dense_early():
    assert ss.eval_steps(4000, 1000, 500, 2000) == [500, 1000, 1500, 2000, 3000, 4000]
    assert ss.eval_steps(2500, 1000, 500, 0) == [1000, 2000, 2500]  # the budget's end is always evaluated
    assert ss.eval_steps(200, 100, 500, 5000) == [100, 200]  # no dense step inside a short budget
    with pytest.raises(ValueError, match="eval_every"):
        ss.eval_steps(1000, 0, 500, 0)


def test_expected_expert_steps_follow_the_stopping_rule():
    fixed = SACConfig(max_steps=15_000)
    assert estimate.expected_sac_steps(fixed) == 15_000  # no convergence rule: the budget
    conv = SACConfig(max_steps=30_000, converge_patience=3, converge_min_steps=15_000)
    assert estimate.expected_sac_steps(conv) == int(15_000 * estimate.CONVERGED_AFTER)
    assert estimate.expected_sac_steps(dataclasses.replace(conv, max_steps=16_000)) == 16_000  # never above it
    # a retry for the share of runs that miss the bar: laptop's 28 experts, 3 retries of about 20k steps each
    one = estimate.expected_sac_steps(conv)
    p = estimate.MISSED_BAR
    assert estimate.expected_sac_steps(dataclasses.replace(conv, retries=1)) == int(one * (1 + p))
    assert estimate.expected_sac_steps(dataclasses.replace(fixed, retries=2)) == int(15_000 * (1 + p + p * p))


def test_lock_step_episodes_match_one_episode_at_a_time():
    task = mw.task_vectors("reach-v3", 2, 0)[1]
    envs = [mw.make_env("reach-v3", task, 30) for _ in range(3)]
    push = np.array([[0.5, -0.2, 0.3, 0.0]] * 3, dtype=np.float32)  # the same action every step
    returns, success = mw.episodes(lambda o: push[: len(o)], envs)
    alone, _ = mw.episodes(lambda o: push[:1], envs[:1])
    assert returns.shape == success.shape == (3,) and np.allclose(returns, alone[0])
    assert 0 < returns[0] <= 30 * 10  # reach-v3 rewards lie in [0, 10]


def test_reused_environments_replay_a_new_ones_episodes_to_the_bit(monkeypatch):
    """take_envs hands out environments an earlier caller gave back, set to another task and goal
    visibility: their episodes equal those of new environments exactly; the pool keeps POOL_LIMIT."""
    monkeypatch.setattr(mw, "_POOL", {})
    tasks = mw.task_vectors("reach-v3", 3, 0)
    acts = np.random.default_rng(0).uniform(-1, 1, (40, 2, 4)).astype(np.float32)

    def rollout(envs):
        obs, out = np.stack([e.reset(seed=0)[0] for e in envs]), []
        for a in acts:
            steps = [e.step(a[i]) for i, e in enumerate(envs)]
            obs = np.stack([s[0] for s in steps])
            out.append(np.concatenate([obs, [[s[1]] for s in steps]], 1))
        return np.stack(out)

    used = mw.take_envs("reach-v3", [tasks[0], tasks[1]], 40, goal_visible=False)
    rollout(used)
    mw.give_back(used)
    again = mw.take_envs("reach-v3", [tasks[2], tasks[0]], 40, goal_visible=True)
    assert {id(e.unwrapped) for e in again} == {id(e.unwrapped) for e in used}  # reused, not rebuilt
    fresh = [mw.make_env("reach-v3", t, 40, goal_visible=True) for t in (tasks[2], tasks[0])]
    assert np.array_equal(rollout(again), rollout(fresh))
    assert not np.array_equal(rollout(again)[:, :, 36:39], 0 * rollout(again)[:, :, 36:39])  # the goal shows
    mw.give_back(again)
    monkeypatch.setattr(mw, "POOL_LIMIT", 1)
    mw.give_back(fresh)  # one more fits nowhere: closed, not kept
    assert len(next(iter(mw._POOL.values()))) == 2


def test_gaussian_dpt_loss_closed_form():
    mean = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    target = torch.tensor([[[1.0, 0.0], [1.0, -1.0]]])
    # squared distances 1 and 4, mean 2.5, divided by 2 gamma = 0.5
    assert dpt_gaussian_loss(mean, target, 0.25).item() == pytest.approx(5.0)
    with pytest.raises(ValueError):
        dpt_gaussian_loss(mean, target[:, :1], 0.25)


def test_policy_sees_only_the_hand():
    mask = mw.policy_obs_mask(39, "proprio")
    assert mask.sum() == 8 and mask[list(mw.PROPRIO)].all() and not mask[36:].any()  # no goal, no object
    pol = metaworld_iprl.build_policy(dataclasses.replace(TINY, model=ModelConfig(1, 2, 16)), "icpo", 39, 4)
    obs = torch.randn(2, 39)
    moved = obs.clone()
    moved[:, 4:18] += 5.0  # another object position
    torch.testing.assert_close(pol.features(obs), pol.features(moved))
    goal_moved = obs.clone()
    goal_moved[:, list(mw.GOAL)] += 1.0
    torch.testing.assert_close(pol.features(obs), pol.features(goal_moved))  # the goal is hidden
    assert mw.policy_obs_mask(39, "all")[list(mw.GOAL)].sum() == 0 and mw.policy_obs_mask(39, "all").sum() == 36
    seeing = dataclasses.replace(TINY, model=ModelConfig(1, 2, 16), policy_obs="goal_visible")
    pol = metaworld_iprl.build_policy(seeing, "icpo", 39, 4)
    assert not torch.allclose(pol.features(obs), pol.features(goal_moved))  # the ablation reads it
    with pytest.raises(ValueError, match="policy_obs"):
        mw.policy_obs_mask(39, "goal")


def test_gaussian_policy_cache_matches_full_pass():
    torch.manual_seed(0)
    pol = GaussianPolicy("iprl", 5, 2, 6, ModelConfig(n_layer=2, n_head=2, n_embd=16)).eval()
    pol.set_normalisation(torch.randn(10, 6, 5) * 3 + 1)
    b, h = 3, 6
    obs, nxt = torch.randn(b, h, 5), torch.randn(b, h, 5)
    tok = pol.context_tokens(obs, nxt, first=torch.rand(b, h, 2), second=torch.rand(b, h, 2), label=torch.ones(b, h))
    q = torch.randn(b, 1, 5)
    full = pol(tok, q, tfm.full_visible(1, h))
    cached = pol.mean_cached(pol.encode_context(tok), q)
    torch.testing.assert_close(full, cached, atol=1e-5, rtol=1e-5)
    assert full.abs().max() <= 1.0


# -------------------------------------------------------------------------------- a real expert
def test_expert_files_cache_and_labels(tiny_expert, tmp_path):
    path, task = tiny_expert
    manifest = io.read_manifest(path)
    assert manifest["steps"] == 200 and set(manifest["checkpoints"]) == {"0.2", "0.3", "0.4", "0.5", "0.8"}
    # behavior snapshots are trained policies (after SAC's first update at learning_starts = 50)
    assert all(c["step"] > TINY.sac.learning_starts for c in manifest["checkpoints"].values())
    ck = manifest["checkpoints"]["0.2"]
    assert ck["fraction"] == pytest.approx(ck["return"] / manifest["converged_return"])
    hist = ex.Expert.load(path).history()
    assert [h["step"] for h in hist] == [0, 100, 200] and {"det_return", "det_success"} <= set(hist[0])
    assert not list(path.parent.glob(".tmp-*"))  # nothing half-written left behind
    lines = []
    again = se.train_expert(TINY, 0, task, path.parent, progress=lines.append)
    assert again == path and lines and "cache hit" in lines[0]
    other = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, learning_rate=3e-4))
    assert se.expert_digest(other, task) != se.expert_digest(TINY, task)  # settings are in the key

    expert = ex.Expert.load(path)
    obs = np.stack([mw.make_env("reach-v3", task, 5).reset(seed=0)[0]] * 4).astype(np.float32)
    assert expert.sample(0.2, obs).shape == (4, 4) and np.abs(expert.sample(0.8, obs)).max() <= 1.0
    acts = expert.act(obs)
    np.testing.assert_allclose(acts, expert.act(obs))  # the expert's labels are deterministic
    adv = expert.advantage(obs, acts, 8)
    assert adv.shape == (4,) and np.isfinite(adv).all()
    with pytest.raises(KeyError, match="0.9"):
        expert.sample(0.9, obs)


def test_refined_snapshots_leave_the_converged_expert_unchanged(tiny_expert, tmp_path):
    """Branching for closer snapshots restores the converged networks before saving: the saved model
    and training curve are those of a run without refinement, and branched snapshots say so."""
    path, task = tiny_expert
    sac = dataclasses.replace(TINY.sac, refine_tol=0.0)  # branch wherever a target was not hit exactly
    refined = se.train_expert(dataclasses.replace(TINY, sac=sac), 0, task, tmp_path / "a", progress=lambda s: None)
    plain_cfg = dataclasses.replace(TINY, sac=dataclasses.replace(sac, refine_every=0))
    plain = se.train_expert(plain_cfg, 0, task, tmp_path / "b", progress=lambda s: None)
    a, b = ex.Expert.load(refined), ex.Expert.load(plain)
    timeless = lambda e: [{k: v for k, v in h.items() if k != "seconds"} for h in e.history()]  # noqa: E731
    assert timeless(a) == timeless(b)
    for x, y in zip(a.model.policy.state_dict().values(), b.model.policy.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    ca, cb = io.read_manifest(refined)["checkpoints"], io.read_manifest(plain)["checkpoints"]
    branched = [f for f, c in ca.items() if c["branched_from"] is not None]
    assert branched and all(c["branched_from"] is None for c in cb.values())
    ref = io.read_manifest(refined)["converged_return"]
    for f in branched:  # at least as close to its target as the plain run's pick, and a trained policy
        assert abs(ca[f]["return"] - float(f) * ref) <= abs(cb[f]["return"] - float(f) * ref) + 1e-9
        assert ca[f]["step"] > TINY.sac.learning_starts and ca[f]["step"] > ca[f]["branched_from"]


@pytest.mark.parametrize("split", ["test", "val_eval"])
def test_context_rows_follow_the_preferred_action(tiny_expert, split):
    path, task = tiny_expert
    shard = mwdata.MWShard(split, 0, "high", (0.8, 0.8), 3, (0, 1))
    tab = mwdata.shard_table(shard, TINY, str(path), task, chunk=2)
    assert tab.num_rows == 3 and tab.drop_columns(["clean_label"]).schema == mwdata.mw_schema(20, 4, 39, 4)
    assert tab.schema.field("clean_label").type.list_size == 20  # the noiseless label, beside the teacher's
    cols = {n: np.array(tab.column(n).to_pylist()) for n in ("action_a", "action_b", "label", "action", "reward")}
    first_wins = cols["label"][..., None] == 1
    np.testing.assert_allclose(cols["action"], np.where(first_wins, cols["action_a"], cols["action_b"]))
    np.testing.assert_allclose(np.array(tab.column("context_return").to_pylist()), cols["reward"].sum(1), rtol=1e-5)
    assert np.isfinite(np.array(tab.column("behavior_return").to_pylist())).all()  # deployment rows carry it
    again = mwdata.shard_table(shard, TINY, str(path), task, chunk=2)
    assert again.equals(tab)  # deterministic given the shard's seed


def test_label_quality_replays_the_context_and_branches(tiny_expert):
    path, task = tiny_expert
    tab = mwdata.shard_table(mwdata.MWShard("val", 0, "mixed", (0.2, 0.8), 1, (0, 3)), TINY, str(path), task)
    row = {n: np.asarray(tab.column(n).to_pylist()[0], np.float32) for n in ("obs", "action", "action_a", "action_b")}
    expert = ex.Expert.load(path)
    disc, plain, err = mw_labels.branch_returns(expert, TINY.env_name, task, TINY.horizon, row, [0, 7, 19], 0.99)
    assert disc.shape == plain.shape == (3, 2) and err < 1e-4  # the replay rebuilt the recorded states
    assert (plain >= disc - 1e-9).all() and np.all(plain[2] <= 10.0)  # one step left at t = 19: one reward
    same = dict(row, action_b=row["action_a"])
    d2, p2, _ = mw_labels.branch_returns(expert, TINY.env_name, task, TINY.horizon, same, [7], 0.99)
    np.testing.assert_allclose([p2[0, 0], p2[0, 1]], plain[1, 0], rtol=1e-6)  # deterministic branches


def test_label_agreement_closed_form():
    returns = np.array([[10.0, 5.0], [1.0, 4.0], [3.0, 3.5], [7.0, 0.0]])  # diffs +5, -3, -0.5 (a tie), +7
    got = mw_labels.agreement(np.array([1, 1, 0, 0]), returns, tie=1.0)
    assert got["ties"] == 0.25 and got["agreement"] == pytest.approx(1 / 3)  # right on the first pair only
    assert got["mean_abs_difference"] == pytest.approx(15.5 / 4)


def test_nearer_expert_agreement_closed_form():
    star = np.zeros((4, 2))
    first = np.array([[0.1, 0.0], [1.0, 0.0], [0.0, 0.5], [2.0, 0.0]])  # distances 0.1, 1, 0.5, 2
    second = np.array([[0.5, 0.0], [0.0, 0.2], [0.0, 0.4], [0.0, 0.3]])  # 0.5, 0.2, 0.4, 0.3
    # the first is nearer only on pair 0; the labels pick the nearer on pairs 0, 1 and 3
    got = mw_labels.nearer_expert(np.array([1, 0, 1, 0]), first, second, star)
    assert got["pairs"] == 4 and got["agreement"] == pytest.approx(0.75)
    # margins 0.4, 0.8, 0.1, 1.7: the wider half (>= the median 0.6) is pairs 1 and 3, both right
    assert got["agreement_wide"] == pytest.approx(1.0)


def test_action_agreement_closed_form():
    mean = np.array([[0.6, 0.8], [0.0, 0.5]])  # lengths 1 and 0.5
    expert = np.array([[1.2, 1.6], [0.5, 0.0]])  # lengths 2 and 0.5; cosines 1 and 0
    got = metaworld_deploy.action_agreement(mean, expert)
    assert got["arm_norm"] == pytest.approx(0.75) and got["expert_arm_norm"] == pytest.approx(1.25)
    assert got["arm_cosine"] == pytest.approx(0.5)


def test_action_agreement_reads_the_arm_not_the_gripper():
    # same xyz, opposite gripper commands: a full-vector cosine would be 1 / sqrt(10), about 0.32, and the
    # lengths sqrt(2) and sqrt(5)
    mean, expert = np.array([[1.0, 0.0, 0.0, 1.0]]), np.array([[2.0, 0.0, 0.0, -1.0]])
    got = metaworld_deploy.action_agreement(mean, expert)
    assert got["arm_cosine"] == pytest.approx(1.0)
    assert got["arm_norm"] == pytest.approx(1.0) and got["expert_arm_norm"] == pytest.approx(2.0)


def test_action_gain_scales_then_clips_to_the_box():
    act = np.array([[0.2, -0.4, 0.7, -0.9]])
    np.testing.assert_allclose(metaworld_deploy.with_gain(act, 2.0), [[0.4, -0.8, 1.0, -1.0]])
    assert metaworld_deploy.with_gain(act, 1.0) is act  # the default leaves the policy's actions alone


def test_icpo_gaussian_objective_prefers_the_preferred_action():
    """One gradient step of eq. 11 moves the policy's mean towards the preferred action."""
    torch.manual_seed(0)
    m = dataclasses.replace(TINY, model=ModelConfig(n_layer=1, n_head=2, n_embd=16), policy_obs="goal_visible")
    pol = metaworld_iprl.build_policy(m, "icpo", 3, 2)
    b, h = 8, 5
    pos, neg = torch.full((b, h, 2), 0.5), torch.full((b, h, 2), -0.5)
    batch = mwdata.MWBatch(
        torch.randn(b, h, 3), torch.randn(b, h, 3), pos, neg, torch.ones(b, h), pos, torch.zeros(b, h),
        torch.randn(b, 2, 3), torch.zeros(b, 2, 2),
    )  # fmt: skip
    opt = torch.optim.SGD(pol.parameters(), lr=0.5)
    before = losses.gaussian(pol, pol, batch, "icpo", m.train, m.gamma)
    before.backward()
    opt.step()
    after = losses.gaussian(pol, pol, batch, "icpo", m.train, m.gamma)
    assert after < before
    fields = zip(batch._fields, batch, strict=True)
    swapped = mwdata.MWBatch(*(torch.zeros(b, h) if f == "label" else x for f, x in fields))
    # the same pair with the other action preferred
    assert losses.gaussian(pol, pol, swapped, "icpo", m.train, m.gamma) > after


# -------------------------------------------------------------------------------------- Ray actors
@pytest.mark.slow
def test_expert_actors_cache_and_retry_a_killed_actor(ray_local, tmp_path):
    tasks = mw.task_vectors(TINY.env_name, TINY.n_tasks, TINY.split_seed)[:2]
    lines: list[str] = []
    paths = experts.train_experts(TINY, tasks, tmp_path, lines.append)
    assert sorted(paths) == [0, 1] and all(
        io.is_complete(io.final_dir(tmp_path, os.path.basename(p))) for p in paths.values()
    )
    lines.clear()
    assert experts.train_experts(TINY, tasks, tmp_path, lines.append) == paths
    assert lines == ["experts: 2 cached, 0 to train under " + str(tmp_path)]  # a rerun trains nothing

    # kill the actor's process mid-training: Ray restarts it and retries the task
    slow = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, max_steps=600, eval_every=200))
    actor = experts.ExpertActor.remote()  # type: ignore[attr-defined]
    pid = ray.get(actor.__ray_call__.remote(lambda self: os.getpid()))
    ref = actor.train.remote(dataclasses.asdict(slow), 2, [float(x) for x in tasks[1]], str(tmp_path / "retry"))
    time.sleep(4)
    os.kill(pid, 9)
    task_id, path = ray.get(ref, timeout=300)
    assert task_id == 2 and io.read_manifest(Path(path))["steps"] == 600
    assert not list((tmp_path / "retry").glob(".tmp-*"))
    ray.kill(actor)


def test_an_experts_line_says_when_its_stopping_rule_was_not_met():
    e = {"steps": 30000, "train_seconds": 433.0, "converged_return": 1243.16, "converged_success": 0.5333}
    rule = {**e, "sac": {"converge_patience": 3}}
    # task 20 of 2026-12-21's decaying-rate run: its best window ended at its last step
    assert experts.done_line({**rule, "converged": False, "kept_step": 30000}) == (
        "30000 steps in 433s, not converged, kept step 30000, converged return 1243.2, success 0.53"
    )
    assert "not converged, kept step 12000," in experts.done_line({**rule, "converged": False, "kept_step": 12000})
    assert "not converged" not in experts.done_line({**rule, "converged": True, "kept_step": 30000})
    fixed = {**e, "sac": {"converge_patience": 0}, "converged": False, "kept_step": 30000}  # a fixed budget
    assert "not converged" not in experts.done_line(fixed)


def test_presets_budget_sac_scratch_within_the_expert_run():
    for name in ("smoke", "laptop", "paper"):
        m = preset(name).metaworld
        assert m.sac_scratch_episodes * m.horizon <= m.sac.max_steps
        assert set(m.pair_fractions) | set(m.quality_fractions) <= set(m.checkpoint_fractions)


@pytest.mark.slow
def test_train_experts_job_reports_its_experts(tmp_path):
    """``jobs/train_experts.py`` as the README runs it (smoke preset, one task): it trains the expert,
    then prints its row with both success rates and the snapshots' measured fractions. The expert carries
    its own task id, not its position in ``--tasks`` (the sweep reads experts by their manifest's id)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "jobs" / "train_experts.py"), "--preset", "smoke", "--tasks", "1"]
    out = subprocess.run(
        [*cmd, "--storage", str(tmp_path), "--num-cpus", "1", "--episodes", "2"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    (row,) = [line for line in out.stdout.splitlines() if line.startswith("| 1 |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "300" and len(cells) == 8 and cells[7].count("@") == 3
    (manifest,) = (tmp_path / "experts").glob("*/manifest.json")
    assert json.loads(manifest.read_text())["task_id"] == 1
    bad = subprocess.run(
        [*cmd, "--storage", str(tmp_path / "bad"), "--set", "metaworld.sac.final_learning_rate=5e-3"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert bad.returncode == 2 and "metaworld.sac.final_learning_rate = 0.005" in bad.stderr
    assert not (tmp_path / "bad").exists()  # refused before Ray starts or anything is written


def test_closed_loop_closed_form():
    mean = np.array([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0], [0.0, 0.5]]])
    expert = np.array([[[2.0, 0.0], [0.0, -1.0]], [[1.0, 1.0], [1.0, 0.0]]])  # cosines 1, -1 and 1, 0
    distance = np.array([[0.3, 0.1], [0.02, 0.04]])  # episode 1 came within 2 cm, then drifted to 4
    e = metaworld_deploy.Episodes(np.zeros(2), np.zeros(2), np.zeros((2, 2, 39)), mean, distance)
    got = metaworld_deploy.closed_loop_by_quality(e, expert, np.array(["low", "high"]))
    assert got["visited_arm_cosine"] == pytest.approx(0.25)
    assert got["final_distance"] == pytest.approx(0.07) and got["min_distance"] == pytest.approx(0.06)
    # nearest at steps 1 and 0: the approach is both steps of episode 0 (cosines 1, -1), step 0 of episode 1
    assert got["nearest_step"] == pytest.approx(0.5) and got["approach_arm_cosine"] == pytest.approx(0.5)
    assert got["time_in_radius"] == pytest.approx(0.5)  # 0.02 and 0.04 are within 0.05
    assert got["visited_arm_cosine.low"] == pytest.approx(0.0) and got["visited_arm_cosine.high"] == pytest.approx(0.5)
    assert got["min_distance.high"] == pytest.approx(0.02) and got["final_distance.low"] == pytest.approx(0.1)


def test_closed_loop_reads_the_arm_not_the_gripper():
    mean, expert = np.array([[[1.0, 0.0, 0.0, 1.0]]]), np.array([[[0.5, 0.0, 0.0, -1.0]]])
    e = metaworld_deploy.Episodes(np.zeros(1), np.zeros(1), np.zeros((1, 1, 39)), mean, np.array([[0.2]]))
    assert metaworld_deploy.closed_loop(e, expert)["visited_arm_cosine"] == pytest.approx(1.0)


class _Homing:
    """A stand-in policy for the deployment loop: its mean action moves the hand toward the goal it sees
    (the observation's goal entries), with a gripper command the loop must record but reach ignores."""

    def eval(self) -> None:
        pass

    def encode_context(self, tokens: torch.Tensor) -> torch.Tensor:
        return tokens

    def mean_cached(self, cache: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        step = (obs[..., list(mw.GOAL)] - obs[..., :3]) * 20.0
        return torch.cat([step.clamp(-1, 1), torch.full_like(step[..., :1], 0.3)], dim=-1)


def test_deployment_episodes_record_each_action_at_the_state_it_was_taken_in():
    m = dataclasses.replace(preset("smoke").metaworld, horizon=12)
    tasks = mw.task_vectors("reach-v3", 2, 0)
    e = metaworld_deploy.episodes(_Homing(), lambda ids: torch.zeros(len(ids), 1), 2, tasks, m, chunk=1)
    assert e.obs.shape == (2, 12, 39) and e.mean.shape == (2, 12, 4) and e.distance.shape == (2, 12)
    # replaying the recorded actions from the reset: each step starts where the record says it did, and
    # its distance is the one after that step
    for i in range(2):
        env = mw.make_env("reach-v3", tasks[i], 12, goal_visible=True)
        obs, total = env.reset(seed=0)[0], 0.0
        for t in range(12):
            assert np.allclose(e.obs[i, t], obs, atol=1e-5)
            obs, reward, *_ = env.step(e.mean[i, t])
            total += reward
            assert mw.goal_distance(env) == pytest.approx(e.distance[i, t])
        assert e.returns[i] == pytest.approx(total, rel=1e-4)
        env.close()
    assert e.distance[:, -1].max() < e.distance[:, 0].min()  # the homing policy closes in
    expert = _Homing().mean_cached(None, torch.from_numpy(e.obs)).numpy()  # type: ignore[arg-type]
    expert[..., 3] = -1.0  # the opposite gripper command: the figures must not see it
    got = metaworld_deploy.closed_loop(e, expert)
    assert got["visited_arm_cosine"] == pytest.approx(1.0) and got["approach_arm_cosine"] == pytest.approx(1.0)
    assert got["min_distance"] == pytest.approx(e.distance.min(-1).mean())


def test_goal_distance_is_what_reach_scores():
    task = mw.task_vectors("reach-v3", 1, 0)[0]
    env = mw.make_env("reach-v3", task, 150, goal_visible=True)
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([0.5, 0.5, 0.2, 0.0], dtype=np.float32))
        assert mw.goal_distance(env) == pytest.approx(info["obj_to_target"])
        assert info["success"] == float(mw.goal_distance(env) <= 0.05)
    env.close()


def test_closed_loop_needs_the_datasets_experts(tmp_path):
    """A dataset whose experts are not in this storage (a brought one) gives no expert actions, so its
    evaluations carry the query-state figures only (docs/architecture.md)."""
    from icprl.store import schema
    from icprl.studies.metaworld_iprl import visited_expert_actions

    data = tmp_path / "datasets" / "d"
    data.mkdir(parents=True)
    (data / "manifest.json").write_text(json.dumps({"schema_version": schema.SCHEMA_VERSION, "experts": {"3": "gone"}}))
    cfg = dataclasses.replace(preset("smoke"), storage=str(tmp_path))
    obs = np.zeros((2, 5, 39), np.float32)
    assert visited_expert_actions(cfg, str(data), np.array([3, 3]), obs) is None
    (data / "manifest.json").write_text(json.dumps({"schema_version": schema.SCHEMA_VERSION}))
    assert visited_expert_actions(cfg, str(data), np.array([3, 3]), obs) is None
