"""The one registry of studies. A study is one module here, named as the registry names it, whose
``STUDY`` object implements :class:`~icprl.studies.base.Study`; adding one is that module and one
entry below (``docs/architecture.md``). The runtime drives every study through the protocol.
"""

from __future__ import annotations

from icprl.studies import (
    darkroom_iprl,
    darkroom_iprl_online,
    darkroom_tprl,
    darkroom_tprl_online,
    dueling_bandit,
    dueling_bandit_online,
    metaworld_iprl,
    metaworld_tprl,
)  # fmt: skip
from icprl.studies.base import Study

REGISTRY: dict[str, Study] = {
    m.STUDY.name: m.STUDY
    for m in (
        darkroom_iprl,
        darkroom_tprl,
        dueling_bandit,
        metaworld_iprl,
        metaworld_tprl,
        darkroom_iprl_online,
        darkroom_tprl_online,
        dueling_bandit_online,
    )
}
NAMES = tuple(REGISTRY)


def get(name: str) -> Study:
    if name not in REGISTRY:
        raise ValueError(f"unknown study {name!r}; available: {list(NAMES)}")
    return REGISTRY[name]


def register(study: Study) -> None:
    """Add ``study`` to the registry (a study defined outside this package, e.g. in a test)."""
    if study.name in REGISTRY and REGISTRY[study.name] is not study:
        raise ValueError(f"a study named {study.name!r} is registered already")
    REGISTRY[study.name] = study
