"""Protocol checks: settings on top of the panel's preset, their own resumable run beside the
panel's that starts from its stage caches, and the held-out protocol against ground truth."""

import shutil

import numpy as np
import pytest

from geot2v.cli import main
from geot2v.errors import SpecError
from geot2v.io.atomic import read_json
from geot2v.presets import get_preset, preset_spec
from geot2v.protocols import PROTOCOLS, get_protocol
from tests.helpers import FIX


def test_every_protocol_names_a_valid_preset_of_the_panels():
    for base in ("smoke", "offline", "paper"):
        p = get_preset(base)
        for proto in PROTOCOLS.values():
            name = preset_spec(base, proto.settings(p))
            assert name.startswith(base + ":") and get_preset(name).name == name
    relaxed = get_preset(
        preset_spec("paper", get_protocol("capacity_stress").settings(get_preset("paper")))
    )
    # A14's relaxed setting from A6: 15k iterations, densification through 15k, earlier warm-up, 2x
    # lrs
    assert relaxed.train.iterations == 15_000 and relaxed.train.densify_until == 15_000
    assert relaxed.train.warmup < get_preset("paper").train.warmup
    assert relaxed.train.position_lr_init == pytest.approx(
        2 * get_preset("paper").train.position_lr_init
    )
    assert get_preset(preset_spec("smoke", ["camera_config.mapper=incremental"])).camera_config == {
        "mapper": "incremental"
    }
    with pytest.raises(SpecError, match="unknown protocol"):
        get_protocol("nope")
    with pytest.raises(SpecError, match="backend option takes one scalar"):
        preset_spec("smoke", ["camera_config.mapper=[1, 2]"])


def test_heldout_protocol_scores_the_withheld_frames_of_a_static_scene(tiny_profile, tmp_path):
    """The fixture is a static procedural orbit with ground-truth cameras: a fit that never saw
    every 4th frame renders it nearly as well as the full fit renders every frame (a static scene is
    novel-view predictable), and worse than it renders its own training frames."""
    full = read_json(tiny_profile / "profile.json")
    out = tmp_path / "held"
    shutil.copytree(tiny_profile, out)
    assert (
        main(
            [
                "profile",
                str(FIX / "frames"),
                "--preset",
                "smoke",
                "--gt",
                str(FIX / "gt.npz"),
                "--set",
                "heldout_every=4",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    held = read_json(out / "profile.json")
    n = full["input"]["n_frames"] if "n_frames" in full["input"] else len(full["evaluation_frames"])
    assert held["evaluation_frames"] == list(range(0, n, 4)) and len(full["evaluation_frames"]) == n
    mh, mf = held["metrics"], full["metrics"]
    assert mh["e_fit"] > mf["e_fit"]  # generalisation to unseen views costs something ...
    # ... but little on a static scene
    assert mh["e_med"] < 1.5 * mf["e_med"] and mh["e_fit"] < 1.5 * mf["e_fit"]
    assert mh["e_med"] < 0.5 * mh["e_image_median"]  # far better than any image-space stand-in


def test_a_protocol_runs_beside_the_panel_from_its_stage_caches_into_the_report(
    validated, tmp_path
):
    """flow_backends on four clips of the smoke validation run: no stage but the metrics is
    recomputed, each gets a DIS CEMR, and the report's A13 table compares it with Farneback's on the
    same renders (completion: 4 of the suite's clips)."""
    root, _ = validated
    run = tmp_path / "run"
    shutil.copytree(root / "validate", run)
    manifest = read_json(run / "run.json")["manifest"]
    fits = sorted(p.name for p in run.glob("clips/*/*/stages/fit-*"))
    assert (
        main(
            [
                "panel",
                "run",
                manifest,
                "--preset",
                "smoke",
                "--out",
                str(run),
                "--protocol",
                "flow_backends",
                "--workers",
                "2",
                "--limit",
                "4",
            ]
        )
        == 0
    )
    proto = run / "protocols" / "flow_backends"
    reused = sorted(p.name for p in proto.glob("clips/*/*/stages/fit-*"))
    # the panel's fits (weights and record), reused
    assert len(reused) == 8 and set(reused) <= set(fits)
    assert read_json(proto / "run.json")["preset"] == "smoke:cemr_flows='dis+raft'"
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--unvalidated"]) == 0
    import pandas as pd

    a13 = pd.read_csv(tmp_path / "rep" / "sanity_tableA13_flow_backends.csv", comment="#")
    whole = a13[(a13["group"] == "All") & (a13["comparison"] == "farneback vs dis CEMR")].iloc[0]
    n_clips = len(read_json(run / "manifest_rows.json"))  # 10 with the shared real clip, 9 without
    assert (
        whole["n"] == 4
        and whole["completion_pct"] == pytest.approx(400 / n_clips)
        and np.isfinite(whole["pearson"])
    )
    assert (
        not (a13["comparison"] == "farneback vs raft CEMR").any()
        or (a13[a13["comparison"] == "farneback vs raft CEMR"]["completion_pct"] == 0).all()
    )


def test_native_format_profiles_a_short_wide_static_clip_as_it_is(small_orbit, tmp_path):
    """The native-format protocol's settings on a 25-frame, 64x48 crop of a static procedural orbit
    with its ground-truth cameras (the crop moves the principal point): every frame at its own size
    and rate, flow in the reference units of its shorter side, and the static scene still explained
    by its static render (the paper's semantics do not depend on the fair format)."""
    from geot2v.io.video import write_png_folder

    frames, gt = small_orbit
    n, y0 = 25, 8
    K = gt.K[:n].copy()
    K[:, 1, 2] -= y0
    gt = gt.select(np.arange(n)).replace(
        K=K,
        depth=gt.depth[:n, y0:-y0],
        flow=gt.flow[: n - 1, y0:-y0],
        flow_valid=gt.flow_valid[: n - 1, y0:-y0],
    )
    write_png_folder(tmp_path / "frames", frames[:n, y0:-y0])
    gt.save(tmp_path / "gt.npz")
    settings = [
        x for s in get_protocol("native_format").settings(get_preset("smoke")) for x in ("--set", s)
    ]
    out = tmp_path / "native"
    assert (
        main(
            [
                "profile",
                str(tmp_path / "frames"),
                "--preset",
                "smoke",
                *settings,
                "--gt",
                str(tmp_path / "gt.npz"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    prof = read_json(out / "profile.json")
    ff = prof["input"]["fair_format"]
    assert (ff["n_frames"], ff["size"], ff["spatial"], ff["fps"]) == (n, 48, "native", 8.0)
    assert ff["source_indices"] == list(range(n)) and len(prof["evaluation_frames"]) == n
    assert prof["provenance"]["flow_units"]["measured_at"] == 48
    valid = gt.flow_valid.astype(bool)
    gt_flow = 256 / 48 * float(np.linalg.norm(gt.flow, axis=-1)[valid].mean())
    m = prof["metrics"]
    # Farneback against the rigid ground-truth flow
    assert m["flow"] == pytest.approx(gt_flow, rel=0.25)
    assert prof["status"]["ok"] and m["cemr"] > 0.5 and m["e_med"] < 0.2 and abs(m["sf_gap"]) < 0.02


def test_a_protocol_takes_no_other_runs_stages_and_a_panel_only_a_run_folders(tmp_path, capsys):
    """``panel run --protocol X --stages-from RUN`` is refused (a protocol starts from its own
    panel's caches), and so is ``--stages-from`` naming a folder without ``clips/``; both before
    any output."""
    manifest = tmp_path / "m.csv"
    manifest.write_text("clip_id,path\n")
    base = ["panel", "run", str(manifest), "--preset", "smoke", "--out", str(tmp_path / "run")]
    assert main([*base, "--protocol", "heldout", "--stages-from", str(tmp_path)]) == 2
    assert "a protocol starts from its own panel's stage caches" in capsys.readouterr().err
    assert main([*base, "--stages-from", str(tmp_path / "nope")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
