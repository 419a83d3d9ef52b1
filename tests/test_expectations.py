"""Expectation judging on hand-made panel rows (closed forms): what counts as a pass, a failure, or
nothing to judge."""
import dataclasses

import numpy as np
import pandas as pd
import pytest

from controlbench.expectations import Expectation, evaluate, load_expectations


def _frozen_rows():
    # a collapsed CEMR, a clip whose COLMAP found no cameras, a clip whose fit failed
    return pd.DataFrame({"family": "frozen", "clip_id": ["a", "b", "c"], "cemr": [-1.0, np.nan, np.nan],
                         "failed_stage": ["", "cameras", "fit"], "flags": "", "active": False})


def test_camera_failure_counts_as_the_expected_collapse_only_where_declared():
    ex = Expectation("frozen.cemr", "frozen", "cemr", "absolute", "collapses", op="<=", value=-0.99, rate=1.0,
                     required=True, cameras="estimated", camera_failure="pass")
    r = evaluate([ex], _frozen_rows(), "colmap")[0]
    assert r["n_evaluable"] == 2 and r["pass_rate"] == pytest.approx(2 / 3) and r["status"] == "fail"
    assert "without recoverable cameras count as passing" in r["note"]
    strict = evaluate([dataclasses.replace(ex, camera_failure="fail")], _frozen_rows(), "colmap")[0]
    assert strict["n_evaluable"] == 1 and strict["pass_rate"] == pytest.approx(1 / 3)
    ok = evaluate([ex], _frozen_rows().iloc[:2], "colmap")[0]
    assert ok["status"] == "pass" and ok["pass_rate"] == 1.0


def test_the_shipped_expectations_declare_camera_failure_only_for_the_frozen_collapse():
    declared = [e.id for e in load_expectations() if e.camera_failure == "pass"]
    assert declared == ["frozen.cemr_collapses"]
