"""Panel tables as pure functions of the panel table: closed-form checks on hand-made rows."""

import numpy as np
import pandas as pd
import pytest

from geot2v.panel.collect import profile_row
from geot2v.report import aggregate as A


def _rows():
    # model a: two active clips, one the gate rejected, one it never saw (stopped before the
    # trajectory)
    base = {
        "prompt_id": "p",
        "flags": "",
        "frac_posed": 1.0,
        "camera_confidence": 1.0,
        "flow": 1.0,
        "turn": 90.0,
        "cemr": 0.5,
        "sf_gap": 0.01,
        "e_deform": 0.1,
    }
    return pd.DataFrame(
        [
            {**base, "model": "a", "gated": True, "active": True, "e_med": 0.1},
            {**base, "model": "a", "gated": True, "active": True, "e_med": 0.3},
            {**base, "model": "a", "gated": True, "active": False, "e_med": 0.9},
            {**base, "model": "a", "gated": False, "active": False, "e_med": np.nan},
            {**base, "model": "b", "gated": False, "active": False, "e_med": np.nan},
        ]
    )


def test_under_acquired_counts_only_clips_the_gate_decided_on():
    t = A.table1(_rows(), ci=False).set_index("model")
    assert t.loc["a", "n"] == 4 and t.loc["a", "gated_n"] == 3 and t.loc["a", "active_n"] == 2
    assert t.loc["a", "under_acq_pct"] == pytest.approx(100 / 3)
    assert t.loc["a", "e_med"] == pytest.approx(0.2)  # median over the active clips only
    # no decision, no percentage
    assert np.isnan(t.loc["b", "under_acq_pct"]) and t.loc["b", "active_n"] == 0
    f = A.table_a15(_rows()).set_index("model")
    assert f.loc["a", "active_fail"] == 1 and f.loc["b", "active_fail"] == 0


def test_rank_stability_leaves_out_seed_pairs_without_three_shared_models():
    df = pd.DataFrame(
        {
            "model": list("abcab"),
            "seed": [1, 1, 1, 2, 2],
            "e_med": [0.1, 0.2, 0.3, 0.1, 0.2],
            "active": True,
            "gated": True,
        }
    )
    assert A.rank_stability(df).empty
    df = pd.concat(
        [
            df,
            pd.DataFrame(
                {"model": ["c"], "seed": [2], "e_med": [0.3], "active": [True], "gated": [True]}
            ),
        ]
    )
    r = A.rank_stability(df)
    assert len(r) == 1 and r["rho"].iloc[0] == pytest.approx(1.0) and r["n_models"].iloc[0] == 3


def test_tables_of_older_runs_without_the_gated_column_count_every_clip():
    t = A.table1(_rows().drop(columns="gated"), ci=False).set_index("model")
    assert t.loc["a", "gated_n"] == 4 and t.loc["a", "under_acq_pct"] == pytest.approx(50.0)


def test_collected_row_of_a_profile_stopped_before_the_gate_is_not_gated():
    from geot2v.records import ClipProfile, GateResult, Status
    from tests.helpers import profile_doc

    def prof(cid, **kw):
        return ClipProfile.from_dict(profile_doc(cid, **kw))

    stopped = prof("x", status=Status(stopped_after="cameras"))
    gated = prof(
        "y", status=Status(ok=True), gate=GateResult(False, False, True, True, ("low flow",))
    )
    failed = prof("z", status=Status(failed_stage="cameras"))
    row_of = {"clip_id": "x", "path": "x.mp4"}
    assert not profile_row(stopped, row_of)["gated"]
    assert profile_row(stopped, row_of)["pending"] and not profile_row(failed, row_of)["pending"]
    assert profile_row(None, row_of, Status(failed_stage="not_run"))["pending"]
    row = profile_row(gated, row_of)
    assert row["gated"] and not row["active"] and row["gate_reasons"] == "low flow"


def test_bootstrap_ci_over_prompts_needs_two_prompts():
    v = [0.1, 0.2, 0.3, 0.4]
    assert all(np.isnan(A.bootstrap_ci(v, groups=["p"] * 4)))
    lo, hi = A.bootstrap_ci(v, groups=["p", "p", "q", "q"])
    assert 0.1 <= lo <= hi <= 0.4 and hi > lo
    lo, hi = A.bootstrap_ci(v)  # clips resampled
    assert 0.1 <= lo < hi <= 0.4


def test_report_names_the_code_and_settings_of_finished_clips():
    from geot2v.report.build import _versions_line

    one = pd.DataFrame(
        {
            "config_hash": ["ed9f2e987127eec5"] * 3,
            "git": ["c1e8d78c7b63aa", "c1e8d78c7b63bb", "5b4b4dc242ee83a5-dirty"],
        }
    )
    line = _versions_line(one)
    assert line == "config ed9f2e987127eec5 (3); code 5b4b4dc242ee-dirty (1), c1e8d78c7b63 (2)"
    mixed = one.assign(config_hash=["ed9f2e987127eec5", "ed9f2e987127eec5", "0123456789abcdef"])
    assert _versions_line(mixed).startswith(
        "MIXED SETTINGS: config 0123456789abcdef (1), ed9f2e987127eec5 (2)"
    )
