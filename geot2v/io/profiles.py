"""Reading ``profile.json`` back: the one reader, :func:`read_profile`, the inverse of
:func:`geot2v.profile.write_profile`. Every part of the package that looks at a finished (or failed,
or unfinished) profile goes through it, so a record is read as it was written: a
:class:`~geot2v.records.ClipProfile`, or a typed :class:`~geot2v.errors.InputError` that names the
file and what is wrong with it (not JSON, a NaN literal, a missing or an unknown key).
"""

from __future__ import annotations

import os

from geot2v.errors import InputError
from geot2v.io.atomic import read_json
from geot2v.records import ClipProfile, ProfileFormatError


def read_profile(path: str | os.PathLike) -> ClipProfile:
    """The profile stored at ``path``."""
    d = read_json(path, finite=True)
    if not isinstance(d, dict):
        raise InputError(path, f"not a profile (a JSON {type(d).__name__}, not an object)")
    try:
        return ClipProfile.from_dict(d)
    except ProfileFormatError as e:
        raise InputError(path, f"not a profile of this schema: {e}") from None
