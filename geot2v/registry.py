"""A lazy registry: backends are named by ``"module:Class"`` strings and imported only when used,
so ``--help``, metric tests and report building never import torch models."""

from __future__ import annotations

import difflib
import importlib

from geot2v.errors import SpecError


def resolve(kind: str, table: dict[str, str], name: str):
    """The class registered as ``name`` in ``table`` (``"module:Class"``), imported now; a typed error with suggestions."""
    if name not in table:
        near = difflib.get_close_matches(name, table, n=2)
        hint = f"; did you mean {' or '.join(near)}?" if near else ""
        raise SpecError(f"{kind}", f"unknown {kind} backend {name!r}{hint} (known: {', '.join(table)})")
    mod, cls = table[name].split(":")
    return getattr(importlib.import_module(mod), cls)
