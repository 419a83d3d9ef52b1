"""ControlBench validation of the smoke suites, with oracle and estimated cameras."""

import json

import pandas as pd
import pytest

from controlbench.expectations import FAILED, UNDERPOWERED, load_expectations
from geot2v.runspec import RunSpec
from geot2v.stages import STAGE_VERSIONS
from tests.conftest import DATA


@pytest.fixture(scope="session")
def estimated(tmp_path_factory, shared_data):
    """The estimated-camera smoke suite validated with COLMAP cameras: what users' clips get."""
    from controlbench.expectations import run_validation
    from controlbench.suite import build_suite, load_spec

    root = tmp_path_factory.mktemp("estimated")
    build_suite(
        load_spec("smoke-estimated"),
        root / "suite",
        real_root=str(shared_data / "real_static"),
        progress=False,
    )
    rc = run_validation(root / "suite", "smoke:camera=colmap", out=root / "validate", workers=2)
    return root, rc, json.loads((root / "validate" / "validation.json").read_text())


def _powered_findings() -> set[str]:
    """The required claims the committed powered estimated-camera validation does not pass (failed
    or underpowered), each with a finding in its README: a smoke suite is not asked to show them."""
    from pathlib import Path

    doc = json.loads(
        (
            Path(__file__).parents[2] / "reports/controlbench/estimated-cpu/validation.json"
        ).read_text()
    )
    return set(doc["failed_required"]) | set(doc["underpowered_required"])


POWERED_FINDINGS = _powered_findings()
#: required claims whose one-clip margin on the smoke suite lies within what the 240-iteration fit's
#: rounding and seed move it there, each with the most it may miss by: frozen against the digital
#: zoom on the procedural room, E_med -0.0008 / -0.0009 (fit seeds 0 / 1) at fit stage 6,
#: +0.0001 / +0.0006 at fit stage 7 (the compiled projection; at n 30 the powered validation's
#: margin is -0.055). Their direction is the powered validation's to show.
SMOKE_AT_NOISE = {"frozen_procedural.e_med_lowest": 0.002}


def _by_family(root):
    df = pd.read_parquet(root / "validate" / "panel.parquet")
    return df, {f: g for f, g in df.groupby("family")}


@pytest.mark.realdata
def test_estimated_camera_validation_judges_every_claim(estimated):
    """With COLMAP cameras nothing holds by construction: the frozen checks (the CEMR collapse
    included) are judged, not skipped, and the zoom and lateral warp raise apparent flow against
    their source."""
    root, rc, v = estimated
    assert v["preset"] == "smoke:camera=colmap" and v["backends"]["camera"] == "colmap"
    res = {r["id"]: r for r in v["expectations"]}
    for eid in (
        "frozen.flow_zero",
        "frozen.gated_out",
        "frozen.cemr_collapses",
        "frozen.e_med_lowest",
        "digital_zoom.flow_rises",
        "lateral_warp.e_med_rises",
    ):
        # one clip a family: the direction holds, and the verdict says it is too few to vouch
        assert res[eid]["status"] == "underpowered" and res[eid]["holds"], (eid, res[eid])
    df = pd.read_parquet(root / "validate" / "panel.parquet")
    profiled = set(df.loc[df["ok"], "family"].astype(str))
    defs = {ex.id: ex for ex in load_expectations()}
    for r in v["expectations"]:  # a required claim is never set aside for the camera backend
        if r["required"] and r["family"] != "procedural_static":
            # judged; or, where the family's one clip (or the one compared with) could not be
            # profiled (COLMAP finds no reconstruction of a repaint, say), not evaluable, and so
            # failing the validation, never passing it
            other = defs[r["id"]].other
            judged = r["family"] in profiled and (not other or other in profiled)
            allowed = ("underpowered", "fail") if judged else ("not_evaluable",)
            assert r["status"] in allowed, (r["id"], r["status"], r["note"])
            assert judged or r["id"] in v["failed_required"]
    # no procedural scene in this suite: its required claims have no clips, so it cannot pass
    assert rc == FAILED and not v["passed"] and "procedural_static.active" in v["failed_required"]
    frozen = df[df["family"] == "frozen"].iloc[0]
    assert frozen["cemr"] == -1.0 and "failed_camera_diagnostic" in frozen["flags"]
    real = df[df["family"] == "public_real"].iloc[0]
    assert real["camera_confidence"] > 0.5 and real["active"] and real["cemr"] > 0.5


def test_smoke_suite_validates_every_direction_and_is_underpowered(validated):
    """The smoke suite shows that the pipeline runs and every required direction holds; with one or
    two clips a family it is underpowered, so it can never vouch for a report."""
    root, rc = validated
    v = json.loads((root / "validate" / "validation.json").read_text())
    # without the shared real data the suite has no public-real clip, so that required claim has
    # none
    no_real = [] if DATA.exists() else ["public_real.active"]
    assert (
        rc == (FAILED if no_real else UNDERPOWERED)
        and not v["passed"]
        and v["underpowered_required"]
    )
    assert v["failed_required"] == no_real
    for r in v["expectations"]:
        base_id = r["id"].replace("_procedural.", ".")
        if r["id"] in SMOKE_AT_NOISE:
            assert r["status"] == "underpowered" and (
                r["holds"] or r["effect_median"] < SMOKE_AT_NOISE[r["id"]]
            ), r
        elif r["required"] and r["id"] not in no_real and base_id not in POWERED_FINDINGS:
            assert r["status"] in ("pass", "not_applicable") or (
                r["status"] == "underpowered" and r["holds"]
            ), r
    assert v["preset"] == "smoke" and v["backends"]["camera"] == "oracle"
    assert v["stage_versions"] == STAGE_VERSIONS and v["code"]["git"]
    assert v["split"]["split"] == "all" and all(k["kind"] for k in v["split"]["sources"].values())
    assert (root / "validate" / "validation.md").exists() and (
        root / "validate" / "family_cemr.png"
    ).exists()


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
    # (the lateral warp's flow rise is a finding of the powered validation, not asserted here)
    for family, metric in (
        ("texture_repaint_procedural", "e_med"),
        ("tps_warp_procedural", "sf_gap"),
        ("lateral_warp_procedural", "e_med"),
    ):
        for _, r in fam[family].iterrows():
            assert r[metric] > ids.loc[r["base_clip_id"], metric], (family, metric)


def test_semantics_frozen(validated):
    df, fam = _by_family(validated[0])
    f = fam["frozen_procedural"].iloc[0]
    assert f["flow"] < 0.26 and not f["active"] and "low_evidence" in f["flags"]
    # no motion evidence: with oracle cameras the static render is frozen too, and both flows are
    # noise (codec noise ~0.003 px/frame against an exactly still render), under CEMR's floor: the
    # pair collapses to -1
    assert f["cemr"] == -1.0


def test_validation_stopped_early_judges_nothing_and_resumes(validated, tmp_path):
    """``validate --until STAGE`` / ``--first N`` profile part of the suite and write no verdict;
    the full command later resumes that run (the CPU-then-GPU workflow of the offline preset)."""
    from controlbench.expectations import run_validation
    from geot2v.io.atomic import read_json

    root, _ = validated
    out = tmp_path / "v"
    assert (
        run_validation(root / "suite", RunSpec.build("smoke", until="ingest"), out=out, first=2)
        == 0
    )
    assert not (out / "validation.json").exists()
    rows = read_json(out / "manifest_rows.json")
    assert len(rows) > 2 and len(list(out.glob("clips/**/profile.json"))) == 2


def test_another_seed_starts_from_the_validated_runs_stages_and_refits_only(validated, tmp_path):
    """``validate --set train.seed=1 --stages-from RUN``: each clip's cameras and flow are the
    validated run's own files (linked, not recomputed: a recomputed stage is written anew), its fit
    is a new one; a folder that is not a run is refused on one line."""
    from controlbench.cli import main
    from geot2v.io.atomic import read_json

    root, _ = validated
    out = tmp_path / "seed1"
    args = ["validate", str(root / "suite"), "--preset", "smoke", "--set", "train.seed=1"]
    assert (
        main([*args, "--stages-from", str(root / "validate"), "--first", "1", "--out", str(out)])
        == 0
    )
    done = sorted(p.parent for p in out.glob("clips/**/profile.json"))
    assert len(done) == 1
    for clip in done:
        assert read_json(clip / "profile.json")["provenance"]["preset"] == "smoke:train.seed=1"
        src = root / "validate" / clip.relative_to(out) / "stages"
        for stage in ("cameras", "flow"):
            (mine,) = (clip / "stages").glob(f"{stage}-*")
            assert mine.samefile(src / mine.name)
        fits = {p.name for p in (clip / "stages").glob("fit-*.pt")}
        assert fits - {p.name for p in src.glob("fit-*.pt")}  # refit under the new seed
    assert main([*args, "--stages-from", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
