"""Protocol-check tables: each protocol's profiles (``RUN/protocols/<name>/panel.parquet``, see
:mod:`geot2v.protocols`) paired clip by clip with the panel's own, broken down by the panel's
diagnostic strata (the paper's rows are fair-format strata whatever the protocol changed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from geot2v.io.atomic import read_parquet_table
from geot2v.report.aggregate import _median, _spearman, active, gated
from geot2v.report.strata import LOW_MOTION, STRATA, assign_strata, groups

#: Table A14's "activated-like" rule, in the panel's primary distance (the paper's numbers are
#: LPIPS): a DeformableGS drop of at least ``fit_drop``, a relaxed gap of at least ``gap``, relaxed
#: E_fit < E_med
ACTIVATED = {"fit_drop": 0.05, "gap": 0.15}


def read_protocols(run: Path) -> dict[str, pd.DataFrame]:
    """The collected table of every protocol check of ``run``, by name."""
    return {
        p.parent.name: read_parquet_table(p)
        for p in sorted(Path(run).glob("protocols/*/panel.parquet"))
    }


def paired(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """The protocol's rows joined to the panel's by clip id (protocol columns suffixed ``_p``), with
    the panel's stratum of each clip."""
    b = base.assign(stratum=assign_strata(base))
    return b.merge(
        proto.add_suffix("_p").rename(columns={"clip_id_p": "clip_id"}), on="clip_id", how="inner"
    )


def _num(d: pd.DataFrame, c: str) -> pd.Series:
    return pd.to_numeric(d[c], errors="coerce")


def table_heldout(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """``tab:protocol-checks``' held-out rows: clips the interleaved fit completed, and full-fit
    against held-out E_med (Spearman), with both medians."""
    d = paired(base[base["ok"].astype(bool)], proto)
    ok = d["ok_p"].astype(bool)
    rho, n = _spearman(d["e_med"][ok], d["e_med_p"][ok])
    return pd.DataFrame(
        [
            {
                "check": "Held-out protocol",
                "metric": "successful clips",
                "value": f"{int(ok.sum())}/{len(d)}",
                "n": len(d),
            },
            {"check": "Full fit vs held-out", "metric": "E_med Spearman rho", "value": rho, "n": n},
            {
                "check": "Full fit",
                "metric": "median E_med (all frames)",
                "value": _median(d["e_med"][ok]),
                "n": n,
            },
            {
                "check": "Held-out",
                "metric": "median E_med (held-out frames)",
                "value": _median(d["e_med_p"][ok]),
                "n": n,
            },
        ]
    )


def table_capacity_stress(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """Table A14: per group, mean DeformableGS and MedianGS residual drops (panel minus relaxed),
    mean relaxed gap, deformation-energy ratio (relaxed / panel), and the activated-like clips
    (:data:`ACTIVATED`)."""
    d = paired(base[base["ok"].astype(bool)], proto)
    d = d[d["ok_p"].astype(bool)]
    fit_drop, med_drop = (
        _num(d, "e_fit") - _num(d, "e_fit_p"),
        _num(d, "e_med") - _num(d, "e_med_p"),
    )
    gap = _num(d, "sf_gap_p")
    act = (
        (fit_drop >= ACTIVATED["fit_drop"])
        & (gap >= ACTIVATED["gap"])
        & (_num(d, "e_fit_p") < _num(d, "e_med_p"))
    )
    ratio = _num(d, "e_deform_p") / _num(d, "e_deform").replace(0, np.nan)
    rows = []
    for name, g in groups(d, d["stratum"], "Overall stratified subset"):
        i = g.index
        rows.append(
            {
                "group": name,
                "n": len(g),
                "fit_drop": float(fit_drop[i].mean()),
                "med_drop": float(med_drop[i].mean()),
                "relaxed_gap": float(gap[i].mean()),
                "deform_energy_ratio": float(ratio[i].mean()),
                "activated": int(act[i].sum()),
                "activated_pct": 100.0 * float(act[i].mean()) if len(g) else np.nan,
            }
        )
    return pd.DataFrame(rows)


def table_static_3dgs(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """The direct static 3DGS baseline against MedianGS per group: medians of E_med (MedianGS from
    the flexible fit) and of the static fit's own error, their paired difference, and Spearman
    between them."""
    d = paired(base[base["ok"].astype(bool)], proto)
    d = d[d["ok_p"].astype(bool)]
    rows = []
    for name, g in groups(d, d["stratum"]):
        rho, n = _spearman(g["e_med"], g["e_fit_p"])
        rows.append(
            {
                "group": name,
                "n": n,
                "median_gs": _median(g["e_med"]),
                "static_3dgs": _median(g["e_fit_p"]),
                "delta_static_3dgs": _median(_num(g, "e_fit_p") - _num(g, "e_med")),
                "spearman": rho,
            }
        )
    return pd.DataFrame(rows)


def table_camera_sanity(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """``tab:colmap-ba-sanity``: per stratum of the panel, how the second camera backend fares:
    share with a model, share registering at least 75% of the frames, median registered share,
    reprojection error and 3D points, beside the panel's median E_med."""
    d = paired(base[base["ok"].astype(bool)], proto)
    rows = []
    for name, g in groups(d, d["stratum"]):
        reg = _num(g, "frac_registered_p")
        rows.append(
            {
                "stratum": name,
                "n": len(g),
                "camera_ok_pct": 100.0 * float(g["camera_ok_p"].astype(bool).mean()),
                "reg75_pct": 100.0 * float((reg >= 0.75).mean()),
                "median_reg_pct": 100.0 * _median(reg),
                "reprojection_px": _median(g["reprojection_error_p"]),
                "points3d": _median(g["n_points_p"]),
                "e_med": _median(g["e_med"]),
            }
        )
    return pd.DataFrame(rows)


def table_native_checks(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """``tab:protocol-checks``' native-format rows: clips the native-format profile completed, and
    fair against native format by Spearman on E_med (static reconstruction) and on apparent flow and
    camera turn (the motion context), each over the clips both completed."""
    d = paired(base[base["ok"].astype(bool)], proto)
    ok = d["ok_p"].astype(bool)
    rows = [
        {
            "check": "Native-format protocol",
            "metric": "successful clips",
            "value": f"{int(ok.sum())}/{len(d)}",
            "n": len(d),
        }
    ]
    for col, what in (
        ("e_med", "E_med"),
        ("flow", "apparent flow F_orig"),
        ("turn", "camera turn"),
    ):
        rho, n = _spearman(d[col][ok], d[f"{col}_p"][ok])
        rows.append(
            {
                "check": "Native vs fair format",
                "metric": f"{what} Spearman rho",
                "value": rho,
                "n": n,
            }
        )
    return pd.DataFrame(rows)


UNDER_ACQ, NONE, FAILED = "Under-acq.", "(none)", "(failed)"


def reversal_groups(df: pd.DataFrame, cemr: bool = True) -> pd.Series:
    """Table A16's group of every clip: Under-acq. (the active gate decided against it), else its
    quantile stratum, else ``(none)``; the stress read without CEMR when ``cemr`` is false."""
    g = assign_strata(df, cemr=cemr).replace({LOW_MOTION: ""})
    g[gated(df) & ~active(df)] = UNDER_ACQ
    return g.replace({"": NONE})


def table_native_reversal(base: pd.DataFrame, proto: pd.DataFrame) -> pd.DataFrame:
    """Table A16: the clips both formats profiled, counted by their fair-format group (rows) against
    their native-format group (columns), both by :func:`reversal_groups` over each table's own
    clips; the native groups are read without CEMR as the paper's are (E_med and Delta_stat only),
    and a native profile that failed is its own column. The paper's "native low-motion" column is
    our native Under-acq."""
    done = base[base["ok"].astype(bool)]
    fair = reversal_groups(done)
    p_ok = proto[proto["ok"].astype(bool)]
    native = pd.Series(reversal_groups(p_ok, cemr=False).values, index=p_ok["clip_id"].astype(str))
    ids = done["clip_id"].astype(str)
    in_proto = ids.isin(set(proto["clip_id"].astype(str)))  # profiled natively, ok or not
    col = ids.map(native).fillna(FAILED)
    order = [UNDER_ACQ] + [s.name for s in STRATA] + [NONE]
    rows = [
        {
            "fair_group": r,
            "n": int(sel.sum()),
            **{f"native {c}": int((col[sel] == c).sum()) for c in order + [FAILED]},
        }
        for r in order
        if (sel := (fair == r) & in_proto).any()
    ]
    return pd.DataFrame(
        rows, columns=["fair_group", "n"] + [f"native {c}" for c in order + [FAILED]]
    )


#: the report's tables of each protocol: (table name, function of the panel's and the protocol's
#: tables)
TABLES = {
    "heldout": (("protocol_heldout", table_heldout),),
    "capacity_stress": (("protocol_tableA14_capacity_stress", table_capacity_stress),),
    "static_3dgs": (("protocol_static_3dgs", table_static_3dgs),),
    "colmap_incremental": (("protocol_colmap_incremental", table_camera_sanity),),
    "native_format": (
        ("protocol_native_checks", table_native_checks),
        ("protocol_tableA16_native_reversal", table_native_reversal),
    ),
}


def with_protocol_flows(base: pd.DataFrame, protocols: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """``base`` with the further flow backends' CEMR of the ``flow_backends`` protocol (same
    renders)."""
    fb = protocols.get("flow_backends")
    if fb is None:
        return base
    cols = [c for c in fb.columns if c.startswith("cemr_") and c not in base.columns]
    return base.merge(fb[["clip_id"] + cols], on="clip_id", how="left") if cols else base
