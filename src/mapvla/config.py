"""Dataclass configs on the command line: every field of a frozen dataclass becomes ``--<prefix>.<field>``.

Nested dataclasses recurse (``--memory.tune.steps 2000``); tuples take several values
(``--protocol.tasks 0 1 2``); booleans take ``true``/``false``.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any


def _base_type(tp):
    """(kind, inner) for a field annotation: kind in {scalar, tuple, optional}."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _base_type(args[0])
    if origin is tuple:
        args = typing.get_args(tp)
        return "tuple", (args[0] if args else str)
    return "scalar", tp


def _parse_bool(s: str) -> bool:
    v = s.lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _converter(tp):
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return tp
    return str


def _none_or(conv):
    def f(s: str):
        return None if s.lower() == "none" else conv(s)

    return f


def add_dataclass_args(parser: argparse.ArgumentParser, cls, prefix: str, defaults: Any = None) -> None:
    """Add one option per (nested) field of dataclass ``cls`` under ``--prefix.``."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(f"{prefix} ({cls.__name__})")
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        default = getattr(defaults, f.name) if defaults is not None else _field_default(f)
        if dataclasses.is_dataclass(tp):
            add_dataclass_args(parser, tp, f"{prefix}.{f.name}", default)
            continue
        kind, inner = _base_type(tp)
        conv = _none_or(_converter(inner))
        name = f"--{prefix}.{f.name}"
        help_default = "none" if default is None else default
        if kind == "tuple":
            group.add_argument(name, nargs="*", type=conv, default=argparse.SUPPRESS, help=f"(default: {help_default})")
        else:
            group.add_argument(name, type=conv, default=argparse.SUPPRESS, help=f"(default: {help_default})")


def _field_default(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def dataclass_from_args(cls, args: argparse.Namespace, prefix: str, base: Any = None):
    """Build ``cls`` from the parsed options under ``prefix``, starting from ``base`` (or the defaults)."""
    base = base if base is not None else cls()
    hints = typing.get_type_hints(cls)
    changes = {}
    ns = vars(args)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}.{f.name}"
        if dataclasses.is_dataclass(tp):
            sub = dataclass_from_args(tp, args, key, getattr(base, f.name))
            if sub != getattr(base, f.name):
                changes[f.name] = sub
        elif key in ns:
            val = ns[key]
            kind, _ = _base_type(tp)
            changes[f.name] = tuple(val) if kind == "tuple" and val is not None else val
    return dataclasses.replace(base, **changes) if changes else base
