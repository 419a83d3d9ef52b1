"""Which validation may vouch for a report: powered verdicts, recomputed from the numbers, made by
the panel's settings and code; malformed files are typed errors; committed validations are found."""

import dataclasses
import json

import pandas as pd
import pytest

from geot2v.errors import InputError
from geot2v.report import validation as V

STAGES = {"ingest": 1, "flow": 2, "cameras": 4}


def _row(**kw) -> dict:
    """A required paired expectation that passes on 30 clips (bound above zero)."""
    r = dict(
        id="lateral_warp.e_med_rises",
        family="lateral_warp",
        metric="e_med",
        kind="paired",
        claim="c",
        required=True,
        rate=0.8,
        min_n=20,
        n=30,
        n_evaluable=30,
        pass_rate=0.9,
        effect_median=0.02,
        ci_lo=0.01,
        ci_hi=0.03,
        bound=0.012,
        direction="higher",
        status="pass",
    )
    return r | kw


def _doc(rows=None, **kw) -> dict:
    return {
        "schema_version": V.VALIDATION_SCHEMA_VERSION,
        "preset": "offline",
        "backends": {"camera": "colmap", "flow": "farneback", "distance": "dssim"},
        "config_hash": "aaaa",
        "stage_versions": STAGES,
        "code": {"package": "0.1.0", "git": "0123456789abcdef"},
        "created": "2026-12-24 01:00 UTC",
        "n_clips": 230,
        "passed": True,
        "expectations": rows if rows is not None else [_row()],
    } | kw


def _panel(**kw) -> pd.DataFrame:
    n = 3
    cols = {
        "preset": "offline",
        "camera_backend": "colmap",
        "flow_backend": "farneback",
        "config_hash": "aaaa",
        "stage_versions": "cameras=4,flow=2,ingest=1",
    } | kw
    return pd.DataFrame({k: [v] * n for k, v in cols.items()})


def _write(tmp_path, doc, name="validation.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_a_powered_passing_validation_of_the_same_settings_and_code_vouches(tmp_path):
    v = V.read_validation(_write(tmp_path, _doc()))
    assert v.passed and V.vouches(v, _panel()) == (True, "")


def test_below_its_least_n_an_expectation_is_underpowered_and_the_validation_does_not_pass(
    tmp_path,
):
    v = V.read_validation(
        _write(
            tmp_path,
            _doc(
                [
                    _row(),
                    _row(
                        id="frozen.flow_zero",
                        kind="absolute",
                        n=6,
                        n_evaluable=6,
                        pass_rate=1.0,
                        bound=None,
                    ),
                ]
            ),
        )
    )
    assert [r.status for r in v.expectations] == ["pass", "underpowered"]
    assert not v.passed and v.underpowered == ["frozen.flow_zero"] and not v.failed
    ok, why = V.vouches(v, _panel())
    assert not ok and "underpowered: frozen.flow_zero n=6<20" in why
    # the direction agrees: a small validation shows it, never vouches for it
    assert v.expectations[1].holds


def test_a_paired_expectation_at_its_rate_whose_interval_holds_zero_fails(tmp_path):
    v = V.read_validation(_write(tmp_path, _doc([_row(pass_rate=0.8, bound=-0.004)])))
    assert (
        v.expectations[0].status == "fail"
        and not v.passed
        and v.failed == ["lateral_warp.e_med_rises"]
    )
    lower = V.read_validation(
        _write(tmp_path, _doc([_row(direction="lower", pass_rate=0.9, bound=-0.004)]))
    )
    assert lower.passed  # an upper bound below zero supports a claimed drop


def test_a_required_expectation_with_no_clips_blocks_and_a_declared_not_applicable_one_does_not(
    tmp_path,
):
    none = V.read_validation(
        _write(
            tmp_path,
            _doc([_row(), _row(id="procedural_static.active", n=0, n_evaluable=0, pass_rate=None)]),
        )
    )
    assert none.failed == ["procedural_static.active"]
    na = V.read_validation(
        _write(tmp_path, _doc([_row(), _row(id="p.cemr", applicable=False, n=0, n_evaluable=0)]))
    )
    assert na.passed and na.not_evaluated == ["p.cemr"]


def test_a_hand_edited_verdict_is_recomputed_from_the_rows(tmp_path):
    doc = _doc([_row(pass_rate=0.5, status="pass")], passed=True, failed_required=[])
    v = V.read_validation(_write(tmp_path, doc))
    assert not v.passed and v.expectations[0].status == "fail"
    assert not V.vouches(v, _panel())[0]


def test_a_validation_of_other_settings_or_other_code_does_not_vouch(tmp_path):
    v = V.read_validation(_write(tmp_path, _doc()))
    ok, why = V.vouches(v, _panel(stage_versions="cameras=5,flow=2,ingest=1"))
    assert not ok and "made by other code" in why and "cameras=5" in why
    ok, why = V.vouches(v, _panel(stage_versions=""))
    assert not ok and "profiles made by older code" in why
    ok, why = V.vouches(v, _panel(config_hash="bbbb"))
    assert not ok and why == "it ran with config aaaa, this panel with bbbb"
    ok, why = V.vouches(v, _panel(camera_backend="vggt"))
    assert not ok and "cameras vggt" in why
    edited = V.read_validation(_write(tmp_path, _doc(stage_versions={**STAGES, "cameras": 3})))
    assert not V.vouches(edited, _panel())[0]


@pytest.mark.parametrize(
    "doc, problem",
    [
        ([1, 2], "a JSON list, not an object"),
        ({"preset": "x"}, "schema version None"),
        (_doc(backends={"camera": "colmap"}), "'backends.flow' missing"),
        (_doc(stage_versions=None), "'stage_versions' missing or not a dict"),
        (_doc([{"id": "x"}]), "expectations[0].family missing"),
        (_doc([_row(n="30")]), "expectations[0].n missing or not a int"),
    ],
)
def test_malformed_validation_files_are_one_line_typed_errors(tmp_path, doc, problem):
    p = _write(tmp_path, doc)
    with pytest.raises(InputError, match=None) as e:
        V.read_validation(p)
    assert str(p) in str(e.value) and problem in str(e.value) and "\n" not in str(e.value)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not a validation file"):
        V.read_validation(bad)


def test_the_registry_takes_the_largest_vouching_validation_and_says_why_none_vouches(tmp_path):
    for name, n, rows in (
        ("small", 6, [_row(n=6, n_evaluable=6)]),
        ("big", 230, [_row()]),
        ("broken", 0, None),
    ):
        (tmp_path / name).mkdir()
        doc = _doc(rows, n_clips=n) if rows is not None else {"oops": 1}
        _write(tmp_path / name, doc)
    path, v, why = V.find_vouching(_panel(), [tmp_path])
    assert path == tmp_path / "big" / "validation.json" and v.n_clips == 230 and not why
    path, v, why = V.find_vouching(_panel(config_hash="cccc"), [tmp_path])
    assert path is None and "cannot vouch: it ran with config aaaa, this panel with cccc" in why
    path, v, why = V.find_vouching(_panel(preset="smoke"), [tmp_path])
    assert path is None and "no committed validation of preset smoke" in why


def test_a_committed_validation_is_named_by_its_path_inside_the_project(tmp_path):
    """A report names a validation of the project's own registry as every checkout has it
    (``reports/controlbench/...``), one elsewhere by the path it was found at."""
    _write(tmp_path, _doc([_row()], n_clips=230))
    v = V.read_validation(tmp_path / "validation.json")
    inside = V.PROJECT / "reports" / "controlbench" / "x" / "validation.json"
    assert V.describe(inside, v).startswith("reports/controlbench/x/validation.json (230 clips, ")
    assert V.describe(tmp_path / "validation.json", v).startswith(f"{tmp_path}/validation.json (")


def test_every_stage_declares_a_version_that_profiles_record():
    from geot2v.profile import new_profile
    from geot2v.runspec import STAGE_NAMES, RunSpec
    from geot2v.stages import STAGE_VERSIONS, STAGES

    assert [s.name for s in STAGES] == list(STAGE_NAMES)
    assert all(
        isinstance(s.version, int) and not isinstance(s.version, bool) and s.version >= 1
        for s in STAGES
    )
    prov = new_profile(RunSpec.build("smoke"), "clip.mp4").provenance
    assert (
        prov.stage_versions == STAGE_VERSIONS and prov.to_dict()["stage_versions"] == STAGE_VERSIONS
    )


def test_the_judge_and_the_reader_give_one_verdict():
    """controlbench's judge takes its statuses from the same rule the reader recomputes them
    with."""
    from controlbench.expectations import Expectation, judge_one

    rows = pd.DataFrame(
        {
            "clip_id": [f"s{i}" for i in range(25)] + [f"c{i}" for i in range(25)],
            "family": ["public_real"] * 25 + ["lateral_warp"] * 25,
            "base_clip_id": [""] * 25 + [f"s{i}" for i in range(25)],
            "e_med": [0.1] * 25 + [0.1 + 0.01 * ((-1) ** i) + 0.001 for i in range(25)],
            "failed_stage": "",
            "flags": "",
            "active": True,
        }
    )
    ex = Expectation(
        "lateral_warp.e_med_rises",
        "lateral_warp",
        "e_med",
        "paired",
        "c",
        direction="higher",
        rate=0.5,
        required=True,
        min_n=20,
    )
    r = judge_one(ex, rows, "colmap")
    # 13 of 25 rise: the rate is met, but the median effect's lower bound is not above zero
    assert r.pass_rate == pytest.approx(13 / 25) and r.bound < 0 and r.status == "fail"
    assert dataclasses.replace(r, status="pass").rejudged().status == "fail"
