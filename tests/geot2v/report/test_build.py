"""Reports: validation first, refused or marked without one."""

import json

import pandas as pd
import pytest


def test_report_states_validation_first(validated, tmp_path):
    from geot2v.report.build import build_report

    root, _ = validated
    rep = build_report(root / "validate", tmp_path / "r", validation=root / "validate" / "validation.json")
    lines = rep.read_text().splitlines()
    assert lines[2].startswith("**Metric semantics validated for preset smoke")
    assert (tmp_path / "r" / "index.html").stat().st_size > 10_000
    assert (tmp_path / "r" / "tableA4_controlbench.csv").exists()
    assert list((tmp_path / "r").glob("gallery_*.jpg")) and "without `previews.npz`" not in rep.read_text()
    assert "UNVALIDATED" not in rep.read_text() and not (tmp_path / "r" / "tableA4_controlbench.csv").read_text().startswith("#")


def test_report_without_validation_is_refused_or_marked(validated, tmp_path):
    """No model-panel tables without a matching passing validation: the CLI exits non-zero naming the
    command that validates; with --unvalidated every page, table and CSV says so."""
    from geot2v.cli import main
    from geot2v.errors import NotValidated
    from geot2v.report.build import build_report

    root, _ = validated
    with pytest.raises(NotValidated, match="controlbench validate suite --preset smoke"):
        build_report(root / "validate", tmp_path / "r2")
    assert not (tmp_path / "r2").exists()
    assert main(["report", str(root / "validate"), "--out", str(tmp_path / "r3")]) == 2
    v = json.loads((root / "validate" / "validation.json").read_text())
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**v, "config_hash": "0123456789abcdef"}))
    with pytest.raises(NotValidated, match="ran with config 0123456789abcdef"):
        build_report(root / "validate", tmp_path / "r4", validation=other)
    assert main(["report", str(root / "validate"), "--out", str(tmp_path / "r5"), "--unvalidated"]) == 0
    md = (tmp_path / "r5" / "report.md").read_text()
    assert md.startswith("# GeoT2V-Bench report — UNVALIDATED") and "NOT VALIDATED" in md.splitlines()[2]
    assert all("(UNVALIDATED)" in h for h in md.splitlines() if h.startswith("## table"))
    assert "UNVALIDATED" in (tmp_path / "r5" / "index.html").read_text()[:400]
    for f in (tmp_path / "r5").glob("*.csv"):
        assert f.read_text().startswith("# UNVALIDATED"), f
        assert len(pd.read_csv(f, comment="#"))
