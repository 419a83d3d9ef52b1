"""The panel table: one column for every key any profile has."""

import json

import numpy as np

from geot2v.io.atomic import read_parquet_table
from geot2v.panel.collect import collect
from geot2v.records import Status
from tests.helpers import profile_doc


def test_a_metric_only_later_rows_have_is_a_column_nan_elsewhere(tmp_path):
    rows = [{"clip_id": "a", "path": "a.mp4"}, {"clip_id": "b", "path": "b.mp4"}]
    (tmp_path / "manifest_rows.json").write_text(json.dumps(rows))
    # a is not run yet; b has a further backend's CEMR
    (tmp_path / "clips" / "b").mkdir(parents=True)
    doc = profile_doc(
        "b", status=Status(ok=True), metrics={"e_med": 0.1, "cemr_dis": 0.5, "e_fit_lpips": 0.2}
    )
    (tmp_path / "clips" / "b" / "profile.json").write_text(json.dumps(doc))
    collect(tmp_path)
    t = read_parquet_table(tmp_path / "panel.parquet").set_index("clip_id")
    assert (
        t.loc["b", "cemr_dis"] == 0.5
        and np.isnan(t.loc["a", "cemr_dis"])
        and t.loc["b", "e_fit_lpips"] == 0.2
    )
    assert t.loc["b", "ok"] and not t.loc["a", "ok"]


def test_a_record_that_is_not_a_profile_is_its_clips_failed_row_naming_the_file_and_key(tmp_path):
    """Profiles are read back as ``ClipProfile``: an unknown or a missing key is a typed error
    naming the file and the key, recorded as that clip's row; the other clips are collected."""
    rows = [{"clip_id": c, "path": f"{c}.mp4"} for c in ("good", "extra", "partial")]
    (tmp_path / "manifest_rows.json").write_text(json.dumps(rows))
    for cid in ("good", "extra", "partial"):
        (tmp_path / "clips" / cid).mkdir(parents=True)
        doc = profile_doc(cid, status=Status(ok=True), metrics={"e_med": 0.1})
        if cid == "extra":
            doc["status"]["okay"] = True
        if cid == "partial":
            del doc["provenance"]
        (tmp_path / "clips" / cid / "profile.json").write_text(json.dumps(doc))
    collect(tmp_path)
    t = read_parquet_table(tmp_path / "panel.parquet").set_index("clip_id")
    assert t.loc["good", "ok"] and t.loc["good", "e_med"] == 0.1
    for cid, key in (("extra", "unknown status.okay"), ("partial", "missing provenance")):
        assert not t.loc[cid, "ok"] and t.loc[cid, "failed_stage"] == "collect"
        assert (
            f"clips/{cid}/profile.json" in t.loc[cid, "reason"] and key in t.loc[cid, "reason"]
        ), t.loc[cid, "reason"]
