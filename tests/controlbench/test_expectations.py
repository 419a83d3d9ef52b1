"""Expectation judging on hand-made panel rows (closed forms): what counts as a pass, a failure, or
nothing to judge."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from controlbench.expectations import Expectation, evaluate, load_expectations


def _frozen_rows():
    # a collapsed CEMR, a clip whose COLMAP found no cameras, a clip whose fit failed
    return pd.DataFrame(
        {
            "family": "frozen",
            "clip_id": ["a", "b", "c"],
            "cemr": [-1.0, np.nan, np.nan],
            "failed_stage": ["", "cameras", "fit"],
            "flags": "",
            "active": False,
        }
    )


def test_camera_failure_counts_as_the_expected_collapse_only_where_declared():
    ex = Expectation(
        "frozen.cemr",
        "frozen",
        "cemr",
        "absolute",
        "collapses",
        op="<=",
        value=-0.99,
        rate=1.0,
        required=True,
        cameras="estimated",
        camera_failure="pass",
        min_n=1,
    )
    r = evaluate([ex], _frozen_rows(), "colmap")[0]
    assert r.n_evaluable == 2 and r.pass_rate == pytest.approx(2 / 3) and r.status == "fail"
    assert "without recoverable cameras count as passing" in r.note
    strict = evaluate([dataclasses.replace(ex, camera_failure="fail")], _frozen_rows(), "colmap")[0]
    assert strict.n_evaluable == 1 and strict.pass_rate == pytest.approx(1 / 3)
    ok = evaluate([ex], _frozen_rows().iloc[:2], "colmap")[0]
    assert ok.status == "pass" and ok.pass_rate == 1.0


def test_the_shipped_expectations_declare_camera_failure_only_for_the_frozen_collapse():
    declared = [e.id for e in load_expectations() if e.camera_failure == "pass"]
    assert declared == ["frozen.cemr_collapses"]


def _control_rows():
    """Two sources and their repaint / TPS controls: repaint raises e_med by 0.10 and 0.12, TPS by
    0.01 and 0.02; the frozen control has the lowest e_med of all."""
    return pd.DataFrame(
        {
            "clip_id": ["s1", "s2", "r1", "r2", "t1", "t2", "f1", "z1"],
            "family": [
                "public_real",
                "public_real",
                "texture_repaint",
                "texture_repaint",
                "tps_warp",
                "tps_warp",
                "frozen",
                "shuffled",
            ],
            "base_clip_id": ["", "", "s1", "s2", "s1", "s2", "s1", "s1"],
            "e_med": [
                0.05,
                0.06,
                0.15,
                0.18,
                0.06,
                0.08,
                0.01,
                0.0,
            ],  # shuffled is qualitative: never the yardstick
            "failed_stage": "",
            "flags": "",
            "active": True,
        }
    )


def test_compare_holds_one_familys_paired_effect_above_anothers():
    ex = Expectation(
        "texture_repaint.more",
        "texture_repaint",
        "e_med",
        "compare",
        "repaint more than TPS",
        other="tps_warp",
        direction="higher",
        rate=0.9,
        required=True,
        min_n=1,
    )
    r = evaluate([ex], _control_rows(), "colmap")[0]
    # medians of the paired effects: repaint 0.11, TPS 0.015; every resample keeps repaint above
    assert (
        r.effect_median == pytest.approx(0.11 - 0.015) and r.pass_rate == 1.0 and r.status == "pass"
    )
    assert r.ci_lo > 0 and "against tps_warp (n=2)" in r.note
    flipped = evaluate(
        [dataclasses.replace(ex, family="tps_warp", other="texture_repaint", id="t.more")],
        _control_rows(),
        "colmap",
    )[0]
    assert flipped.pass_rate == 0.0 and flipped.status == "fail"


def test_lowest_compares_against_every_aggregated_family_of_the_same_kind():
    ex = Expectation(
        "frozen.lowest",
        "frozen",
        "e_med",
        "lowest",
        "frozen lowest",
        rate=0.9,
        required=True,
        min_n=1,
    )
    r = evaluate([ex], _control_rows(), "colmap")[0]
    assert r.status == "pass" and r.pass_rate == 1.0
    # against public real's median, the lowest other
    assert r.effect_median == pytest.approx(0.01 - 0.055)
    assert "shuffled" not in r.note and "public_real" in r.note
    df = _control_rows()
    df.loc[df["clip_id"] == "f1", "e_med"] = 0.07
    assert evaluate([ex], df, "colmap")[0].status == "fail"


def test_a_control_expectation_is_judged_again_on_its_procedural_twin():
    df = _control_rows()
    twin = df[df["family"] == "texture_repaint"].assign(
        family="texture_repaint_procedural", clip_id=["rp1", "rp2"]
    )
    ex = next(e for e in load_expectations() if e.id == "texture_repaint.e_med_rises")
    res = {r.id: r for r in evaluate([ex], pd.concat([df, twin]), "oracle")}
    assert set(res) == {"texture_repaint.e_med_rises", "texture_repaint_procedural.e_med_rises"}
    assert res["texture_repaint_procedural.e_med_rises"].family == "texture_repaint_procedural"


def test_the_shipped_expectations_state_their_power():
    """Every judged expectation has a least n (at least 20; 100 for public real), and every
    camera-restricted one says why the other cameras cannot judge it."""
    exps = load_expectations()
    for e in exps:
        if e.kind != "describe":
            assert e.min_n >= (100 if e.family == "public_real" else 20), e.id
        assert not e.cameras or e.not_applicable, e.id


def test_an_expectation_file_without_power_or_reasons_is_refused(tmp_path):
    from geot2v.errors import SpecError

    base = (
        "version = 1\n[power]\nabsolute = 20\npaired = 20\ncompare = 20\nhighest = 20\n"
        "lowest = 20\n"
    )
    one = (
        '[[expect]]\nid = "a"\nfamily = "f"\nmetric = "cemr"\nkind = "absolute"\nop = ">="\n'
        'value = 0.5\nclaim = "c"\n'
    )
    p = tmp_path / "e.toml"
    p.write_text(base.replace("lowest = 20\n", "") + one)
    with pytest.raises(SpecError, match="power.lowest"):
        load_expectations(p)
    p.write_text(base + one + 'cameras = "oracle"\n')
    with pytest.raises(SpecError, match="not_applicable"):
        load_expectations(p)
    p.write_text(base + one)
    assert load_expectations(p)[0].min_n == 20


def test_highest_is_lowest_mirrored():
    ex = Expectation(
        "texture_repaint.highest",
        "texture_repaint",
        "e_med",
        "highest",
        "repaint highest",
        rate=0.9,
        required=True,
        min_n=1,
    )
    r = evaluate([ex], _control_rows(), "colmap")[0]
    # repaint's median 0.165 against the next highest aggregated family (TPS, 0.07); shuffled is
    # qualitative
    assert (
        r.status == "pass"
        and r.effect_median == pytest.approx(0.165 - 0.07)
        and "shuffled" not in r.note
    )
    df = _control_rows()
    df.loc[df["clip_id"] == "t1", "e_med"] = 0.5
    df.loc[df["clip_id"] == "t2", "e_med"] = 0.4
    assert evaluate([ex], df, "colmap")[0].status == "fail"
