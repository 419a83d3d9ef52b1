"""``geot2v schema [FILES]``: the profile.json JSON Schema, or a check of profile files against
it."""

from __future__ import annotations

import json
from pathlib import Path

from geot2v.io.atomic import read_json
from geot2v.schema import PROFILE_SCHEMA, validate


def add(sub) -> None:
    """``geot2v schema [FILES]``."""
    sc = sub.add_parser(
        "schema", help="print the profile.json JSON Schema, or check profile files against it"
    )
    sc.add_argument("files", nargs="*")
    sc.set_defaults(fn=run)


def run(a) -> int:
    """Print the profile.json JSON Schema, or check profile files against it (exit 1 on a
    violation)."""
    if not a.files:
        print(json.dumps(PROFILE_SCHEMA, indent=2))
        return 0
    bad = 0
    for f in a.files:
        errors = validate(read_json(Path(f)))
        bad += bool(errors)
        print(f"{f}: " + ("valid" if not errors else f"{len(errors)} violation(s)"))
        for e in errors[:20]:
            print("  " + e)
    return 1 if bad else 0
