"""How the fields of a config enter its hash: every field declares it.

A config hash (``provenance.config_hash``, the stage-cache keys, the hash a validation vouches for)
must change exactly when results can change. Each config dataclass (``Preset``, ``TrainConfig``,
``GateConfig``, ``FairFormat``) therefore carries a ``HASHED`` class table naming every one of its
fields with one of three roles:

``RESULT``
    the field changes what a run computes: always hashed.
``LABEL``
    the field names or describes (a preset's name and description): hashed, so a renamed preset
    is a new configuration, though its numbers are the same.
``Later(neutral)``
    the field was added after results were cached and, at ``neutral``, reproduces the behaviour from
    before it existed: it is left out of the hash at that value (earlier runs resume, committed
    validations keep vouching) and hashed at any other value.

:func:`config_dict` refuses a config with an undeclared field, and ``tests/geot2v/test_config.py``
finds the fields by introspection, so a field cannot be added without deciding its role.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class C:
...     a: int = 1
...     fast: bool = False
...     HASHED = {"a": RESULT, "fast": Later(False)}
>>> config_dict(C())
{'a': 1}
>>> config_dict(C(fast=True))
{'a': 1, 'fast': True}
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

RESULT = "result"
LABEL = "label"


@dataclass(frozen=True)
class Later:
    """A field hashed only away from ``neutral``, the value that reproduces results from before
    it."""

    neutral: Any


def hash_roles(cls) -> dict:
    """The declared role of every field of config dataclass ``cls``; raises naming undeclared
    ones."""
    roles = getattr(cls, "HASHED", None)
    names = [f.name for f in dataclasses.fields(cls)]
    missing = [n for n in names if not isinstance(roles, dict) or n not in roles]
    extra = sorted(set(roles or {}) - set(names))
    if missing or extra:
        raise TypeError(
            f"{cls.__qualname__}.HASHED must declare every field's hash role (RESULT, LABEL or "
            f"Later(neutral)): undeclared {missing}" + (f", unknown {extra}" if extra else "")
        )
    for n, r in roles.items():
        if not (r in (RESULT, LABEL) or isinstance(r, Later)):
            raise TypeError(
                f"{cls.__qualname__}.HASHED[{n!r}] = {r!r} is not RESULT, LABEL or Later(...)"
            )
    return roles


def config_dict(obj) -> dict:
    """The fields of config ``obj`` as they enter hashes: nested configs likewise, ``Later`` fields
    at their neutral value left out."""
    roles = hash_roles(type(obj))
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        role = roles[f.name]
        if isinstance(role, Later) and v == role.neutral:
            continue
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            v = config_dict(v)
        out[f.name] = v
    return out


def stage_versions_label(versions: dict) -> str:
    """A stage -> version table in one canonical line (a panel column, a validation's words): which
    code made a result, beside the config hash that says which settings did.

    >>> stage_versions_label({"flow": 2, "ingest": 1})
    'flow=2,ingest=1'
    """
    return ",".join(f"{k}={versions[k]}" for k in sorted(versions))


def parse_stage_versions(label: str) -> dict:
    """:func:`stage_versions_label`'s inverse (``{}`` for an empty label).

    >>> parse_stage_versions("flow=2,ingest=1")
    {'flow': 2, 'ingest': 1}
    """
    return {k: int(v) for k, v in (p.split("=", 1) for p in str(label).split(",") if "=" in p)}
