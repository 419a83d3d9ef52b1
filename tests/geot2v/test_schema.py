"""Panels, validation and reports, end to end at smoke scale.

One test-run fixture builds the smoke suite and validates it (which profiles every clip as a
panel); the semantic checks of the profiling core read that run, so each clip is fitted once.
"""

import numpy as np

from geot2v.runspec import RunSpec


def test_profile_json_schema(validated):
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate

    root, _ = validated
    profiles = sorted((root / "validate" / "clips").rglob("profile.json"))
    assert profiles and all(validate(read_json(f)) == [] for f in profiles), [
        validate(read_json(f)) for f in profiles
    ]
    clip = next((root / "validate" / "clips" / "controlbench").iterdir())
    p = read_json(clip / "profile.json")
    for k in (
        "flow",
        "turn",
        "e_fit",
        "e_med",
        "cemr",
        "sf_gap",
        "e_deform",
        "psnr_med",
        "ssim_med",
    ):
        assert k in p["metrics"]
    assert set(p["status"]) >= {"ok", "completed", "failed_stage", "reason", "flags", "notes"}
    assert set(p["provenance"]) >= {
        "preset",
        "backends",
        "versions",
        "weights",
        "config_hash",
        "seed",
        "git",
    }
    assert len(p["per_frame"]["e_med_dssim"]) == 49 and len(p["per_frame"]["flow_magnitude"]) == 48
    assert (clip / "contact_sheet.png").exists() and (clip / "gaussians.ply").exists()
    assert (clip / "colmap" / "images.txt").exists()
    z = np.load(clip / "previews.npz")
    assert list(z["index"]) == [0, 10, 19, 29, 38, 48]
    assert z["frames"].shape == z["median"].shape == z["flexible"].shape == (6, 128, 128, 3)
    assert z["median"].dtype == np.uint8
    frozen = next(
        c for c in (root / "validate" / "clips" / "controlbench").iterdir() if "frozen" in c.name
    )
    f = np.load(frozen / "previews.npz")["frames"].astype(int)
    # one repeated input frame (video codec noise), not a blank
    assert np.abs(f - f[0]).max() <= 3 and f.std() > 10


def test_schema_catches_violations_and_failure_records_conform(tmp_path):
    from geot2v.io.atomic import read_json
    from geot2v.profile import write_failure
    from geot2v.schema import validate

    write_failure(
        tmp_path / "c",
        RunSpec.build("smoke"),
        {"clip_id": "m/c", "path": "/x.mp4"},
        "Killed: worker died",
        "profile",
    )
    rec = read_json(tmp_path / "c" / "profile.json")
    assert validate(rec) == []
    bad = dict(
        rec, metrics={k: v for k, v in rec["metrics"].items() if k != "cemr"} | {"flow": "fast"}
    )
    bad["status"] = dict(rec["status"], ok="no")
    errs = validate(bad)
    assert "$.metrics: missing required key 'cemr'" in errs
    assert any(e.startswith("$.metrics.flow: expected number or null") for e in errs)
    assert any(e.startswith("$.status.ok: expected boolean") for e in errs)
