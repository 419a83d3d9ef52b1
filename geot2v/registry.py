"""A lazy registry: backends are named by ``"module:Class"`` strings and imported only when used,
so ``--help``, metric tests and report building never import torch models."""

from __future__ import annotations

import difflib
import importlib
import inspect

from geot2v.errors import SpecError


def check(kind: str, table: dict[str, str], name: str, field: str | None = None) -> None:
    """Refuse a ``name`` that ``table`` does not register, without importing anything: a typed error
    naming ``field`` (default ``kind``) with the near names."""
    if name not in table:
        near = difflib.get_close_matches(name, table, n=2)
        hint = f"; did you mean {' or '.join(near)}?" if near else ""
        raise SpecError(
            field or kind, f"unknown {kind} backend {name!r}{hint} (known: {', '.join(table)})"
        )


def resolve(kind: str, table: dict[str, str], name: str):
    """The class registered as ``name`` in ``table`` (``"module:Class"``), imported now; a typed
    error with suggestions."""
    check(kind, table, name)
    mod, cls = table[name].split(":")
    return getattr(importlib.import_module(mod), cls)


def build(kind: str, table: dict[str, str], name: str, weights_dir=None, **kw):
    """An instance of the class registered as ``name``, built with ``kw``; ``weights_dir`` goes to
    the classes whose constructor takes one (the backends with pretrained weights), and to no
    other."""
    cls = resolve(kind, table, name)
    if weights_dir is not None and "weights_dir" in inspect.signature(cls).parameters:
        kw.setdefault("weights_dir", weights_dir)
    return cls(**kw)
