"""On-disk columns (what Train workers pretrain on): the same rows and values as the in-memory
loaders, read a batch at a time, and ICRG's lazily built examples equal to the materialised ones."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from icprl.config import preset
from icprl.datasets import build, loader
from icprl.datasets import tprl as tdata
from icprl.datasets.pairs import PartnerRows
from icprl.pretrain import icrg as picrg
from icprl.store import columns, io


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ICPRL_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("table", ["iprl", "dpt"])
@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_columns_equal_the_in_memory_loader(smoke_dataset, table, split):
    want, _ = loader.load(smoke_dataset, table, split)
    got = loader.open_split(smoke_dataset, table, split)
    n = len(want)
    assert len(got) == n
    idx = torch.tensor([n - 1, 0, 3, 4, 5, 1, 1, -2])
    for name, w, g in zip(want._fields, want, got, strict=True):
        if w is None:
            assert g is None
            continue
        assert isinstance(g, columns.Column) and tuple(g.shape) == tuple(w.shape), name
        assert torch.equal(g[:], w) and g[:].dtype == w.dtype, name
        assert torch.equal(g[idx], w[idx]) and torch.equal(g[2:5], w[2:5]) and torch.equal(g[3], w[3]), name
        assert torch.equal(torch.cat(list(g.chunks(4))), w), name
    batch = loader.select_rows(got, idx)  # what the pretraining loop does with a batch's rows
    for w, b in zip(loader.select_rows(want, idx), batch, strict=True):
        assert w is None or torch.equal(w, b)


def test_columns_are_built_once_and_a_truncated_file_is_named(smoke_dataset, tmp_path):
    first = loader.open_split(smoke_dataset, "iprl", "train").obs
    again = loader.open_split(smoke_dataset, "iprl", "train").obs
    assert again.file == first.file and os.path.getmtime(again.file) == os.path.getmtime(first.file)
    size = os.path.getsize(first.file)
    with open(first.file, "r+b") as f:
        f.truncate(size - first.row_bytes // 2)
    broken = columns.Column(first.file)
    with pytest.raises(io.DatasetError, match=r"obs\.float32\.npy.*truncated"):
        broken[len(broken) - 1 :]


@pytest.fixture(scope="module")
def smoke_tprl(tmp_path_factory):
    cfg = preset("smoke")
    p, make = tdata.plan(cfg)
    return build.write_tables_local(
        p.digest, tmp_path_factory.mktemp("tprl"), {tdata.TABLE: list(p.shards)}, make, p.manifest
    )


def test_pair_columns_and_icrg_examples_match_the_materialised_ones(smoke_tprl):
    b, m = tdata.load(smoke_tprl, "train")
    cb, cm = tdata.open_split(smoke_tprl, "train")
    for w, g in zip(b, cb, strict=True):
        assert torch.equal(g[:], w)
    for w, g in zip(m, cm, strict=True):
        np.testing.assert_array_equal(w, g)
    partner = torch.as_tensor(m.partner)
    rows = torch.tensor([5, 0, 7, 2, 2])
    # eq. 10 examples: the rows read on demand equal the old full ordering then indexing
    pos, neg = b.ordered()
    want = (pos.obs[partner[rows]], neg.action[partner[rows]], pos.obs[rows], neg.obs[rows])
    got = picrg.reward_data(cb, partner[rows], rows)
    for w, g in zip(want, (got.c_pos_obs, got.c_neg_action, got.t_pos_obs, got.t_neg_obs), strict=True):
        assert torch.equal(w, g)
    # conditioning pairs by reference: the same ordered trajectories as the copied rows
    view = PartnerRows(cb, partner)
    vp, vn = view.ordered_rows(slice(2, 6))
    assert torch.equal(vp.obs, pos.obs[partner[2:6]]) and torch.equal(vn.action, neg.action[partner[2:6]])
    # DIT's examples: trajectory 1 of every row, then trajectory 2, each with its partner's as context
    g = torch.Generator().manual_seed(0)
    rhat = {k: torch.randn(len(b), b.obs_1.shape[1], generator=g) for k in (1, 2)}
    lazy = picrg.ValueRows(cb, m.partner, rhat, 0.9)
    n = len(b)
    assert len(lazy) == 2 * n
    idx = torch.tensor([n + 3, 1, 2 * n - 1, 0, n + 3])
    d = loader.select_rows(lazy, idx)
    for i, j in enumerate(idx.tolist()):
        k, r = (1, j) if j < n else (2, j - n)
        t, c = b.traj(k), int(partner[r])
        assert torch.equal(d.c_obs[i], t.obs[c]) and torch.equal(d.c_action[i], t.action[c])
        assert torch.equal(d.c_reward[i], rhat[k][c]) and torch.equal(d.t_obs[i], t.obs[r])
        assert torch.allclose(d.t_return[i], picrg.icrg.returns_to_go(rhat[k], 0.9)[r])
    adv = torch.arange(2 * n * b.obs_1.shape[1], dtype=torch.float32).view(2 * n, -1)
    assert torch.equal(loader.select_rows(lazy.with_advantages(adv), idx).t_adv, adv[idx])
