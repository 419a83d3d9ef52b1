"""Diagnostic strata, backend-sanity tables, A15's median-flow column and A12's GeCo block, each
held to values computed by hand on a small made-up panel."""

import numpy as np
import pandas as pd
import pytest

from geot2v.io.geco import merge_geco, read_geco_csv
from geot2v.report import aggregate as A
from geot2v.report import sanity
from geot2v.report.strata import LOW_MOTION, assign_strata, stratum_bounds, table_strata


def _active(**cols):
    n = len(next(iter(cols.values())))
    base = {
        "model": "m",
        "prompt_id": [f"p{i}" for i in range(n)],
        "gated": True,
        "active": True,
        "ok": True,
        "flags": "",
        "frac_posed": 1.0,
        "camera_confidence": 1.0,
        "flow": 2.0,
        "turn": 90.0,
        "e_deform": 0.1,
        "flow_threshold": 0.5,
    }
    return pd.DataFrame({**base, **cols})


def test_strata_follow_their_quantile_rules_in_order_of_precedence():
    # eight active clips: E_med 0.1..0.8, CEMR 0.9..0.2, one large gap (clip 7). Percentile ranks
    # give a combined stress of (2(i+1)/8 + 0.5)/3 for i < 7 (the seven tied gaps rank 0.5) and 1
    # for clip 7: 0.25, 0.333, 0.417, 0.5, 0.583, 0.667, 0.75, 1.0.
    df = _active(
        e_med=[0.1 * (i + 1) for i in range(8)],
        cemr=[0.9 - 0.1 * i for i in range(8)],
        sf_gap=[0.0] * 7 + [1.0],
    )
    # two gated, inactive clips: one under the flow threshold (low motion), one over it; one never
    # gated
    extra = _active(
        e_med=[0.5] * 3,
        cemr=[0.5] * 3,
        sf_gap=[0.0] * 3,
        flow=[0.1, 2.0, 0.1],
        active=False,
        gated=[True, True, False],
    )
    df = pd.concat([df, extra], ignore_index=True)
    b = stratum_bounds(df)
    # q90 of seven 0s and a 1: 0.3 of the way to 1
    assert b["Deformation-stress"] == pytest.approx(0.3)
    assert b["High-reconstruction-stress"] == pytest.approx(2 / 3 + 0.25 * (0.75 - 2 / 3))
    assert b["Low-static-error"] == pytest.approx(0.275)
    assert b["Low-stress"] == pytest.approx(1 / 3 + 0.75 * (5 / 12 - 1 / 3))
    s = assign_strata(df).tolist()
    # clip 7 is deformation-stress before high-stress; clips 0, 1 low-static-error before low-stress
    # (which is then empty); clip 8 low motion; clips 9 (moving but inactive) and 10 (never gated)
    # none
    assert s == (
        ["Low-static-error"] * 2
        + [""] * 4
        + ["High-reconstruction-stress", "Deformation-stress"]
        + [LOW_MOTION, "", ""]
    )
    t = table_strata(df).set_index("stratum")
    assert (
        t.loc["Low-stress", "n"] == 0 and t.loc[LOW_MOTION, "n"] == 1 and t.loc["(none)", "n"] == 6
    )
    assert t.loc[LOW_MOTION, "bound"] == "< 0.5" and t["n"].sum() == len(df)


def test_static_baselines_against_mediangs():
    df = _active(
        e_med=[0.1, 0.2, 0.3, 0.4],
        cemr=[0.5] * 4,
        sf_gap=[0.0] * 4,
        e_mean=[0.11, 0.21, 0.31, 0.41],
        e_image_median=[0.4, 0.3, 0.2, 0.1],
    )
    t = sanity.table_static_baselines(df)
    whole = t[t["group"] == "All"].iloc[0]
    assert whole["n"] == 4 and whole["median_gs"] == pytest.approx(0.25)
    assert whole["mean_collapse"] == pytest.approx(0.26) and whole[
        "delta_mean_collapse"
    ] == pytest.approx(0.01)
    rho = t.iloc[-1]
    assert rho["mean_collapse"] == pytest.approx(1.0) and rho["image_median"] == pytest.approx(-1.0)
    assert "image_mean" not in t  # a proxy the panel does not hold is not a column


def test_flow_backend_agreement_statistics():
    # Spearman of ranks [2,3,4,1] and [3,1.5,4,1.5]: 3/sqrt(5 * 4.5); Pearson 0.0675/sqrt(0.0875 *
    # 0.1075); signs agree on 3 of 4; DIS completed 4 of the 5 clips with a Farneback CEMR
    df = _active(
        e_med=[0.1] * 5,
        sf_gap=[0.0] * 5,
        flow_backend="farneback",
        cemr=[0.1, 0.2, 0.3, -0.1, 0.4],
        cemr_dis=[0.2, 0.1, 0.5, 0.1, np.nan],
    )
    assert sanity.cemr_backends(df) == ["dis"]
    r = sanity.table_flow_backends(df).set_index("group").loc["All"]
    assert r["comparison"] == "farneback vs dis CEMR" and r["n"] == 4
    assert r["spearman"] == pytest.approx(3 / np.sqrt(22.5))
    assert r["pearson"] == pytest.approx(0.0675 / np.sqrt(0.0875 * 0.1075))
    assert r["sign_agreement_pct"] == pytest.approx(75.0) and r["completion_pct"] == pytest.approx(
        80.0
    )
    # two classical flows: named so, and not set beside the paper's RAFT rows
    assert r["pair"] == "two classical flows" and r["paper"].startswith("no such row in the paper")
    raft = sanity.table_flow_backends(df.assign(cemr_raft=[0.1, 0.2, 0.3, -0.1, 0.4]))
    row = raft[(raft["comparison"] == "farneback vs raft CEMR") & (raft["group"] == "All")].iloc[0]
    assert row["pair"] == "learned vs classical" and "0.91" in row["paper"]
    assert "raft" not in sanity.cemr_backends(df.assign(cemr_raft=np.nan))  # no weights, no row


def test_a15_median_flow_column_counts_the_worst_quartile():
    df = _active(
        e_med=[0.1] * 4, cemr=[0.5] * 4, sf_gap=[0.0] * 4, flow_med_residual=[1.0, 2.0, 3.0, 4.0]
    )
    df = pd.concat([df, df.assign(model="n", flow_med_residual=[0.0] * 4)], ignore_index=True)
    t = A.table_a15(df).set_index("model")  # the panel's q75 of [0, 0, 0, 0, 1, 2, 3, 4] is 2.25
    assert t.loc["m", "med_flow"] == 2 and t.loc["n", "med_flow"] == 0
    assert "med_flow" not in A.table_a15(df.drop(columns="flow_med_residual"))


def _geco_panel(tmp_path):
    ids = [f"c{i}" for i in range(8)]
    df = _active(
        clip_id=ids,
        e_med=[0.9, 0.1, 0.5, 0.4, 0.3, 0.6, 0.2, 0.15],
        cemr=[0.5, 0.9, 0.4, 0.3, 0.2, 0.1, 0.6, 0.95],
        sf_gap=[0.2, 0.01, 0.3, 0.4, 0.5, 0.6, 0.25, 0.02],
    )
    csv = tmp_path / "geco.csv"
    pd.DataFrame(
        {
            "clip_id": ids[::-1],
            "category": "indoor",
            "motion": 1.0,
            "depth": 2.0,
            "fused": [8.0, 7, 6, 5, 4, 3, 2, 1],
        }
    ).to_csv(csv, index=False)
    return df, csv


def test_a12_geco_block_on_hand_computed_quartiles(tmp_path):
    df, csv = _geco_panel(tmp_path)
    df, n = merge_geco(df, read_geco_csv(csv))
    assert n == 8 and df["geco_fused"].tolist() == [1.0, 2, 3, 4, 5, 6, 7, 8]
    t = A.table_a12(df).set_index("comparison")
    # ranks of E_med [8,1,6,5,4,7,3,2] against GeCo [1..8]: sum d^2 = 114, rho = 1 - 6 * 114 / (8 *
    # 63)
    assert t.loc["GeCo fused vs e_med", "value"] == pytest.approx(1 - 6 * 114 / 504)
    # quartiles of 2: low GeCo = c0, c1; c0 has the worst E_med; the two most stressed (rank sums
    # 23, 18) are c5, c4; high GeCo = c6, c7, and c7 is in the best quartile of all three
    # diagnostics (with c1)
    assert t.loc["low GeCo with any worst-quartile diagnostic", "value"] == "1/2"
    assert t.loc["low GeCo with worst-quartile combined stress", "value"] == "0/2"
    assert t.loc["high GeCo with all-three-good diagnostics", "value"] == "1/2"
    f = A.table_a15(df).set_index("model")
    assert f.loc["m", "geco"] == 2  # GeCo >= its q75 (6.25): c6, c7
