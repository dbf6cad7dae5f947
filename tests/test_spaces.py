"""Search spaces: config overrides by dotted path, and the tune_spaces files as config variants."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from icprl.app import spaces
from icprl.config import override, preset

ROOT = Path(__file__).resolve().parents[1]


def test_override_by_dotted_path():
    cfg = preset("smoke")
    out = override(cfg, {"train.lam": 5, "algos": ["icpo"], "bandit.train.beta": 2.0})
    assert out.train.lam == 5.0 and out.algos == ("icpo",) and out.bandit.train.beta == 2.0
    assert cfg.train.lam == 0.1  # the original is untouched (frozen)
    with pytest.raises(ValueError, match="'train.lambda'"):
        override(cfg, {"train.lambda": 1.0})
    with pytest.raises(ValueError, match="'train.lam' is a float"):
        override(cfg, {"train.lam": "big"})
    with pytest.raises(ValueError, match="no section 'nope'"):
        override(cfg, {"nope.x": 1})


def test_every_shipped_space_expands_against_the_config():
    cfg = preset("smoke")
    files = sorted(f for f in (ROOT / "tune_spaces").glob("*.json") if not f.name.startswith("search_"))
    assert {spaces.load(f)["study"] for f in files} == {
        "darkroom_iprl",
        "darkroom_iprl_online",
        "darkroom_tprl",
        "darkroom_tprl_online",
        "dueling_bandit",
        "dueling_bandit_online",
        "metaworld_iprl",
        "metaworld_tprl",
    }
    for f in files:
        ((label, default),) = spaces.variants(cfg, f)
        assert label == "default"
        for name in json.loads(f.read_text()).get("ablations", {}):
            assert len(spaces.variants(cfg, f, name)) >= 2  # a grid compares at least two points
    lam = spaces.variants(cfg, ROOT / "tune_spaces" / "darkroom_iprl.json", "lambda_nonpreferred")
    assert [(label, v.train.lam, v.algos) for label, v in lam] == [
        ("train.lam=0.1", 0.1, ("icpo",)),
        ("train.lam=1.0", 1.0, ("icpo",)),
        ("train.lam=5.0", 5.0, ("icpo",)),
    ]


def test_bad_space_files_name_the_file_and_field(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"study": "darkroom_iprl", "axes": {}, "ablations": {"x": {"train.gamma": [1.0]}}}))
    with pytest.raises(ValueError, match=r"bad.json.*'train.gamma'"):
        spaces.variants(preset("smoke"), bad, "x")
    with pytest.raises(ValueError, match=r"bad.json: no ablation 'y'"):
        spaces.variants(preset("smoke"), bad, "y")
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        spaces.load(bad)


# the ablation grid end to end (variants, one dataset, Figure 9) runs as the cluster-path test's job


def test_registry_fields_name_real_config_paths():
    from icprl import studies

    cfg = preset("smoke")
    for s in studies.REGISTRY.values():
        out = override(cfg, {f"{s.train_field}.device": "cpu", s.algo_field: ["x"]})
        node = out
        for key in s.train_field.split("."):
            node = getattr(node, key)
        assert node.device == "cpu", s.name
        assert all(callable(getattr(s, h)) for h in ("data", "trials", "fit", "evaluate", "report"))
        assert s.setting in ("iprl", "tprl")
    with pytest.raises(ValueError, match="unknown study 'nope'"):
        studies.get("nope")


def test_search_spaces_are_checked(tmp_path):
    spec = spaces.load_search(ROOT / "tune_spaces" / "search_darkroom_iprl_icpo.json")
    assert (spec.study, spec.algo, spec.metric, spec.mode) == ("darkroom_iprl", "icpo", "val_return", "max")
    assert set(spec.space) == {"train.lr", "train.lam"} and spec.grace_period == 300

    def bad(space, **extra):
        f = tmp_path / "s.json"
        f.write_text(json.dumps({"study": "darkroom_iprl", "algo": "icpo", "space": space, **extra}))
        with pytest.raises(ValueError) as e:
            spaces.load_search(f)
        return str(e.value)

    assert "changes the dataset" in bad({"data.contexts_per_task": {"randint": [10, 20]}})
    assert "not read by darkroom_iprl" in bad({"tprl.train.lr": {"uniform": [0, 1]}})
    assert "field 'algo' is 'icrg'; darkroom_iprl trains" in bad({"train.lr": {"uniform": [0, 1]}}, algo="icrg")
    assert "not a config field" in bad({"train.lrr": {"uniform": [0, 1]}})
    assert "must be one of" in bad({"train.lr": {"gaussian": [0, 1]}})
    assert "searches report 'val_return'" in bad({"train.lr": {"uniform": [0, 1]}}, metric="test_return")


def test_asha_only_compares_losses_of_one_objective():
    """ASHA culls on validation loss: a search over the objective's own settings, or over ICRG's stages
    (each restarts its steps), runs every config to its end instead."""
    from icprl import studies
    from icprl.runtime.search import SearchSpec, why_no_asha

    cfg = preset("laptop")

    def why(study, algo, *keys):
        return why_no_asha(
            studies.get(study), cfg, SearchSpec(study, algo, 0, "val_return", "max", dict.fromkeys(keys), 100, 2)
        )

    assert why("darkroom_iprl", "icpo", "train.lr", "train.batch_size", "model.n_layer") is None
    assert (
        why("darkroom_iprl", "icpo", "train.lr", "train.lam") == "train.lam changes what the validation loss measures"
    )
    assert why("dueling_bandit", "icpo", "bandit.train.lr", "bandit.model.n_embd") is None
    assert why("darkroom_tprl", "icrg", "tprl.train.lr") == "icrg's stages each restart their steps"
