"""The diagnostic strata of the backend-sanity tables, as data.

The paper breaks its sanity checks (COLMAP/BA, MASt3R, static collapse, flow backends) down by five
"descriptive diagnostic strata rather than method outputs": Low-static-error and Low-motion are
score-based reference subsets, Low-stress has comparatively mild reconstruction diagnostics,
Deformation-stress was selected for large flexible-vs-static behaviour, High-reconstruction-stress
holds active clips with high static reconstruction stress. It gives no thresholds; ours are the
quantiles in :data:`STRATA`, taken over the panel's active clips (one panel, one reference), and the
low-motion one is the active gate's own flow threshold of the preset that profiled the clip.

A clip belongs to at most one stratum: the first in :data:`STRATA` whose rule it meets (the paper's
strata are disjoint: 23 + 23 + 20 + 10 + 24 = 100 clips).
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from geot2v.report.aggregate import active, gated, sanity_clips, stress_rank


@dataclass(frozen=True)
class Stratum:
    """One diagnostic stratum: its name in the tables, the panel column it is read from, the side
    (``low``/``high``) and the quantile of that column over the active clips that bounds it."""

    name: str
    column: str  # "stress" is the equal-weight rank average of E_med, -CEMR and Delta_stat
    side: str
    quantile: float
    doc: str


#: in order of precedence; Low-motion is not a quantile rule (see :func:`assign_strata`)
STRATA = (
    Stratum(
        "Deformation-stress",
        "sf_gap",
        "high",
        0.90,
        "active, static-vs-flexible gap in the top decile",
    ),
    Stratum(
        "High-reconstruction-stress",
        "stress",
        "high",
        0.75,
        "active, combined stress in the top quartile",
    ),
    Stratum("Low-static-error", "e_med", "low", 0.25, "active, E_med in the bottom quartile"),
    Stratum("Low-stress", "stress", "low", 0.25, "active, combined stress in the bottom quartile"),
)
LOW_MOTION = (
    "Low-motion"  # gated and F_orig under the gate's flow threshold (the recorded preset's)
)
ORDER = tuple(s.name for s in STRATA) + (LOW_MOTION,)  # the rows of every sanity table


def _columns(df: pd.DataFrame, cemr: bool = True) -> dict[str, pd.Series]:
    """The columns the strata are read from, over the active clips (NaN elsewhere); the stress
    without CEMR when ``cemr`` is false."""
    act = active(df)
    num = {c: pd.to_numeric(df[c], errors="coerce").where(act) for c in ("e_med", "sf_gap")}
    num["stress"] = pd.Series(float("nan"), index=df.index)
    if act.any():
        num["stress"].loc[act] = stress_rank(df[act], cemr)
    return num


def _bounds(num: dict[str, pd.Series]) -> dict[str, float]:
    return {s.name: float(num[s.column].quantile(s.quantile)) for s in STRATA}


def stratum_bounds(df: pd.DataFrame) -> dict[str, float]:
    """Each quantile stratum's bound on its column over the panel's active clips (NaN: no active
    clip)."""
    return _bounds(_columns(df))


def assign_strata(df: pd.DataFrame, cemr: bool = True) -> pd.Series:
    """The stratum of every clip of the panel table (``""``: none), by :data:`STRATA` and Low-motion
    (``cemr=False``: the stress read without CEMR, Table A16's native-format proxy)."""
    return _assign(df, cemr)[0]


def _assign(df: pd.DataFrame, cemr: bool = True) -> tuple[pd.Series, dict[str, float]]:
    """The strata and the bounds they were cut at, both from the same columns (the stress with or
    without CEMR), so that a table never prints bounds of one reading beside strata of the other."""
    out = pd.Series("", index=df.index, dtype=object)
    num = _columns(df, cemr)
    bounds = _bounds(num)
    for s in STRATA:
        col = num[s.column]
        member = (col >= bounds[s.name]) if s.side == "high" else (col <= bounds[s.name])
        out[member.fillna(False) & (out == "")] = s.name
    if "flow_threshold" in df:
        flow, thr = (pd.to_numeric(df[c], errors="coerce") for c in ("flow", "flow_threshold"))
        out[gated(df) & (flow < thr) & (out == "")] = LOW_MOTION
    return out, bounds


def groups(df: pd.DataFrame, strata: pd.Series, first: str = "All"):
    """``(first, every row)``, then ``(stratum, its rows)`` for each stratum of ``strata`` (aligned
    with ``df``) that has clips, in :data:`ORDER`: the rows of every sanity table."""
    yield first, df
    for name in ORDER:
        if (strata == name).any():
            yield name, df[strata == name]


def table_strata(df: pd.DataFrame) -> pd.DataFrame:
    """The strata of the panel: rule, column, bound and number of clips, in :data:`ORDER`."""
    strata, bounds = _assign(df)
    rows = [
        {
            "stratum": s.name,
            "rule": s.doc,
            "column": s.column,
            "bound": f"{'>=' if s.side == 'high' else '<='} q{round(100 * s.quantile)} = "
            f"{bounds[s.name]:.4g}",
            "n": int((strata == s.name).sum()),
        }
        for s in STRATA
    ]
    thr = sorted(
        set(
            pd.to_numeric(
                df.get("flow_threshold", pd.Series(dtype=float)), errors="coerce"
            ).dropna()
        )
    )
    rows.append(
        {
            "stratum": LOW_MOTION,
            "rule": "gated, apparent flow under the gate's threshold",
            "column": "flow",
            "bound": "< " + "/".join(f"{t:g}" for t in thr) if thr else "no flow_threshold column",
            "n": int((strata == LOW_MOTION).sum()),
        }
    )
    rows.append(
        {
            "stratum": "(none)",
            "rule": "in no stratum",
            "column": "",
            "bound": "",
            "n": int((strata == "").sum()),
        }
    )
    return pd.DataFrame(rows)


def stratified_subset(panel: pd.DataFrame, per_stratum: int, seed: int = 0) -> list[str]:
    """Clip ids of up to ``per_stratum`` completed clips of each diagnostic stratum of ``panel`` (a
    seeded random draw within each stratum), in stratum order: the subset a protocol check profiles.
    The strata are those the report reads the protocol by: of the model clips (the controls of a
    panel of controls)."""
    done = sanity_clips(panel)
    done = done[done["ok"].astype(bool)]
    strata = assign_strata(done)
    out = []
    for name in ORDER:
        ids = done["clip_id"][strata == name].astype(str)
        out += sorted(ids.sample(min(per_stratum, len(ids)), random_state=seed)) if len(ids) else []
    return out
