"""Online DarkRoom deployment (#20): the context it builds, each query strategy's pair, the budget."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icprl.config import ModelConfig
from icprl.deploy.online import STRATEGIES, Budget, deploy_online, propose
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.tasks import teachers

RIGHT, UP = 0, 2  # DarkRoom actions: (+1, 0) and (0, +1)


def fixed_policy(kind: str = "iprl", bias=(2.0, 0.0, 1.0, 0.0, 0.0), horizon: int = 3) -> DiscretePolicy:
    """A real policy whose logits are ``bias`` whatever it sees: its action head's weights are zero."""
    torch.manual_seed(0)
    p = DiscretePolicy(PolicySpec(kind, 3, 5, horizon), ModelConfig(n_layer=1, n_head=1, n_embd=8))
    with torch.no_grad():
        p.head.weight.zero_()
        p.head.bias.copy_(torch.tensor(bias))
    return p


def test_one_task_two_episodes_build_the_hand_built_context():
    """Goal (2, 0) on a 3 x 3 grid from the origin, H = 3, top2 asks (right, up) at every step; a noiseless
    teacher prefers right twice (up moves away), then right again at the goal (it stays, up leaves): each
    episode returns 2, and the window (H = 3 steps) holds the second episode's steps."""
    exact = teachers.parse("stochastic(inf)")
    res = deploy_online(fixed_policy(), np.array([[2, 0]]), 2, "origin", "top2", Budget(), exact, seed=0)
    ctx = res.context
    assert ctx.obs[0].tolist() == [[0, 0], [1, 0], [2, 0]]
    assert ctx.next_obs[0].tolist() == [[1, 0], [2, 0], [2, 0]]
    assert ctx.action_a[0].tolist() == [RIGHT] * 3 and ctx.action_b[0].tolist() == [UP] * 3
    assert ctx.label[0].tolist() == [1.0, 1.0, 1.0]
    assert res.steered.tolist() == [[2.0, 2.0]] and res.evaluation.tolist() == [[2.0, 2.0]]
    assert res.queries.tolist() == [3, 6]


def test_the_budget_is_respected_and_unasked_steps_add_nothing():
    exact = teachers.parse("stochastic(inf)")
    goals = np.array([[2, 0], [0, 2]])
    one = deploy_online(fixed_policy(), goals, 2, "origin", "top2", Budget(per_episode=1), exact)
    assert one.queries.tolist() == [1, 2] and one.context.obs.shape[:2] == (2, 2)
    assert one.context.obs[:, :, :].tolist() == [[[0, 0], [0, 0]], [[0, 0], [0, 0]]]  # each episode's first step
    total = deploy_online(fixed_policy(), goals, 3, "origin", "top2", Budget(per_episode=2, total=3), exact)
    assert total.queries.tolist() == [2, 3, 3] and total.context.obs.shape[1] == 3
    none = deploy_online(fixed_policy(), goals, 2, "origin", "top2", Budget(total=0), exact)
    assert none.queries.tolist() == [0, 0] and none.context.obs.shape[1] == 0
    assert none.steered[0].tolist() == [2.0, 2.0] and none.steered[1].tolist() == [0.0, 0.0]  # greedy: right
    with pytest.raises(ValueError, match="per_episode"):
        Budget(per_episode=-1)


def test_the_window_slides_over_the_last_max_context_steps():
    """Three episodes of H = 3 with a 3-step window: the context is the last episode's steps only."""
    res = deploy_online(fixed_policy(), np.array([[2, 0]]), 3, "origin", "sample2", Budget(), seed=1)
    assert res.context.obs.shape[1] == 3 and res.context.obs[0, 0].tolist() == [0, 0]
    assert res.queries.tolist() == [3, 6, 9]


def test_a_dpt_policy_sees_its_own_rewards_and_asks_nothing():
    res = deploy_online(fixed_policy("dpt", bias=(50.0, 0, 0, 0, 0)), np.array([[2, 0]]), 2, "origin", seed=0)
    assert res.context.reward[0].tolist() == [0.0, 1.0, 1.0] and res.context.action[0].tolist() == [RIGHT] * 3
    assert res.queries.tolist() == [0, 0] and res.context.label is None


def test_each_strategy_proposes_its_pair_on_hand_set_logits():
    gen = torch.Generator().manual_seed(0)
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.1, 0.06, 0.04]])).repeat(20_000, 1)
    a, b = propose(logits[:1], "top2", gen)
    assert (a.item(), b.item()) == (0, 1)
    a, b = propose(logits, "sample2", gen)
    assert bool((a != b).all())
    assert abs((a == 0).float().mean().item() - 0.5) < 0.02  # the first draw is the policy's
    assert abs(((a == 0) & (b == 1)).float().mean().item() - 0.5 * 0.3 / 0.5) < 0.02  # the second without a
    a, b = propose(logits, "policy_vs_uniform", gen)
    assert bool((a != b).all()) and abs((a == 1).float().mean().item() - 0.3) < 0.02
    assert abs(((a == 0) & (b == 4)).float().mean().item() - 0.5 / 4) < 0.02  # the other one uniform
    boot = torch.zeros(8, 1, 5)
    boot[:5, 0, 3], boot[5:, 0, 1], boot[:, 0, 2] = 3.0, 3.0, 1.0  # 5 halves say 3, 3 say 1
    assert [x.item() for x in propose(logits[:1], "context_bootstrap", gen, boot)] == [3, 1]
    boot[5:, 0, 1], boot[5:, 0, 3] = 0.0, 3.0  # all agree on 3: the runner-up by mean probability
    assert [x.item() for x in propose(logits[:1], "context_bootstrap", gen, boot)] == [3, 2]
    with pytest.raises(ValueError, match="query strategy 'best2'"):
        propose(logits, "best2", gen)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_runs_batched_with_a_noisy_teacher(strategy):
    goals = np.array([[2, 0], [0, 2], [1, 1], [2, 2]])
    res = deploy_online(fixed_policy(horizon=4), goals, 3, "random", strategy, Budget(per_episode=3), seed=2)
    assert res.steered.shape == res.evaluation.shape == (4, 3) and res.queries.tolist() == [3, 6, 9]
    assert np.isfinite(res.evaluation).all() and res.context.obs.shape[:2] == (4, 4)
    again = deploy_online(fixed_policy(horizon=4), goals, 3, "random", strategy, Budget(per_episode=3), seed=2)
    assert np.array_equal(res.steered, again.steered) and torch.equal(res.context.label, again.context.label)


def test_the_online_settings_are_checked_by_field_and_leave_the_fits_names_alone():
    import dataclasses

    from icprl import studies
    from icprl.config import config_hash, fit_config, preset, to_dict
    from icprl.runtime.trials import deployment_key

    cfg = preset("smoke")
    study = studies.get("darkroom_iprl_online")
    assert study.check_config(cfg) is None
    bad = dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, query="best2"))
    assert "online.query = 'best2'" in study.check_config(bad)
    assert "online.query_budget = -3" in study.check_config(
        dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, query_budget=-3))
    )
    # the fits are darkroom_iprl's, whatever the online settings; their evaluations are not
    top2 = dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, query="top2"))
    assert config_hash(fit_config(top2)) == config_hash(fit_config(cfg))
    assert study.trials(top2, None).names == studies.get("darkroom_iprl").trials(cfg, None).names
    keys = {deployment_key(s, "ds", to_dict(c)) for s, c in (("darkroom_iprl", cfg), ("darkroom_iprl_online", cfg),
                                                              ("darkroom_iprl_online", top2))}  # fmt: skip
    assert len(keys) == 3
    icpo_only = dataclasses.replace(cfg, algos=("icpo",), seeds=(0, 1))  # what else the sweep runs: same key
    same = deployment_key("darkroom_iprl", "ds", to_dict(icpo_only))
    assert same == deployment_key("darkroom_iprl", "ds", to_dict(cfg))


def test_an_ablation_of_fewer_algorithms_or_seeds_shares_the_default_fits(tmp_path):
    import json

    from icprl import studies
    from icprl.app import cli
    from icprl.config import override, preset

    study, cfg = studies.get("darkroom_iprl"), override(preset("smoke"), {"seeds": [0, 1]})
    names = study.trials(cfg, None).names
    fewer = study.trials(override(cfg, {"algos": ["icpo"], "seeds": [1]}), None).names
    assert fewer == {("icpo", 1): names[("icpo", 1)]}
    lam = study.trials(override(cfg, {"algos": ["icpo"], "train.lam": 0.5}), None).names
    assert lam[("icpo", 0)] != names[("icpo", 0)]  # what the fit learns from still names it
    share = study.trials(override(cfg, {"algos": ["icpo"], "data.online_share": 0.5}), None).names
    assert share[("icpo", 0)] != names[("icpo", 0)]
    # a setting added later (data.online_share) names nothing at its default: an old record's config, which
    # lacks it, has today's deployment key, so --resume still reuses the record
    from icprl.config import to_dict
    from icprl.runtime.trials import deployment_key

    old = to_dict(cfg)
    del old["data"]["online_share"]
    assert deployment_key("darkroom_iprl", "ds", old) == deployment_key("darkroom_iprl", "ds", to_dict(cfg))
    # the plan counts them once, and the cost model charges the ablation its deployments only
    space = tmp_path / "space.json"
    grid = {"q": {"algo": ["icpo"], "online.query": ["sample2", "top2"]}}
    axes = {"algo": ["dpt", "dp2t", "icpo"], "seed": "preset"}
    space.write_text(json.dumps({"study": "darkroom_iprl_online", "axes": axes, "ablations": grid}))
    both = "darkroom_iprl,darkroom_iprl_online"
    plan = cli.build(["--preset", "smoke", "--seeds", "2", "--studies", both, "--space", str(space), "--ablation", "q"])
    assert [v.cfg.algos for v in plan.variants] == [("dpt", "dp2t", "icpo"), ("icpo",), ("icpo",)]
    assert plan.n_trials == 6 and [len(c.trials) for c in cli.costs(plan)] == [6, 0, 0]


def test_eval_split_validation_is_a_deployment_setting_the_studies_check():
    import dataclasses

    from icprl import studies
    from icprl.app import cli
    from icprl.config import override, preset, to_dict
    from icprl.runtime.trials import deployment_key

    plan = cli.build(["--preset", "smoke", "--studies", "darkroom_iprl_online", "--eval-split", "validation"])
    cfg = plan.variants[0].cfg
    assert cfg.eval.split == "val" and cli.check(cfg, "darkroom_iprl_online") is None
    test = preset("smoke")
    study = studies.get("darkroom_iprl_online")
    assert study.trials(cfg, None).names == study.trials(test, None).names  # the same fits
    assert deployment_key(study.name, "ds", to_dict(cfg)) != deployment_key(study.name, "ds", to_dict(test))
    assert cli.check(cfg, "darkroom_tprl") is None  # its validation pairs (the fits' own validation tasks)
    err = cli.check(dataclasses.replace(test, eval=dataclasses.replace(test.eval, split="val")), "dueling_bandit")
    assert err.startswith("eval.split = 'val': dueling_bandit deploys on 'test' only")
    with pytest.raises(ValueError, match="eval.split"):
        override(test, {"eval.split": 3})


def test_bandit_online_builds_its_own_context_of_the_pairs_it_chose():
    from icprl.deploy.bandit import dts_online_regret, online_regret
    from icprl.models.bandit import BanditPolicy
    from icprl.models.transformer import full_visible
    from icprl.tasks import dueling_bandit as db

    torch.manual_seed(0)
    policy = BanditPolicy(4, 6, ModelConfig(n_layer=1, n_head=1, n_embd=8)).eval()
    rng = np.random.default_rng(0)
    thetas, phi = rng.normal(size=(3, 2)), rng.normal(size=(4, 2))
    r = db.arm_rewards(thetas, phi)
    best = teachers.parse("stochastic(inf)")
    res = online_regret(policy, thetas, phi, "top2", best, seed=1)
    assert res.regret.shape == res.first.shape == (3, 6)
    rows = np.arange(3)[:, None]
    np.testing.assert_array_equal(res.label, teachers.clean_labels(r[rows, res.first], r[rows, res.second]))
    np.testing.assert_allclose(res.regret, db.weak_regret(r, res.first, res.second))
    f, s, y = (torch.as_tensor(x) for x in (res.first, res.second, res.label))
    for h in range(6):  # each pair is the top two of T(a | the pairs chosen before it)
        with torch.no_grad():
            logits = policy(policy.context_tokens(f[:, :h], s[:, :h], y[:, :h]), full_visible(1, h))[:, 0]
        top = torch.topk(logits, 2, -1).indices.numpy()
        np.testing.assert_array_equal(np.stack([res.first[:, h], res.second[:, h]], 1), top)
    for strategy in STRATEGIES:
        again = online_regret(policy, thetas, phi, strategy, teachers.PAPER, seed=2)
        assert (again.first != again.second).all()
        np.testing.assert_array_equal(again.first, online_regret(policy, thetas, phi, strategy, seed=2).first)
    dts = dts_online_regret(thetas, phi, 0.51, 0, best, horizon=6)
    assert dts.shape == (3, 6) and (dts >= 0).all()


def _tprl_models(algo: str, size: int = 3, horizon: int = 10) -> dict:
    from icprl.models.tprl import DeployablePair, GridCodec, PairPolicy, RewardEstimator

    torch.manual_seed(0)
    cfg = ModelConfig(n_layer=1, n_head=1, n_embd=8)
    if algo == "dp2t":
        return {"policy": DeployablePair(PairPolicy(GridCodec(size, 5), horizon, cfg)).eval()}
    dit = DiscretePolicy(PolicySpec("dpt", size, 5, horizon), cfg)
    return {"reward": RewardEstimator(GridCodec(size, 5), horizon, cfg).eval(), "policy": dit.eval()}


@pytest.mark.parametrize("algo", ["dp2t", "icrg"])
def test_tprl_online_labels_its_own_two_episodes_and_conditions_on_them(algo):
    from icprl.deploy.online_tprl import deploy_online_tprl

    goals = np.array([[2, 2], [0, 1], [1, 0], [2, 0]])
    best = teachers.parse("stochastic(inf)")
    res = deploy_online_tprl(algo, _tprl_models(algo), goals, 4, "random", best, seed=3)
    assert res.steered.shape == res.evaluation.shape == (4, 4) and list(res.queries) == [0, 1, 1, 2]
    ctx = res.context  # made of episodes 3 and 4: the pair (DP²T), the preferred one with R_psi's rewards (ICRG)

    def returns(next_obs: torch.Tensor) -> np.ndarray:
        return (next_obs.numpy() == goals[:, None, :]).all(-1).sum(1)

    if algo == "dp2t":
        np.testing.assert_array_equal(returns(ctx.next_obs_1), res.steered[:, 2])
        np.testing.assert_array_equal(returns(ctx.next_obs_2), res.steered[:, 3])
        differ = res.steered[:, 2] != res.steered[:, 3]
        np.testing.assert_array_equal(ctx.label.numpy()[differ], (res.steered[:, 2] > res.steered[:, 3])[differ])
    else:
        np.testing.assert_array_equal(returns(ctx.next_obs), res.steered[:, 2:].max(1))
        assert ctx.reward.shape == (4, 10) and torch.isfinite(ctx.reward).all()
    again = deploy_online_tprl(algo, _tprl_models(algo), goals, 4, "random", best, seed=3)
    np.testing.assert_array_equal(again.evaluation, res.evaluation)


@pytest.mark.parametrize("algo", ["dp2t", "icrg"])
def test_tprl_online_incumbent_keeps_the_best_episode_so_far_in_its_context(algo):
    """``pairs="incumbent"``: every episode from the second is compared with the one preferred so far; with
    a teacher that always prefers the higher return, the context's preferred side is the best episode yet."""
    import dataclasses

    from icprl import studies
    from icprl.config import preset
    from icprl.deploy.online_tprl import deploy_online_tprl

    goals = np.array([[2, 2], [0, 1], [1, 0], [2, 0]])
    best = teachers.parse("stochastic(inf)")
    res = deploy_online_tprl(algo, _tprl_models(algo), goals, 5, "random", best, seed=3, pairs="incumbent")
    assert list(res.queries) == [0, 1, 2, 3, 4]
    ctx = res.context

    def returns(next_obs: torch.Tensor) -> np.ndarray:
        return (next_obs.numpy() == goals[:, None, :]).all(-1).sum(1)

    so_far = res.steered[:, :4].max(1)  # the incumbent before the last episode: the best of the first four
    if algo == "dp2t":  # the pair (incumbent, last episode)
        np.testing.assert_array_equal(returns(ctx.next_obs_1), so_far)
        np.testing.assert_array_equal(returns(ctx.next_obs_2), res.steered[:, 4])
    else:  # the preferred of the two: the best of all five
        np.testing.assert_array_equal(returns(ctx.next_obs), res.steered.max(1))
    with pytest.raises(ValueError, match="online.tprl_pairs = 'best'"):
        deploy_online_tprl(algo, _tprl_models(algo), goals, 2, "random", best, pairs="best")
    cfg = preset("smoke")
    bad = dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, tprl_pairs="best"))
    assert "online.tprl_pairs = 'best'" in studies.get("darkroom_tprl_online").check_config(bad)
