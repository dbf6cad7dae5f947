from __future__ import annotations

import pytest

from icprl.config import preset
from icprl.data import build


@pytest.fixture(scope="session")
def smoke_cfg():
    return preset("smoke")


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory, smoke_cfg):
    """A real smoke-sized dataset written by the in-process path (the Ray path is tested to agree)."""
    plan = build.plan(smoke_cfg.env, smoke_cfg.data)
    return build.write_local(plan, tmp_path_factory.mktemp("datasets"))
