"""``train.num_workers = 2``: DDP over gloo on CPU, on real Ray Train workers (what a cluster's fits do)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import ray

from icprl import studies
from icprl.pretrain import checkpoint
from icprl.runtime import cluster
from icprl.runtime.fit import fit_policy
from icprl.store import storage

TOLERANCE = 0.05
"""Largest relative gap allowed between the two fits' validation losses at each validation. The two
runs see the same number of samples per step but different ones (each worker draws its own batch
from a generator seeded by its rank), so their curves agree in expectation, not exactly."""


@pytest.fixture(scope="module")
def two_cpus():
    cluster.init_ray(num_cpus=2)
    yield
    ray.shutdown()


@pytest.mark.slow
def test_two_workers_match_one_with_twice_the_batch(smoke_cfg, smoke_dataset, tmp_path, two_cpus):
    study = studies.get("darkroom_iprl")
    histories, folders = {}, {}
    for workers, batch in ((2, 16), (1, 32)):
        train = dataclasses.replace(smoke_cfg.train, batch_size=batch, max_steps=60, eval_every=20, patience=10)
        cfg = dataclasses.replace(
            smoke_cfg, train=dataclasses.replace(train, num_workers=workers), storage=str(tmp_path / "store")
        )
        ck = fit_policy(cfg, study, "dpt", 0, smoke_dataset, "cpu", workers, f"ddp-{workers}")
        histories[workers] = [h["val_loss"] for h in checkpoint.read(storage.local(ck))["history"]]
        folders[workers] = sorted(p.name for p in Path(ck).parent.glob("checkpoint_*") if p.is_dir())
    one, two = np.array(histories[1]), np.array(histories[2])
    assert len(one) == len(two) == 3
    gap = np.abs(two - one) / one
    print("validation losses, 1 worker x 32:", one, "2 workers x 16:", two, "relative gap:", gap)
    assert (gap < TOLERANCE).all(), (one, two, gap)
    assert one[-1] < one[0] and two[-1] < two[0]  # both learn
    assert len(folders[2]) == 1 and len(folders[1]) == 1  # rank 0 alone writes the one checkpoint
