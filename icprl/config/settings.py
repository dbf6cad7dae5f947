"""``--set dotted.key=value``: one config field from the command line, parsed to the field's type.

The typed tree of :mod:`icprl.config` is the schema: ``train.lr=3e-4`` is a float, ``tprl.algos=icrg``
a tuple of strings, ``env.start=origin`` one of a ``Literal``'s values. An unknown key or a value of
the wrong type raises :class:`SettingError` naming the key, the value and what is allowed (for an
unknown key, the nearest valid ones).
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import json
import typing
from typing import Any

from icprl.config import schema
from icprl.config.schema import ExperimentConfig
from icprl.config.serde import override


class SettingError(ValueError):
    """A ``--set`` that names no field or gives a value the field cannot hold."""


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, vars(schema))


def leaf_types(cls: type = ExperimentConfig, prefix: str = "") -> dict[str, Any]:
    """Every settable field of the tree as ``{"train.lr": float, ...}`` (dotted path -> type)."""
    out: dict[str, Any] = {}
    for name, hint in _hints(cls).items():
        if dataclasses.is_dataclass(hint):
            out.update(leaf_types(hint, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = hint
    return out


def describe_type(hint: Any) -> str:
    """``float``, ``one of 'random', 'origin'``, ``a comma-separated list of int``..."""
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a comma-separated list of {describe_type(args[0])}"
        return f"{len(args)} comma-separated values ({', '.join(describe_type(a) for a in args)})"
    return getattr(hint, "__name__", str(hint))


def _parse(text: str, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        for a in allowed:
            if text == str(a):
                return a
        raise ValueError
    if origin is tuple:
        args = typing.get_args(hint)
        items = json.loads(text) if text.startswith("[") else [t.strip() for t in text.split(",") if t.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            types = [args[0]] * len(items)
        elif len(items) != len(args):
            raise ValueError
        else:
            types = list(args)
        return [_parse(str(i), t) for i, t in zip(items, types, strict=True)]
    if hint is bool:
        low = text.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ValueError
    if hint is int:
        return int(text)
    if hint is float:
        return float(text)
    if hint is str:
        return text
    raise ValueError


def parse(item: str) -> tuple[str, Any]:
    """``"train.lr=3e-4"`` -> ``("train.lr", 0.0003)``, checked against the typed tree."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SettingError(f"--set {item!r}: expected dotted.key=value, e.g. --set train.lr=3e-4")
    types = leaf_types()
    if key not in types:
        near = difflib.get_close_matches(key, list(types), n=3, cutoff=0.5)
        sections = sorted({k.split(".")[0] for k in types if "." in k})
        hint = f"; did you mean {', '.join(near)}?" if near else f"; sections: {', '.join(sections)}"
        raise SettingError(f"--set {item!r}: the config has no field {key!r}{hint}")
    try:
        value = _parse(text.strip(), types[key])
    except (ValueError, TypeError, json.JSONDecodeError):
        raise SettingError(f"--set {item!r}: {key} takes {describe_type(types[key])}, got {text!r}") from None
    return key, value


def apply(cfg: ExperimentConfig, items: list[str]) -> ExperimentConfig:
    """``cfg`` with every ``--set`` applied in order (a later one for the same key wins)."""
    if not items:
        return cfg
    changes = dict(parse(i) for i in items)
    try:
        return override(cfg, changes)
    except ValueError as e:  # a type the parser let through but the tree refuses
        raise SettingError(f"--set: {e}") from e


def _class_docs() -> dict[str, dict[str, str]]:
    """``{class name: {field: first line of the string literal under it}}`` from the schema's source."""
    tree = ast.parse(inspect.getsource(schema))
    out: dict[str, dict[str, str]] = {}
    for node in tree.body:
        if not isinstance(node, ast.ClassDef):
            continue
        docs = out.setdefault(node.name, {})
        body = node.body
        for a, b in zip(body, body[1:], strict=False):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)
            ):
                docs[a.target.id] = " ".join(b.value.value.split())
    return out


def _show_value(value: Any) -> str:
    if isinstance(value, tuple | list):
        return ",".join(_show_value(v) for v in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def describe(cfg: ExperimentConfig, sections: tuple[str, ...] | None = None) -> list[tuple[str, str, str]]:
    """Every settable field of ``cfg`` as ``(key=value in --set's form, type, one-line doc)``, in the
    tree's order; ``sections`` keeps only the top-level fields and sections named (None: all)."""
    docs = _class_docs()
    rows = []

    def walk(node: Any, cls: type, prefix: str) -> None:
        for name, hint in _hints(cls).items():
            key = f"{prefix}{name}"
            if not prefix and sections is not None and name not in sections:
                continue
            value = getattr(node, name)
            if dataclasses.is_dataclass(hint):
                walk(value, hint, f"{key}.")
            else:
                rows.append(
                    (f"{key}={_show_value(value)}", describe_type(hint), docs.get(cls.__name__, {}).get(name, ""))
                )

    walk(cfg, ExperimentConfig, "")
    return rows
