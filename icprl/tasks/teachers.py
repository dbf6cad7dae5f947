"""Scripted preference teachers (labellers), after B-Pref (Lee et al., 2021), as pure functions.

A teacher turns the true utilities of a pair (``u_a``, ``u_b``: the optimal advantages A*(s, a) of two
actions in I-PRL, the returns of two trajectories in T-PRL) into the label a learner sees:

- ``stochastic(r)``: Bradley-Terry with rationality r, ``P(a > b) = sigmoid(r (u_a - u_b) / T)`` with the
  study's ``bt_temperature`` T; ``r = 1`` is the paper's labeller (eqs. 3, 4), ``inf`` always names the
  better side (a coin where the utilities are equal);
- ``mistake(eps)``: the drawn label flipped with probability eps;
- ``myopic(gamma)``: T-PRL only; the trajectory's utility is ``sum_t gamma^(H-1-t) r_t`` (later steps
  weigh more) instead of its return;
- ``equal(margin)``: pairs whose utilities differ by less than ``margin x scale`` are labelled as equally
  preferred, the label 0.5;
- ``skip(threshold)``: pairs where neither utility clears ``floor + threshold x scale`` are not labelled
  (NaN): they are dropped from the learner's context.

``scale`` is the mean absolute utility difference of the study's pretraining pairs and ``floor`` the mean
of their worse side (:class:`Scale`, measured once per dataset with the clean teacher), so ``0.1`` means
the same on DarkRoom's A*, the bandits' arm rewards and trajectory returns: ``skip`` drops pairs whose
better side is no better than a typical worse side (B-Pref's "neither segment is good enough"; an
absolute threshold at 0 would skip every A* pair, all of which are <= 0). Measured at the laptop preset:
``skip(0.1)`` leaves 7.5 % of DarkRoom's I-PRL pairs unlabelled and 10.5 % of the bandits';
``equal(0.1)`` ties 38 % of DarkRoom's (A* takes few values: many pairs are exactly equal) and 6.6 %.

Teachers compose with ``+`` (``myopic(0.9)+mistake(0.1)``) and are applied in one fixed order whatever
the order written: myopic (utility), stochastic (draw), mistake (flip), equal (tie), skip. A spec without
``stochastic`` draws as ``stochastic(1)``. Labels are float32: 1 = ``a`` preferred, 0 = ``b``, 0.5 = tie,
NaN = not labelled.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

ORDER = ("myopic", "stochastic", "mistake", "equal", "skip")
"""The order a teacher's parts are applied in (and its canonical name is written in)."""
DEFAULT = "stochastic(1)"
_PART = re.compile(r"^\s*([a-z]+)\s*\(\s*([^()]*?)\s*\)\s*$")
_RANGES = {
    "stochastic": (0.0, math.inf, "a rationality > 0 (inf: always the better side)"),
    "mistake": (0.0, 1.0, "a flip probability in [0, 1]"),
    "myopic": (0.0, 1.0, "a discount in (0, 1]"),
    "equal": (0.0, math.inf, "a margin >= 0, a fraction of the utility scale"),
    "skip": (-math.inf, math.inf, "a threshold, a fraction of the utility scale above the lowest utility"),
}


class TeacherError(ValueError):
    """A teacher spec that cannot be parsed or does not apply to the study (the message names the field)."""


@dataclass(frozen=True)
class Teacher:
    """A parsed teacher: each part's argument, None where the part is absent."""

    rationality: float = 1.0
    mistake: float | None = None
    myopic: float | None = None
    equal: float | None = None
    skip: float | None = None

    @property
    def name(self) -> str:
        """Canonical spec (what datasets are keyed on and MLflow runs tagged with)."""
        parts = {"myopic": self.myopic, "stochastic": self.rationality, "mistake": self.mistake,
                 "equal": self.equal, "skip": self.skip}  # fmt: skip
        return "+".join(f"{k}({_num(parts[k])})" for k in ORDER if parts[k] is not None)

    @property
    def needs_scale(self) -> bool:
        return self.equal is not None or self.skip is not None

    @property
    def is_default(self) -> bool:
        return self == Teacher()

    def check(self, setting: str, field: str, scale_known: bool = True) -> Teacher:
        """Raise where the teacher does not apply to a study of ``setting`` (``iprl`` / ``tprl``)."""
        if self.myopic is not None and setting != "tprl":
            raise TeacherError(f"{field}: myopic({_num(self.myopic)}) weighs a trajectory's steps; it applies to "
                               "T-PRL studies only (I-PRL pairs are single steps)")  # fmt: skip
        if self.needs_scale and setting != "iprl":
            raise TeacherError(f"{field}: equal/skip apply to I-PRL studies only in this version (a T-PRL "
                               "context is one ordered pair: a skip leaves none, a tie has no order)")  # fmt: skip
        if self.needs_scale and not scale_known:
            raise TeacherError(f"{field}: equal/skip need the study's utility scale, which this study does not "
                               "measure yet (DarkRoom I-PRL and the dueling bandits do)")  # fmt: skip
        return self

    def utility(self, rewards: np.ndarray) -> np.ndarray:
        """A trajectory's utility from its rewards ``(..., H)``: the return, or myopic's weighted sum."""
        r = np.asarray(rewards, dtype=np.float64)
        if self.myopic is None:
            return r.sum(-1)
        h = r.shape[-1]
        return (r * self.myopic ** np.arange(h - 1, -1, -1, dtype=np.float64)).sum(-1)


PAPER = Teacher()
"""The paper's labeller, ``stochastic(1)``: Bradley-Terry on the true utilities (eqs. 3, 4)."""


def _num(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:g}"


def parse(spec: str, field: str = "data.teacher") -> Teacher:
    """A :class:`Teacher` from ``"mistake(0.2)"``, ``"myopic(0.9)+mistake(0.1)"``, ...; errors name ``field``."""
    if not isinstance(spec, str) or not spec.strip():
        raise TeacherError(f"{field}: empty teacher spec; e.g. {DEFAULT!r}, 'mistake(0.2)', 'myopic(0.9)+mistake(0.1)'")
    args: dict[str, float] = {}
    for part in spec.split("+"):
        m = _PART.match(part)
        if m is None or m.group(1) not in ORDER:
            raise TeacherError(f"{field}: {part.strip()!r} in {spec!r} is not a teacher; expected name(value) "
                               f"with name one of {list(ORDER)}")  # fmt: skip
        kind, raw = m.group(1), m.group(2)
        if kind in args:
            raise TeacherError(f"{field}: {kind} appears twice in {spec!r}")
        try:
            value = float(raw)
        except ValueError:
            raise TeacherError(f"{field}: {kind}({raw}) in {spec!r}: {raw!r} is not a number") from None
        lo, hi, what = _RANGES[kind]
        bad = (
            math.isnan(value)
            or (kind == "stochastic" and value <= 0)
            or (kind == "myopic" and not 0 < value <= 1)
            or (kind in ("mistake", "equal") and not lo <= value <= hi)
            or (kind != "stochastic" and math.isinf(value))
        )
        if bad:
            raise TeacherError(f"{field}: {kind}({raw}) in {spec!r}: expected {what}")
        args[kind] = value
    return Teacher(
        rationality=args.get("stochastic", 1.0), mistake=args.get("mistake"), myopic=args.get("myopic"),
        equal=args.get("equal"), skip=args.get("skip"),
    )  # fmt: skip


class Scale(NamedTuple):
    """The utility scale equal/skip are relative to, measured on the pretraining pairs."""

    diff: float
    """Mean |u_a - u_b| over the pretraining pairs."""
    floor: float
    """The mean utility of their worse side."""

    @staticmethod
    def of(u_a: np.ndarray, u_b: np.ndarray) -> Scale:
        a, b = np.asarray(u_a, np.float64).ravel(), np.asarray(u_b, np.float64).ravel()
        return Scale(float(np.abs(a - b).mean()), float(np.minimum(a, b).mean()))


def clean_labels(u_a: np.ndarray, u_b: np.ndarray) -> np.ndarray:
    """The noiseless label: 1 where ``u_a > u_b``, 0 where smaller, 0.5 where equal (float32)."""
    d = np.asarray(u_a, np.float64) - np.asarray(u_b, np.float64)
    return np.where(d > 0, 1.0, np.where(d < 0, 0.0, 0.5)).astype(np.float32)


def labels(
    teacher: Teacher,
    u_a: np.ndarray,
    u_b: np.ndarray,
    rng: np.random.Generator,
    temperature: float = 1.0,
    scale: Scale | None = None,
) -> np.ndarray:
    """The teacher's labels for pairs of utilities (same shapes), float32 (1 / 0 / 0.5 tie / NaN skipped).

    The draw takes one uniform per pair (the paper's labeller draws exactly as before, so its datasets are
    unchanged); ``mistake`` takes one more per pair. ``equal`` and ``skip`` need ``scale``."""
    if temperature <= 0:
        raise ValueError(f"Bradley-Terry temperature must be > 0, got {temperature}")
    a, b = np.asarray(u_a, np.float64), np.asarray(u_b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"utility shapes differ: {a.shape} vs {b.shape}")
    d = a - b
    if math.isinf(teacher.rationality):
        p = np.where(d > 0, 1.0, np.where(d < 0, 0.0, 0.5))
    else:
        p = 1.0 / (1.0 + np.exp(-teacher.rationality * d / temperature))
    y = (rng.random(p.shape) < p).astype(np.float32)
    if teacher.mistake is not None:
        flip = rng.random(p.shape) < teacher.mistake
        y = np.where(flip, 1.0 - y, y).astype(np.float32)
    if teacher.needs_scale and scale is None:
        raise ValueError(f"teacher {teacher.name} needs the utility scale (equal/skip)")
    if teacher.equal is not None:
        assert scale is not None
        y = np.where(np.abs(d) < teacher.equal * scale.diff, np.float32(0.5), y)
    if teacher.skip is not None:
        assert scale is not None
        y = np.where(np.maximum(a, b) < scale.floor + teacher.skip * scale.diff, np.float32(np.nan), y)
    return y.astype(np.float32)


def executed(label: np.ndarray, action_a: np.ndarray, action_b: np.ndarray) -> np.ndarray:
    """The action an I-PRL step takes: the preferred one; the behavior's own (``a``) on a tie or a skip."""
    return np.where(np.asarray(label) == 0.0, action_b, action_a)


def label_counts(label: np.ndarray, clean: np.ndarray) -> dict[str, int]:
    """What :func:`label_stats` is made of, as counts that add over shards: ``pairs``, ``decided``
    (labelled, untied, noiseless label not a tie), ``flips`` (of those, labelled the other way),
    ``ties`` and ``skips``."""
    y, c = np.asarray(label).ravel(), np.asarray(clean).ravel()
    if y.shape != c.shape:
        raise ValueError(f"label and clean label counts differ: {y.size} vs {c.size}")
    skipped = np.isnan(y)
    tie = y == 0.5  # NaN compares unequal, so a skipped pair is never a tie
    decided = ~(skipped | tie | (c == 0.5))
    return {
        "pairs": int(y.size),
        "decided": int(np.count_nonzero(decided)),
        "flips": int(np.count_nonzero(decided & (y != c))),
        "ties": int(np.count_nonzero(tie)),
        "skips": int(np.count_nonzero(skipped)),
    }


def stats_of_counts(counts: dict[str, int]) -> dict[str, float]:
    """:func:`label_stats` from (summed) :func:`label_counts`."""
    n = counts["pairs"]
    return {
        "pairs": int(n),
        "flip_rate": counts["flips"] / max(counts["decided"], 1),
        "tie_fraction": counts["ties"] / max(n, 1),
        "skip_fraction": counts["skips"] / max(n, 1),
    }


def label_stats(label: np.ndarray, clean: np.ndarray) -> dict[str, float]:
    """What a teacher did, against the noiseless labels: ``flip_rate`` (of the labelled, untied pairs whose
    noiseless label is not a tie, the share labelled the other way), ``tie_fraction``, ``skip_fraction``."""
    return stats_of_counts(label_counts(label, clean))


def pair(pretrain: str, deploy: str, setting: str, scale_known: bool = True) -> tuple[Teacher, Teacher]:
    """The pretraining (``data.teacher``) and deployment (``eval.teacher``, empty: the same) teachers,
    checked for a study of ``setting``."""
    pre = parse(pretrain, "data.teacher").check(setting, "data.teacher", scale_known)
    dep = parse(deploy, "eval.teacher").check(setting, "eval.teacher", scale_known) if deploy else pre
    return pre, dep


def deploy_key(pre: Teacher, dep: Teacher) -> tuple[dict[str, str], ...]:
    """What a dataset digest adds for its deployment teacher: nothing where it is the pretraining one."""
    return () if dep == pre else ({"eval_teacher": dep.name},)


def record(pre: Teacher, dep: Teacher, scale: Scale | None) -> dict[str, object]:
    """The manifest's ``teachers`` entry."""
    return {"pretrain": pre.name, "deploy": dep.name, "scale": None if scale is None else scale._asdict()}
