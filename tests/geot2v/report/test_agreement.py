"""Two panels' agreement: Spearman's rho as scipy computes it, a bootstrap interval that covers the
population value at its stated rate, reasons where no correlation exists, the clips and gate
decisions that differ, verdicts side by side, and the CLI's typed errors."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr

from geot2v.cli import main
from geot2v.errors import InputError
from geot2v.report import agreement as A
from geot2v.report import validation as V
from tests.geot2v.report.test_validation import _doc, _row


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(-5, 5), st.integers(-5, 5)), min_size=3, max_size=40
    )  # small integers: many ties
)
def test_rho_is_scipys_and_the_interval_is_ordered_inside_minus_one_one(pairs):
    a, b = map(np.array, zip(*pairs))
    rho, lo, hi = A.spearman_ci(a, b, n_boot=200)
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        assert math.isnan(rho)
        return
    assert rho == pytest.approx(spearmanr(a, b)[0], abs=1e-12)
    if math.isfinite(lo):
        assert -1 <= lo <= hi <= 1


def test_monotone_relations_have_rho_one_or_minus_one_and_a_point_interval():
    x = np.random.default_rng(0).normal(size=50)
    assert A.spearman_ci(x, np.exp(x)) == (1.0, 1.0, 1.0)
    assert A.spearman_ci(x, -(x**3)) == (-1.0, -1.0, -1.0)


def test_the_interval_covers_the_population_rank_correlation_at_about_its_rate():
    # bivariate normal with Pearson r: Spearman's population value is (6/pi) asin(r/2)
    r, n, reps = 0.8, 120, 60
    truth = 6 / math.pi * math.asin(r / 2)
    rng = np.random.default_rng(1)
    cov = [[1, r], [r, 1]]
    covered, widths = 0, []
    for i in range(reps):
        x, y = rng.multivariate_normal([0, 0], cov, n).T
        _, lo, hi = A.spearman_ci(x, y, n_boot=400, seed=i)
        covered += lo <= truth <= hi
        widths.append(hi - lo)
    assert covered / reps >= 0.85  # nominal 0.95; an interval that ignored the clips' spread fails
    assert 0.03 < np.median(widths) < 0.2  # and it is not vacuous


def test_a_metric_without_a_correlation_says_why():
    assert A.metric_agreement("m", [1, 2], [1, 3]).reason.startswith("2 clips")
    c = A.metric_agreement("m", [1, 1, 1, 1], [1, 2, 3, 4])
    assert math.isnan(c.spearman) and "constant" in c.reason and c.median_abs_change == 1.5
    none = A.metric_agreement("m", [math.nan, 1.0], [2.0, math.nan])
    assert none.n == 0 and "no clip" in none.reason
    ok = A.metric_agreement("m", [1, 2, 3, math.nan], [1.5, 2, 5, 9])
    assert ok.n == 3 and ok.spearman == 1.0 and ok.max_abs_change == 2.0 and not ok.reason


def _table(ids, **cols) -> pd.DataFrame:
    base = {"ok": True, "gated": True, "active": True, "git": "abc", "preset": "smoke"}
    d = {k: cols.get(k, [base[k]] * len(ids)) for k in base}
    d |= {k: v for k, v in cols.items() if k not in base}
    return pd.DataFrame({"clip_id": ids, **d}).set_index("clip_id")


def test_panels_compare_over_the_clips_ok_in_both_and_name_what_differs():
    ids = [f"c{i}" for i in range(6)]
    a = _table(ids, e_med=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], active=[True] * 6)
    b = _table(
        ids[1:] + ["x"],
        e_med=[0.25, 0.3, 0.45, 0.5, 9.0, 0.0],  # c5 is not ok in b: its 9.0 is never read
        ok=[True, True, True, True, False, True],
        active=[True, False, True, True, True, True],
    )
    r = A.compare_panels(a, b, metrics=("e_med", "flow"))
    assert r["n_shared"] == 5 and r["n_both_ok"] == 4
    assert r["only_in_a"] == ["c0"] and r["only_in_b"] == ["x"]
    assert r["ok_only_in_a"] == ["c5"] and r["ok_only_in_b"] == []
    e_med, flow = r["metrics"]
    assert e_med["n"] == 4 and e_med["spearman"] == 1.0
    assert e_med["median_abs_change"] == pytest.approx(0.025)  # 0.05, 0, 0.05, 0
    assert flow["n"] == 0 and flow["reason"]  # a column neither panel has
    assert r["gate_changed"] == ["c2"]


def _run(tmp_path, name, table: pd.DataFrame, validation: dict | None = None):
    d = tmp_path / name
    d.mkdir()
    table.reset_index().to_parquet(d / "panel.parquet")
    if validation is not None:
        (d / "validation.json").write_text(json.dumps(validation))
    return d


def test_the_cli_prints_the_table_and_the_verdicts_that_moved_and_writes_json(tmp_path, capsys):
    ids = [f"c{i}" for i in range(8)]
    rng = np.random.default_rng(0)
    e = rng.uniform(size=8)
    a = _run(tmp_path, "a", _table(ids, e_med=e), _doc())
    moved = _row(pass_rate=0.7, status="fail", bound=-0.001)
    b = _run(tmp_path, "b", _table(ids, e_med=e + 0.01, git=["def"] * 8), _doc([moved]))
    out = tmp_path / "agree.json"
    assert main(["panel", "agree", str(a), str(b), "--json", str(out), "--boot", "100"]) == 0
    text = capsys.readouterr().out
    assert "| e_med | 8 | 1.000 | [1.000, 1.000] | 0.01 | 0.01 |" in text
    assert "verdicts: 0 of 1 required unchanged; 1 moved" in text
    assert "| lateral_warp.e_med_rises | yes | pass (n 30, rate 0.90" in text
    doc = json.loads(out.read_text())
    assert doc["a"]["git"] == ["abc"] and doc["b"]["git"] == ["def"]
    (v,) = doc["verdicts"]
    assert (v["status_a"], v["status_b"], v["moved"]) == ("pass", "fail", True)
    assert isinstance(V.read_validation(a / "validation.json"), V.ValidationRecord)


def test_runs_without_a_table_or_of_other_clips_are_typed_errors(tmp_path):
    a = _run(tmp_path, "a", _table(["c0", "c1", "c2"], e_med=[1, 2, 3]))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="collect the run first"):
        A.compare_runs(a, tmp_path / "empty")
    other = _run(tmp_path, "other", _table(["z0", "z1", "z2"], e_med=[1, 2, 3]))
    with pytest.raises(InputError, match="no clip in common"):
        A.compare_runs(a, other)
    bad = tmp_path / "bad"
    bad.mkdir()
    pd.DataFrame({"clip_id": ["c0"]}).to_parquet(bad / "panel.parquet")
    with pytest.raises(InputError, match="no column ok"):
        A.panel_table(bad)
