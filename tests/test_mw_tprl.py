"""Meta-World reach T-PRL on real (tiny) SAC experts and real MuJoCo: the pair data, eq. 14's Gaussian
form, and ICRG / DP²T trained and deployed in process (the Ray path is the smoke sweep's)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from icprl.behavior import sac_experts as se
from icprl.behavior.expert import Expert
from icprl.config import MWTPRLConfig, SACConfig, preset
from icprl.datasets import build
from icprl.datasets import metaworld as mwdata
from icprl.datasets import mw_tprl as mtdata
from icprl.models.tprl import BoxCodec, DeployablePair, PairPolicy
from icprl.objectives import icrg
from icprl.pretrain import checkpoint
from icprl.store import io
from icprl.studies import metaworld_tprl

CFG = preset("smoke")
CFG = dataclasses.replace(
    CFG,
    metaworld=dataclasses.replace(CFG.metaworld, sac=SACConfig(max_steps=200, eval_every=100, learning_starts=50)),
    metaworld_tprl=dataclasses.replace(CFG.metaworld_tprl, pairs_per_task=6, eval_pairs_per_task=2),
)


def test_weighted_gaussian_nll_closed_form():
    mean = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])  # (1, 2, 2)
    act = torch.tensor([[[1.0, 0.0], [1.0, 3.0]]])
    w = torch.tensor([[2.0, 0.5]])
    # squared errors 1 and 4; weighted 2 * 1 and 0.5 * 4; mean over 2 steps = 2; / (2 gamma) at gamma 0.5
    assert icrg.weighted_gaussian_nll(mean, act, w, 0.5).item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="shapes disagree"):
        icrg.weighted_gaussian_nll(mean, act, w[:, :1], 0.5)


def test_box_codec_standardises_and_masks():
    obs = torch.tensor([[1.0, 5.0, 2.0], [3.0, 5.0, 4.0]])
    c = BoxCodec(3, 2, torch.tensor([1.0, 1.0, 0.0])).set_normalisation(obs)
    out = c.state(obs)
    torch.testing.assert_close(out[:, 0], torch.tensor([-0.7071, 0.7071]), atol=1e-4, rtol=0)
    assert torch.all(out[:, 1] == 0) and torch.all(out[:, 2] == 0)  # constant column: std 1; masked column: 0


@pytest.fixture(scope="module")
def mw_tprl_data(tmp_path_factory):
    """Tiny real experts for the smoke preset's 4 tasks, and the T-PRL dataset they generate."""
    m = CFG.metaworld
    tasks, _ = mwdata.tasks_and_split(m)
    root = tmp_path_factory.mktemp("experts")
    experts = {i: str(se.train_expert(m, i, tasks[i], root, progress=lambda s: None)) for i in range(len(tasks))}
    p = mtdata.plan(CFG, experts)
    ds = build.write_tables_local(
        p.digest, tmp_path_factory.mktemp("mwtprl"), {mtdata.TABLE: list(p.shards)}, p.table, p.manifest
    )
    return p, ds


def test_pairs_labels_checkpoints_and_queries(mw_tprl_data):
    p, ds = mw_tprl_data
    b, meta = mtdata.load(ds, "train")
    h = CFG.metaworld.horizon
    assert b.obs_1.shape == (len(b), h, 39) and b.action_1.shape == (len(b), h, 4)
    r1, r2 = b.reward_1.sum(1), b.reward_2.sum(1)
    decided = (r1 - r2).abs() > 10  # BT on returns at temperature 1: a gap of 10 is decided
    assert torch.equal(b.label[decided].bool(), (r1 > r2)[decided])
    torch.testing.assert_close(b.next_obs_1[:, :-1], b.obs_1[:, 1:])  # one contiguous episode
    assert all(meta.task_id[meta.partner] == meta.task_id) and all(meta.partner != np.arange(len(meta.partner)))
    _, tm = mtdata.load(ds, "test")
    assert sorted(set(tm.quality)) == ["high", "low", "medium"]
    np.testing.assert_allclose(tm.behavior_return, mtdata.load(ds, "test")[0].reward_3.sum(1).numpy(), rtol=1e-5)
    # DP²T's labels are the converged expert's deterministic actions at the query states
    expert = Expert.load(p.experts[int(meta.task_id[0])])
    np.testing.assert_allclose(expert.act(b.query_obs[0].numpy()), b.query_action[0].numpy(), atol=1e-5)


def test_plan_refuses_a_fraction_without_a_checkpoint(mw_tprl_data):
    p, _ = mw_tprl_data
    bad = dataclasses.replace(CFG, metaworld_tprl=MWTPRLConfig(pair_fraction=0.6))
    with pytest.raises(ValueError, match="fraction 0.6 .* not in metaworld.checkpoint_fractions"):
        mtdata.plan(bad, p.experts)


@pytest.mark.parametrize("algo", ["icrg", "dp2t"])
def test_train_and_deploy_in_mujoco(mw_tprl_data, tmp_path, algo):
    _, ds = mw_tprl_data
    seen: list[str] = []
    ck = metaworld_tprl.STUDY.fit(CFG, algo, 0, ds, torch.device("cpu"), lambda m, c: seen.append(m.get("stage", "")))
    if algo == "icrg":
        assert {"reward", "values", "policy"} <= set(seen) and set(ck["state_dict"]) == {"reward", "qv", "policy"}
        # the codec's normalisation travels in the checkpoint
        assert ck["state_dict"]["reward"]["codec.obs_std"].shape == (39,)
    checkpoint.save(ck, tmp_path)
    e = metaworld_tprl.STUDY.evaluate(CFG, str(tmp_path), str(ds), 0)
    n = len(e.task_id)
    assert e.values.shape == (n,) and np.all(e.values >= 0) and set(e.success) <= {0.0, 1.0}
    if algo == "icrg":
        assert 0.0 <= e.metrics["pref_accuracy"] <= 1.0 and -1.0 <= e.metrics["reward_pearson"] <= 1.0
        assert "reward_hat_goal" not in e.metrics  # dense rewards: no goal/other split
        assert e.points["true"].shape == e.points["estimated"].shape
    # deployment is deterministic (mean actions, fixed resets)
    again = metaworld_tprl.STUDY.evaluate(CFG, str(tmp_path), str(ds), 0)
    np.testing.assert_allclose(again.values, e.values)


def test_domain_models_round_trip(mw_tprl_data):
    _, ds = mw_tprl_data
    manifest = io.read_manifest(ds)
    dom = metaworld_tprl.domain(CFG, manifest["obs_dim"], manifest["act_dim"])
    b, _ = mtdata.load(ds, "val")
    codec = dom.codec(b)
    assert codec.obs_mask.sum() == 8  # policy_obs=proprio: only the hand is seen
    pol = DeployablePair(PairPolicy(codec, dom.horizon, CFG.metaworld_tprl.model))
    mean = pol(pol.context_tokens(b), b.query_obs)
    assert mean.shape == b.query_action.shape and mean.abs().max() <= 1
