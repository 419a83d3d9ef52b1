"""GeCo scores as an external comparison (Table A12's GeCo block, Table A15's GeCo column).

GeCo's evaluation writes one row per clip: ``clip_id, category, motion, depth, fused`` (the motion
and depth inconsistency scores and their fusion; higher is more inconsistent). :func:`read_geco_csv`
reads that layout into the panel's columns (``geco_category``, ``geco_motion``, ``geco_depth``,
``geco_fused``); :func:`merge_geco` joins it to a panel table by clip id.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from geot2v.errors import InputError

GECO_COLUMNS = ("clip_id", "category", "motion", "depth", "fused")
SCORES = ("motion", "depth", "fused")


def read_geco_csv(path) -> pd.DataFrame:
    """The GeCo scores of ``path`` as ``clip_id, geco_category, geco_motion, geco_depth,
    geco_fused``.

    Raises :class:`InputError` naming the file (and the row, where one is at fault) for a missing
    column, a duplicated clip id, or a score that is not a finite number."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such GeCo score file")
    try:
        df = pd.read_csv(path, dtype={"clip_id": str, "category": str}, keep_default_na=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as e:
        raise InputError(path, f"not a GeCo CSV ({e})") from None
    missing = [c for c in GECO_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(
            path,
            f"not in GeCo's layout ({', '.join(GECO_COLUMNS)}): no {', '.join(missing)} column",
        )
    empty = df.index[df["clip_id"].str.strip() == ""]
    if len(empty):
        raise InputError(path, f"row {int(empty[0]) + 2}: empty clip_id")
    dup = df["clip_id"][df["clip_id"].duplicated()]
    if len(dup):
        raise InputError(path, f"clip_id '{dup.iloc[0]}' appears more than once")
    for c in SCORES:
        v = pd.to_numeric(df[c], errors="coerce")
        bad = df.index[~np.isfinite(v.to_numpy(float))]
        if len(bad):
            i = int(bad[0])
            raise InputError(
                path, f"row {i + 2} ({df['clip_id'][i]}): {c} = {df[c][i]!r} is not a finite number"
            )
        df[c] = v.astype(float)
    return df[list(GECO_COLUMNS)].rename(columns={c: f"geco_{c}" for c in GECO_COLUMNS[1:]})


def merge_geco(panel: pd.DataFrame, geco: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """``panel`` with the GeCo columns of ``geco`` (a :func:`read_geco_csv` table) joined on
    ``clip_id``. The file is then the only source of GeCo scores (a panel clip it does not score has
    none, whatever the manifest said). Also returns how many panel clips the file scored.

    >>> p = pd.DataFrame({"clip_id": ["a", "b"], "geco_fused": [np.nan, 9.0]})
    >>> g = pd.DataFrame({"clip_id": ["b", "z"], "geco_category": ["x", "y"],
    ...                   "geco_motion": [1.0, 2.0], "geco_depth": [3.0, 4.0],
    ...                   "geco_fused": [0.5, 0.7]})
    >>> m, n = merge_geco(p, g)
    >>> n, m["geco_fused"].tolist()
    (1, [nan, 0.5])
    """
    cols = [c for c in geco.columns if c != "clip_id"]
    out = panel.drop(columns=[c for c in cols if c in panel.columns]).merge(
        geco, on="clip_id", how="left"
    )
    return out, int(panel["clip_id"].isin(set(geco["clip_id"])).sum())
