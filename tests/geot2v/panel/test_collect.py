"""The panel table: one column for every key any profile has."""
import json

import numpy as np

from geot2v.io.atomic import read_parquet_table
from geot2v.panel.collect import collect


def test_a_metric_only_later_rows_have_is_a_column_nan_elsewhere(tmp_path):
    rows = [{"clip_id": "a", "path": "a.mp4"}, {"clip_id": "b", "path": "b.mp4"}]
    (tmp_path / "manifest_rows.json").write_text(json.dumps(rows))
    (tmp_path / "clips" / "b").mkdir(parents=True)  # a is not run yet; b has a further backend's CEMR
    (tmp_path / "clips" / "b" / "profile.json").write_text(json.dumps(
        {"status": {"ok": True}, "metrics": {"e_med": 0.1, "cemr_dis": 0.5, "e_fit_lpips": 0.2}}))
    collect(tmp_path)
    t = read_parquet_table(tmp_path / "panel.parquet").set_index("clip_id")
    assert t.loc["b", "cemr_dis"] == 0.5 and np.isnan(t.loc["a", "cemr_dis"]) and t.loc["b", "e_fit_lpips"] == 0.2
    assert t.loc["b", "ok"] and not t.loc["a", "ok"]
