"""The benchmark runs end to end at a tiny size (its figures are printed, not asserted)."""

from __future__ import annotations

import json

import pytest

from icprl.app import bench


@pytest.mark.slow
def test_benchmark_tiny(tmp_path):
    out = tmp_path / "bench.json"
    res = bench.main(["--tiny", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert set(saved) >= {"env", "data", "pretrain", "deploy", "sac"}
    assert [r["episodes"] for r in res["env"]] == [1, 100, 10_000]
    assert res["data"]["contexts_per_s_1_worker"] > 0 and res["data"]["contexts_per_s_2_workers"] > 0
    assert res["pretrain"][0]["size"] == "laptop" and res["pretrain"][0]["ours_step_ms"] > 0
    assert res["deploy"]["episodes"] > 0 and res["sac"]["one_actor_steps_per_s"] > 0
    assert "env" in bench.format_report(res)
