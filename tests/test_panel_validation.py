"""Panels, validation and reports, end to end at smoke scale.

One test-run fixture builds the smoke suite and validates it (which profiles every clip as a
panel); the semantic checks of the profiling core read that run, so each clip is fitted once.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from geot2v.errors import InputError
from geot2v.panel.manifest import read_manifest, write_manifest
from geot2v.runspec import RunSpec

# provenance of *when and from which commit* a clip ran, not of what it measured
TIME_COLS = ("time_total_s", "git")


@pytest.fixture(scope="session")
def validated(tmp_path_factory):
    from controlbench.expectations import run_validation
    from controlbench.suite import build_suite, load_spec
    from tests.conftest import DATA

    root = tmp_path_factory.mktemp("smoke")
    real = DATA / "real_static"
    build_suite(load_spec("smoke"), root / "suite", real_root=str(real) if real.exists() else None, progress=False)
    rc = run_validation(root / "suite", "smoke", out=root / "validate", workers=2)
    return root, rc


@pytest.fixture(scope="session")
def estimated(tmp_path_factory, shared_data):
    """The estimated-camera smoke suite validated with COLMAP cameras: what users' clips get."""
    from controlbench.expectations import run_validation
    from controlbench.suite import build_suite, load_spec

    root = tmp_path_factory.mktemp("estimated")
    build_suite(load_spec("smoke-estimated"), root / "suite", real_root=str(shared_data / "real_static"), progress=False)
    rc = run_validation(root / "suite", "smoke:camera=colmap", out=root / "validate", workers=2)
    return root, rc, json.loads((root / "validate" / "validation.json").read_text())


@pytest.mark.realdata
def test_estimated_camera_validation_judges_every_claim(estimated):
    """With COLMAP cameras nothing holds by construction: the frozen checks (the CEMR collapse included) are
    judged, not skipped, and the zoom and lateral warp raise apparent flow against their source."""
    root, rc, v = estimated
    assert v["preset"] == "smoke:camera=colmap" and v["backends"]["camera"] == "colmap"
    res = {r["id"]: r for r in v["expectations"]}
    for eid in ("frozen.flow_zero", "frozen.gated_out", "frozen.cemr_collapses", "frozen.e_med_lowest",
                "digital_zoom.flow_rises", "lateral_warp.flow_rises"):
        assert res[eid]["status"] == "pass", (eid, res[eid])
    for r in v["expectations"]:  # a required claim is never skipped for the camera backend
        if r["required"] and r["family"] != "procedural_static":
            assert r["status"] in ("pass", "fail"), (r["id"], r["status"], r["note"])
    df = pd.read_parquet(root / "validate" / "panel.parquet")
    frozen = df[df["family"] == "frozen"].iloc[0]
    assert frozen["cemr"] == -1.0 and "failed_camera_diagnostic" in frozen["flags"]
    real = df[df["family"] == "public_real"].iloc[0]
    assert real["camera_confidence"] > 0.5 and real["active"] and real["cemr"] > 0.5


def _by_family(root):
    df = pd.read_parquet(root / "validate" / "panel.parquet")
    return df, {f: g for f, g in df.groupby("family")}


def test_smoke_suite_validates(validated):
    root, rc = validated
    v = json.loads((root / "validate" / "validation.json").read_text())
    assert rc == 0 and v["passed"], v["failed_required"]
    assert v["preset"] == "smoke" and v["backends"]["camera"] == "oracle"
    assert (root / "validate" / "validation.md").exists() and (root / "validate" / "family_cemr.png").exists()


def test_semantics_static_scene_with_oracle_cameras(validated):
    df, fam = _by_family(validated[0])
    s = fam["procedural_static"]
    assert s["ok"].all() and s["active"].all()
    assert (s["cemr"] > 0.5).all()  # the static render explains the motion
    assert (s["sf_gap"].abs() < 0.02).all()  # flexible fit is no easier than the static proxy
    assert (s["e_med"] < 0.2).all()


def test_semantics_controls_against_their_source(validated):
    df, fam = _by_family(validated[0])
    ids = df.set_index("clip_id")
    for family, metric in (("texture_repaint_procedural", "e_med"), ("tps_warp_procedural", "sf_gap"),
                           ("lateral_warp_procedural", "e_med"), ("lateral_warp_procedural", "flow")):
        for _, r in fam[family].iterrows():
            assert r[metric] > ids.loc[r["base_clip_id"], metric], (family, metric)


def test_semantics_frozen(validated):
    df, fam = _by_family(validated[0])
    f = fam["frozen_procedural"].iloc[0]
    assert f["flow"] < 0.26 and not f["active"] and "low_evidence" in f["flags"]
    # no motion evidence: with oracle cameras the static render is frozen too, and both flows are noise (codec
    # noise ~0.003 px/frame against an exactly still render), under CEMR's floor: the pair collapses to -1
    assert f["cemr"] == -1.0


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


def test_profile_json_schema(validated):
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate

    root, _ = validated
    profiles = sorted((root / "validate" / "clips").rglob("profile.json"))
    assert profiles and all(validate(read_json(f)) == [] for f in profiles), [validate(read_json(f)) for f in profiles]
    clip = next((root / "validate" / "clips" / "controlbench").iterdir())
    p = read_json(clip / "profile.json")
    for k in ("flow", "turn", "e_fit", "e_med", "cemr", "sf_gap", "e_deform", "psnr_med", "ssim_med"):
        assert k in p["metrics"]
    assert set(p["status"]) >= {"ok", "completed", "failed_stage", "reason", "flags", "notes"}
    assert set(p["provenance"]) >= {"preset", "backends", "versions", "weights", "config_hash", "seed", "git"}
    assert len(p["per_frame"]["e_med_dssim"]) == 49 and len(p["per_frame"]["flow_magnitude"]) == 48
    assert (clip / "contact_sheet.png").exists() and (clip / "gaussians.ply").exists()
    assert (clip / "colmap" / "images.txt").exists()
    z = np.load(clip / "previews.npz")
    assert list(z["index"]) == [0, 10, 19, 29, 38, 48]
    assert z["frames"].shape == z["median"].shape == z["flexible"].shape == (6, 128, 128, 3)
    assert z["median"].dtype == np.uint8
    frozen = next(c for c in (root / "validate" / "clips" / "controlbench").iterdir() if "frozen" in c.name)
    f = np.load(frozen / "previews.npz")["frames"].astype(int)
    assert np.abs(f - f[0]).max() <= 3 and f.std() > 10  # one repeated input frame (video codec noise), not a blank


def _subset_manifest(root, out, n=3):
    rows, _ = read_manifest(root / "validate" / "manifest.csv")
    keep = [r for r in rows if r["family"] in ("procedural_static", "frozen_procedural")][:n]
    write_manifest(keep, out)
    return keep


def test_killed_panel_resumes_to_the_same_table(validated, tmp_path):
    root, _ = validated
    man = tmp_path / "m.csv"
    keep = _subset_manifest(root, man, n=3)
    run = tmp_path / "run"
    # two workers, as in the validation run: bit-identical CPU results need the same thread count
    cmd = [sys.executable, "-m", "geot2v.cli", "panel", "run", str(man), "--preset", "smoke", "--out", str(run),
           "--workers", "2"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    def finished():  # a clip's record says unfinished until its run writes the result
        return [f for f in run.glob("clips/**/profile.json") if json.loads(f.read_text())["status"]["ok"]]
    while time.time() - t0 < 300:
        if finished():
            break
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # kill the runner and the clip in flight
    proc.wait()
    assert 1 <= len(finished()) < len(keep)
    unfinished = [f for f in run.glob("clips/**/profile.json") if not json.loads(f.read_text())["status"]["ok"]]
    assert all(json.loads(f.read_text())["status"]["retry"] for f in unfinished)  # never an ok record
    from geot2v.panel.run import run_panel

    summary = run_panel(man, "smoke", out=run, workers=2)
    assert summary["skipped_done"] >= 1 and summary["not_ok"] == 0
    resumed = pd.read_parquet(run / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    full = pd.read_parquet(root / "validate" / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    full = full.loc[resumed.index, resumed.columns]
    pd.testing.assert_frame_equal(resumed, full, check_dtype=False)


def test_packed_panel_matches_the_unpacked_one(validated, tmp_path):
    """``--pack 2``: two clips' fits train in one batched loop; every clip's profile stays its own
    (status, flags, gate) and its metrics match the clip profiled alone to float rounding, which
    densification may amplify a little (tests/test_splat.py)."""
    from geot2v.io.atomic import read_json
    from geot2v.panel.run import run_panel

    root, _ = validated
    man = tmp_path / "m.csv"
    keep = _subset_manifest(root, man, n=2)
    s = run_panel(man, "smoke", out=tmp_path / "run", pack=2)
    assert s["ran"] == 2 and s["not_ok"] == 0
    a = pd.read_parquet(tmp_path / "run" / "panel.parquet").set_index("clip_id")
    b = pd.read_parquet(root / "validate" / "panel.parquet").set_index("clip_id").loc[a.index]
    for col in ("ok", "active", "flags", "failed_stage"):
        if col in a:
            assert a[col].astype(str).tolist() == b[col].astype(str).tolist(), col
    for col, tol in (("flow", 1e-9), ("turn", 1e-9), ("e_fit", 0.01), ("e_med", 0.01), ("cemr", 0.05)):
        assert np.allclose(a[col], b[col], atol=tol, equal_nan=True), (col, a[col].tolist(), b[col].tolist())
    for r in keep:
        prof = read_json(tmp_path / "run" / "clips" / r["clip_id"] / "profile.json")
        assert prof["fit"]["timings"]["clips_in_pack"] == 2


def test_bad_manifest_rows_are_recorded(tmp_path):
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path,model,seed\n"
                   "a,/nonexistent/a.mp4,m,0\n"
                   "a,/nonexistent/b.mp4,m,0\n"
                   ",,m,0\n"
                   "c,/x.mp4,m,zero\n")
    good, bad = read_manifest(man)
    assert [g["clip_id"] for g in good] == ["a"]
    reasons = " ".join(b["reason"] for b in bad)
    assert "same folder clips/a as 'a' (row 2)" in reasons and "empty path" in reasons and "not an integer" in reasons
    from geot2v.panel.run import run_panel

    s = run_panel(man, "smoke", out=tmp_path / "run")
    assert s["rejected_rows"] == 3 and s["not_ok"] == 1
    df = pd.read_parquet(tmp_path / "run" / "panel.parquet")
    assert df.loc[0, "failed_stage"] == "ingest" and "no such file" in df.loc[0, "reason"]


def test_ids_cannot_escape_the_run(tmp_path):
    from geot2v.io.atomic import safe_join
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\n../../evil,/x.mp4\n/abs,/x.mp4\n.,/x.mp4\n")
    s = run_panel(man, "smoke", out=tmp_path / "run")
    assert s["rejected_rows"] == 3 and s["ran"] == 0
    assert not (tmp_path / "evil").exists() and not any((tmp_path / "run" / "clips").glob("*"))
    with pytest.raises(InputError, match="escapes"):  # the last line of defence, below the manifest's check
        safe_join(tmp_path / "run", "../../evil")


def test_ids_naming_one_folder_are_rejected_naming_both_rows(tmp_path):
    """'d', 'd/', './d' (and 'a//b', 'a/./b') are one folder: the first keeps it, the others are rejected
    rows naming the first, and the kept id is the normalised one."""
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\nd/,/x.mp4\nd,/y.mp4\n./d,/z.mp4\na//b,/x.mp4\na/./b,/x.mp4\n")
    good, bad = read_manifest(man)
    assert [g["clip_id"] for g in good] == ["d", "a/b"]
    assert [b["row"] for b in bad] == [3, 4, 6]
    assert all("same folder" in b["reason"] for b in bad) and "'d/' (row 2)" in bad[0]["reason"]
    assert "'a//b' (row 5)" in bad[2]["reason"]


def test_ray_executor_on_one_machine(validated, tmp_path):
    pytest.importorskip("ray")
    from geot2v.panel.run import run_panel

    root, _ = validated
    man = tmp_path / "m.csv"
    _subset_manifest(root, man, n=1)
    s = run_panel(man, "smoke", out=tmp_path / "run", executor="ray")
    assert s["ran"] == 1 and s["not_ok"] == 0
    a = pd.read_parquet(tmp_path / "run" / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    b = pd.read_parquet(root / "validate" / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    pd.testing.assert_frame_equal(a, b.loc[a.index, a.columns], check_dtype=False)


def test_manifest_from_shared_layout(shared_data, tmp_path):
    from geot2v.panel.manifest import manifest_from_layout

    rows = manifest_from_layout(shared_data / "generated", prompts_tsv=shared_data / "MANIFEST.tsv")
    assert len(rows) == 18 and {r["model"] for r in rows} >= {"cogvideox-2b", "open-sora-1.1"}
    cog = [r for r in rows if r["model"] == "cogvideox-2b"]
    assert all(r["prompt"] for r in cog)


def test_resume_redoes_a_clip_replaced_under_the_same_id(tmp_path):
    from geot2v.io.atomic import write_json
    from geot2v.io.video import input_sha256, write_png_folder
    from geot2v.panel.run import _done

    src = tmp_path / "clip"
    write_png_folder(src, np.zeros((3, 8, 8, 3), np.uint8))
    cdir = tmp_path / "run" / "c"
    write_json(cdir / "profile.json", {"provenance": {"config_hash": "h"}, "status": {},
                                       "input": {"sha256": input_sha256(src)}})
    assert _done(cdir, "h", src) and not _done(cdir, "other", src)
    write_png_folder(src, np.full((3, 8, 8, 3), 7, np.uint8))  # new content, same id
    assert not _done(cdir, "h", src)


def test_unknown_until_stage_fails_before_any_clip(tmp_path):
    from geot2v.errors import SpecError
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\na,/nonexistent/a.mp4\n")
    with pytest.raises(SpecError, match="cannot stop after 'metrics'"):
        run_panel(man, RunSpec.build("smoke", until="metrics"), out=tmp_path / "run")
    assert not list((tmp_path / "run").glob("clips/**/profile.json"))


def test_schema_catches_violations_and_failure_records_conform(tmp_path):
    from geot2v.io.atomic import read_json
    from geot2v.profile import write_failure
    from geot2v.runspec import RunSpec
    from geot2v.schema import validate

    write_failure(tmp_path / "c", RunSpec.build("smoke"), {"clip_id": "m/c", "path": "/x.mp4"}, "Killed: worker died",
                  "profile")
    rec = read_json(tmp_path / "c" / "profile.json")
    assert validate(rec) == []
    bad = dict(rec, metrics={k: v for k, v in rec["metrics"].items() if k != "cemr"} | {"flow": "fast"})
    bad["status"] = dict(rec["status"], ok="no")
    errs = validate(bad)
    assert "$.metrics: missing required key 'cemr'" in errs
    assert any(e.startswith("$.metrics.flow: expected number or null") for e in errs)
    assert any(e.startswith("$.status.ok: expected boolean") for e in errs)


def test_bad_panel_options_fail_before_any_output(tmp_path):
    from geot2v.errors import SpecError
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\na,/x.mp4\n")
    with pytest.raises(SpecError, match="pack"):
        run_panel(man, "smoke", out=tmp_path / "run", pack=0)
    with pytest.raises(InputError, match="executor"):
        run_panel(man, "smoke", out=tmp_path / "run", executor="slurm")
    assert not (tmp_path / "run").exists()


def test_a_timed_out_worker_is_recorded_and_redone_on_resume(tmp_path):
    """A worker killed at its timeout leaves a `worker` failure marked retry; the next run tries
    the clip again (here it then fails for good at ingest: the file does not exist)."""
    from geot2v.io.atomic import read_json
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path,model\nm/a,/nonexistent/a.mp4,m\n")
    s = run_panel(man, "smoke", out=tmp_path / "run", timeout_s=0.3)
    st = read_json(tmp_path / "run" / "clips" / "m" / "a" / "profile.json")["status"]
    assert s["not_ok"] == 1 and st["failed_stage"] == "worker" and st["retry"]
    assert "timed out after 0.3 s" in st["reason"]
    s2 = run_panel(man, "smoke", out=tmp_path / "run")
    st = read_json(tmp_path / "run" / "clips" / "m" / "a" / "profile.json")["status"]
    assert s2["skipped_done"] == 0 and st["failed_stage"] == "ingest" and not st.get("retry")


def test_a_limited_run_records_the_whole_manifest_and_a_later_run_resumes_it(tmp_path):
    """``--limit N`` profiles the first N rows only; the run (and collect) still hold every row, the
    rest as not run, and a run without the limit does the rest without redoing the first."""
    from geot2v.io.atomic import read_json
    from geot2v.io.video import write_png_folder
    from geot2v.panel.run import run_panel

    rows = []
    for i in range(3):
        write_png_folder(tmp_path / f"v{i}", np.full((4, 16, 16, 3), 40 * i, np.uint8))
        rows.append(f"m/c{i},{tmp_path / f'v{i}'},m")
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path,model\n" + "\n".join(rows) + "\n")
    s = run_panel(man, RunSpec.build("smoke", until="ingest"), out=tmp_path / "run", limit=1)
    assert s["clips"] == 1 and s["ran"] == 1
    assert len(read_json(tmp_path / "run" / "manifest_rows.json")) == 3
    df = pd.read_parquet(tmp_path / "run" / "panel.parquet").set_index("clip_id")
    assert len(df) == 3 and (df.loc[["m/c1", "m/c2"], "failed_stage"] == "not_run").all()
    assert df.loc["m/c0", "failed_stage"] != "not_run" and not df["gated"].any()
    s2 = run_panel(man, RunSpec.build("smoke", until="ingest"), out=tmp_path / "run")
    assert s2["clips"] == 3 and s2["ran"] == 3  # stopped clips are redone (resumed from their stage cache)


def test_validation_stopped_early_judges_nothing_and_resumes(validated, tmp_path):
    """``validate --until STAGE`` / ``--first N`` profile part of the suite and write no verdict; the
    full command later resumes that run (the CPU-then-GPU workflow of the offline preset)."""
    from controlbench.expectations import run_validation
    from geot2v.io.atomic import read_json

    root, _ = validated
    out = tmp_path / "v"
    assert run_validation(root / "suite", RunSpec.build("smoke", until="ingest"), out=out, first=2) == 0
    assert not (out / "validation.json").exists()
    rows = read_json(out / "manifest_rows.json")
    assert len(rows) > 2 and len(list(out.glob("clips/**/profile.json"))) == 2
