"""Protocol-check tables on hand-made panel and protocol tables with known answers."""

import numpy as np
import pandas as pd
import pytest

from geot2v.report import protocols as P
from geot2v.report.strata import stratified_subset


def _panel(n=8, **cols):
    base = {
        "clip_id": [f"c{i}" for i in range(n)],
        "model": "m",
        "ok": True,
        "gated": True,
        "active": True,
        "flow": 2.0,
        "flow_threshold": 0.5,
        "e_med": [0.1 * (i + 1) for i in range(n)],
        "cemr": [0.9 - 0.1 * i for i in range(n)],
        "sf_gap": [0.0] * (n - 1) + [1.0],
        "e_fit": 0.05,
        "e_deform": 1.0,
    }
    return pd.DataFrame({**base, **cols})


def test_heldout_rows_pair_clips_and_rank_them():
    base = _panel()
    proto = _panel(e_med=[0.11, 0.25, 0.31, 0.5, 0.45, 0.61, 0.72, 0.9], ok=[True] * 7 + [False])
    t = P.table_heldout(base, proto).set_index("metric")
    assert t.loc["successful clips", "value"] == "7/8"
    # held-out ranks of the seven completed: 1 2 3 5 4 6 7 -> sum d^2 = 2, rho = 1 - 6 * 2 / (7 *
    # 48)
    assert t.loc["E_med Spearman rho", "value"] == pytest.approx(1 - 12 / 336)
    assert t.loc["median E_med (held-out frames)", "value"] == pytest.approx(0.45)


def test_capacity_stress_counts_activated_like_clips():
    base = _panel(
        n=4,
        e_fit=[0.3, 0.3, 0.3, 0.3],
        e_med=[0.5, 0.5, 0.5, 0.5],
        sf_gap=[0.2] * 4,
        e_deform=[1.0] * 4,
    )
    # clips 0 and 3: fit drop 0.1, relaxed gap 0.2 (activated); clip 1: drop 0.01; clip 2: gap 0.1
    proto = _panel(
        n=4, e_fit=[0.2, 0.29, 0.2, 0.2], e_med=[0.4, 0.49, 0.3, 0.4], e_deform=[2.0, 2.0, 4.0, 0.0]
    )
    proto["sf_gap"] = proto["e_med"] - proto["e_fit"]
    r = P.table_capacity_stress(base, proto).iloc[0]
    assert r["n"] == 4 and r["activated"] == 2 and r["activated_pct"] == pytest.approx(50.0)
    assert r["fit_drop"] == pytest.approx((0.1 + 0.01 + 0.1 + 0.1) / 4)
    assert r["med_drop"] == pytest.approx((0.1 + 0.01 + 0.2 + 0.1) / 4)
    assert r["relaxed_gap"] == pytest.approx((0.2 + 0.2 + 0.1 + 0.2) / 4)
    assert r["deform_energy_ratio"] == pytest.approx(2.0)


def test_static_3dgs_and_camera_sanity_by_stratum():
    base = _panel()
    proto = _panel(
        e_fit=[0.2 * (i + 1) for i in range(8)],
        frac_registered=[1, 1, 0.5, 0.8, 0, 1, 1, 0.7],
        camera_ok=[True] * 4 + [False] + [True] * 3,
        reprojection_error=0.5,
        n_points=100.0,
    )
    s = P.table_static_3dgs(base, proto).set_index("group").loc["All"]
    assert s["spearman"] == pytest.approx(1.0) and s["delta_static_3dgs"] == pytest.approx(0.45)
    c = P.table_camera_sanity(base, proto).set_index("stratum")
    assert c.loc["All", "camera_ok_pct"] == pytest.approx(87.5) and c.loc[
        "All", "reg75_pct"
    ] == pytest.approx(62.5)
    assert c.loc["Low-static-error", "n"] == 2 and c.loc[
        "Low-static-error", "median_reg_pct"
    ] == pytest.approx(100.0)
    assert c.loc["All", "median_reg_pct"] == pytest.approx(90.0)


def test_flow_backend_protocol_columns_join_the_panel_and_subsets_are_stratified():
    base = _panel()
    fb = base[["clip_id", "cemr"]].assign(cemr_dis=np.linspace(0, 1, 8))
    assert P.with_protocol_flows(base, {"flow_backends": fb})["cemr_dis"].tolist() == list(
        np.linspace(0, 1, 8)
    )
    ids = stratified_subset(base, 1)
    # one clip of each non-empty stratum: Deformation-stress c7, High-stress c6, Low-static-error c0
    # or c1
    assert len(ids) == 3 and ids[:2] == ["c7", "c6"] and ids[2] in ("c0", "c1")
    assert stratified_subset(base, 1) == ids  # seeded


def test_native_format_checks_pair_and_rank_the_clips():
    base = _panel(turn=[10.0 * i for i in range(8)], flow=[1.0 + i for i in range(8)])
    # native: clip 7 failed; E_med ranks of the other seven swap clips 3 and 4; flow and turn keep
    # their order
    proto = _panel(
        e_med=[0.1, 0.2, 0.3, 0.5, 0.4, 0.6, 0.7, 0.8],
        ok=[True] * 7 + [False],
        turn=[20.0 * i for i in range(8)],
        flow=[2.0 + 3 * i for i in range(8)],
    )
    t = P.table_native_checks(base, proto).set_index("metric")
    assert t.loc["successful clips", "value"] == "7/8"
    assert t.loc["E_med Spearman rho", "value"] == pytest.approx(1 - 6 * 2 / (7 * 48))
    assert t.loc["apparent flow F_orig Spearman rho", "value"] == pytest.approx(1.0)
    assert (
        t.loc["camera turn Spearman rho", "value"] == pytest.approx(1.0)
        and t.loc["camera turn Spearman rho", "n"] == 7
    )


def test_native_reversal_counts_fair_groups_against_native_ones():
    """Ten clips, c0 and c1 under-acquired in the fair format, the rest ranked by E_med (gap zero
    but for c9). Natively c0 turns active and c2 is gated out, c9 failed, c8 was not profiled."""
    n = 10
    e = [0.1 * (i + 1) for i in range(n)]
    fair = _panel(
        n, active=[False, False] + [True] * 8, e_med=e, cemr=0.5, sf_gap=[0.0] * (n - 1) + [1.0]
    )
    native = _panel(
        n,
        active=[True, False, False] + [True] * 7,
        e_med=e,
        cemr=[0.9] + [0.1] * (n - 1),
        sf_gap=[0.001 * i for i in range(n - 1)] + [1.0],
        ok=[True] * 9 + [False],
    ).drop(index=8)
    # fair, over the active c2..c9: gap q90 = 0.3 -> Deformation c9; stress (ranks of E_med, gap,
    # -CEMR) q75 = 0.6146 -> High c8; E_med q25 = 0.475 -> Low-static-error c2, c3; Low-stress (q25
    # 0.469) only holds c2, c3 again; c4-c7 in none
    assert P.reversal_groups(fair).tolist() == ["Under-acq."] * 2 + ["Low-static-error"] * 2 + [
        "(none)"
    ] * 4 + ["High-reconstruction-stress", "Deformation-stress"]
    # native, over the active c0, c3-c7, stress without CEMR = rank / 6: gap q90 -> c7; stress q75
    # -> c6; E_med q25 = 0.425 -> c0, c3; c4, c5 in none; c1, c2 gated out
    ok = native[native["ok"]]
    assert P.reversal_groups(ok, cemr=False).tolist() == [
        "Low-static-error",
        "Under-acq.",
        "Under-acq.",
        "Low-static-error",
        "(none)",
        "(none)",
        "High-reconstruction-stress",
        "Deformation-stress",
    ]
    t = P.table_native_reversal(fair, native).set_index("fair_group")
    # no c8 row
    assert t.index.tolist() == [
        "Under-acq.",
        "Deformation-stress",
        "Low-static-error",
        "(none)",
    ]
    assert t["n"].tolist() == [2, 1, 2, 4] and int(t.drop(columns="n").to_numpy().sum()) == 9
    assert (
        t.loc["Under-acq.", "native Low-static-error"] == 1
        and t.loc["Under-acq.", "native Under-acq."] == 1
    )
    assert (
        t.loc["Low-static-error", "native Under-acq."] == 1
        and t.loc["Low-static-error", "native Low-static-error"] == 1
    )
    assert t.loc["(none)"].drop("n").to_dict() == {
        "native Under-acq.": 0,
        "native Deformation-stress": 1,
        "native High-reconstruction-stress": 1,
        "native Low-static-error": 0,
        "native Low-stress": 0,
        "native (none)": 2,
        "native (failed)": 0,
    }
    assert t.loc["Deformation-stress", "native (failed)"] == 1
