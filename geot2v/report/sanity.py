"""The backend-sanity tables of the appendix, as pure functions of the panel table: static baselines
against MedianGS (``tab:static-collapse-ablation``, ``fig:image-static-proxy-ablation``) and CEMR's
sensitivity to the flow backend (``tab:flow-backend-ablation``), each broken down by the diagnostic
strata of :mod:`geot2v.report.strata`."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.stats import pearsonr

from geot2v.report.aggregate import _median, _spearman
from geot2v.report.strata import assign_strata, groups

#: the static proxies compared with MedianGS (E_med): panel column -> table column
STATIC_BASELINES = {
    "e_mean": "mean_collapse",
    "e_image_median": "image_median",
    "e_image_mean": "image_mean",
    "e_image_sharp": "image_sharp",
}


def table_static_baselines(df: pd.DataFrame) -> pd.DataFrame:
    """Per group: median E_med (MedianGS), median error of each static baseline, the median paired
    difference mean-collapse minus MedianGS; last row: each baseline's Spearman rho against MedianGS
    over every clip with both (the paper: 0.997 for mean-collapse, weak for the image proxies)."""
    have = {c: t for c, t in STATIC_BASELINES.items() if c in df}
    rows = []
    for name, g in groups(df, assign_strata(df)):
        e_med = pd.to_numeric(g["e_med"], errors="coerce")
        row = {"group": name, "n": int(e_med.notna().sum()), "median_gs": _median(e_med)}
        row |= {t: _median(g[c]) for c, t in have.items()}
        if "e_mean" in g:
            row["delta_mean_collapse"] = _median(
                pd.to_numeric(g["e_mean"], errors="coerce") - e_med
            )
        rows.append(row)
    rank = {"group": "Spearman rho vs MedianGS (all clips)", "n": np.nan, "median_gs": 1.0}
    for c, t in have.items():
        rank[t], n = _spearman(df["e_med"], df[c])
        rank["n"] = n if np.isnan(rank["n"]) else min(rank["n"], n)
    return pd.DataFrame(rows + [rank])


def cemr_backends(df: pd.DataFrame) -> list[str]:
    """The further flow backends whose CEMR the panel holds (``cemr_<backend>`` columns)."""
    return sorted(
        c.removeprefix("cemr_")
        for c in df.columns
        if c.startswith("cemr_") and pd.to_numeric(df[c], errors="coerce").notna().any()
    )


def _agreement(a: pd.Series, b: pd.Series) -> dict:
    a, b = pd.to_numeric(a, errors="coerce"), pd.to_numeric(b, errors="coerce")
    ok = a.notna() & b.notna()
    rho, n = _spearman(a[ok], b[ok])
    r = (
        float(pearsonr(a[ok], b[ok])[0])
        if n >= 3 and a[ok].std() > 0 and b[ok].std() > 0
        else float("nan")
    )
    sign = 100 * float((np.sign(a[ok]) == np.sign(b[ok])).mean()) if n else float("nan")
    done = 100 * float(ok.sum() / a.notna().sum()) if a.notna().any() else float("nan")
    return {
        "n": int(n),
        "spearman": rho,
        "pearson": r,
        "sign_agreement_pct": sign,
        "completion_pct": done,
    }


def table_flow_backends(df: pd.DataFrame) -> pd.DataFrame:
    """CEMR of the panel's flow backend against each further backend's CEMR on the same renders, per
    group: Spearman, Pearson, agreement of sign around zero, and the share of clips with a primary
    CEMR that the further backend completed; each row says which kind of pair it compares and the
    paper's row of the same pair, if any (a backend with no value at all, RAFT without its weights,
    has no row)."""
    primary = sorted(set(df.get("flow_backend", pd.Series(["?"])).astype(str)) - {""}) or ["?"]
    rows, strata = [], assign_strata(df)
    for b in cemr_backends(df):
        pair = {*primary, b}
        kind = (
            "learned vs classical"
            if pair & LEARNED_FLOWS and pair - LEARNED_FLOWS
            else "two learned flows"
            if pair <= LEARNED_FLOWS
            else "two classical flows"
        )
        paper = PAPER_A13.get(
            frozenset(pair), "no such row in the paper (it compares RAFT with Farneback and GMFlow)"
        )
        for name, g in groups(df, strata):
            rows.append(
                {
                    "comparison": f"{'/'.join(primary)} vs {b} CEMR",
                    "pair": kind,
                    "group": name,
                    **_agreement(g["cemr"], g[f"cemr_{b}"]),
                    "paper": paper,
                }
            )
    return pd.DataFrame(rows)


LEARNED_FLOWS = {"raft", "gmflow"}
#: the paper's A13 rows, by the pair of flows compared
PAPER_A13 = {
    frozenset({"raft", "farneback"}): "RAFT vs Farneback: Spearman 0.91, Pearson 0.90 (3840 clips)",
    frozenset(
        {"raft", "gmflow"}
    ): "RAFT vs GMFlow: Spearman 0.79, Pearson 0.80, sign 81% (100 clips)",
}
