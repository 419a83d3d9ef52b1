"""Outputs that never lie and runs that resume: stale files, corrupt caches, failed inputs fixed later,
option naming, exit codes. Each test fails on the behaviour before its fix."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from geot2v.cli import main as geot2v_main
from geot2v.runspec import RunSpec

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "tiny_orbit"


@pytest.fixture(scope="module")
def tiny_profile(tmp_path_factory):
    """The committed 49-frame fixture profiled once with the smoke preset (oracle cameras)."""
    out = tmp_path_factory.mktemp("tiny") / "p"
    assert geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--gt", str(FIX / "gt.npz"),
                        "--out", str(out)]) == 0
    return out


def test_a_corrupt_stage_cache_is_named_discarded_and_recomputed(tiny_profile, tmp_path, caplog):
    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    first = json.loads((out / "profile.json").read_text())
    for stage in ("flow", "static"):
        f = next((out / "stages").glob(f"{stage}-*.npz"))
        f.write_bytes(f.read_bytes()[:100])  # truncated
    fit = next((out / "stages").glob("fit-*.pt"))
    fit.write_bytes(b"not a checkpoint")
    assert geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--gt", str(FIX / "gt.npz"),
                        "--out", str(out)]) == 0
    again = json.loads((out / "profile.json").read_text())
    notes = " ".join(again["status"]["notes"])
    assert "unreadable stage cache discarded" in notes and "fit-" in notes and "flow-" in notes
    assert again["metrics"]["e_med"] == pytest.approx(first["metrics"]["e_med"], rel=1e-6)
    assert any("unreadable stage cache" in r.message for r in caplog.records)


def test_a_new_input_in_an_old_folder_leaves_none_of_the_old_files(tiny_profile, tmp_path):
    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    assert (out / "contact_sheet.png").exists() and (out / "colmap").exists()
    assert geot2v_main(["profile", str(tmp_path / "other.mp4"), "--preset", "smoke", "--out", str(out)]) == 1
    prof = json.loads((out / "profile.json").read_text())
    assert prof["status"]["failed_stage"] == "ingest" and prof["input"]["source"].endswith("other.mp4")
    for name in ("contact_sheet.png", "previews.npz", "gaussians.ply", "colmap"):
        assert not (out / name).exists(), name


def test_an_interrupted_run_never_leaves_an_ok_record(tiny_profile, tmp_path, monkeypatch):
    """A run that dies mid-way (here: a bug's exception in the fit stage) leaves the record that says so,
    not the previous run's ok one."""
    from geot2v.profile import Profiler

    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    shutil.rmtree(out / "stages")

    def boom(*a, **k):
        raise KeyError("a bug")
        yield  # unreachable: a generator, like the real stage

    import dataclasses

    import geot2v.profile

    monkeypatch.setattr(geot2v.profile, "STAGES", tuple(dataclasses.replace(s, run=boom) if s.name == "fit" else s
                                                        for s in geot2v.profile.STAGES))
    with pytest.raises(KeyError):
        Profiler("smoke", out=out).run(str(FIX / "frames"), gt_path=str(FIX / "gt.npz"))
    st = json.loads((out / "profile.json").read_text())["status"]
    assert not st["ok"] and st["retry"] and "unfinished" in st["reason"]
    # the record says how far the run got: what a panel's progress shows for a clip in flight
    from geot2v.panel.run import running_stage

    assert st["completed"] == ["ingest", "flow", "cameras", "trajectory"] and running_stage(out) == "p: fit"
    assert running_stage(tiny_profile) is None  # a finished record


def test_a_failed_input_is_retried_once_it_is_there(tiny_profile, tmp_path):
    """A clip that failed because its file was missing is redone when the file appears (its bytes changed);
    one that failed on the same bytes is kept unless --retry-failed."""
    from geot2v.panel.run import run_panel

    clip = tmp_path / "clip"
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path,gt_path\na,{clip},{FIX / 'gt.npz'}\n")
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["not_ok"] == 1
    assert json.loads((tmp_path / "run/clips/a/profile.json").read_text())["status"]["failed_stage"] == "ingest"
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["ran"] == 0 and s["skipped_done"] == 1  # still missing: nothing to retry
    shutil.copytree(FIX / "frames", clip)
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["ran"] == 1
    st = json.loads((tmp_path / "run/clips/a/profile.json").read_text())["status"]
    assert st["stopped_after"] == "flow"


def test_camera_option_renames_the_preset(tmp_path):
    """--camera X is --set camera=X: the profile records the preset it ran, so that a validation of the
    default camera backend does not vouch for it."""
    out = tmp_path / "p"
    geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--camera", "colmap", "--until", "flow",
                 "--out", str(out)])
    prov = json.loads((out / "profile.json").read_text())["provenance"]
    from geot2v.config import config_dict
    from geot2v.io.atomic import hash_obj
    from geot2v.presets import get_preset

    assert prov["preset"] == "smoke:camera=colmap"
    assert prov["config_hash"] == hash_obj(config_dict(get_preset("smoke:camera=colmap")))


def test_panel_run_says_what_it_rejected_and_fails_when_nothing_is_usable(tmp_path, capsys):
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\n../x,/a.mp4\nb/,/b.mp4\nb,/c.mp4\n")
    rc = geot2v_main(["panel", "run", str(man), "--preset", "smoke", "--out", str(tmp_path / "run")])
    io = capsys.readouterr()
    assert rc == 1
    assert "rejected manifest row 2 (../x)" in io.err and "same folder" in io.err
    assert "panel: 0 ok (0 done before), 1 not ok, 2 rejected rows of 3" in io.out
    assert "[1/1] b: not ok: " in io.err  # one progress line per clip where stderr is not a terminal


def test_input_flags_reach_the_profile_and_the_panel_table(tmp_path):
    import cv2

    d = tmp_path / "tiny"
    d.mkdir()
    rng = np.random.default_rng(0)
    base = (rng.random((10, 10, 3)) * 255).astype(np.uint8)
    for i in range(12):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.roll(base, i, axis=1))
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path\nt,{d}\n")
    from geot2v.panel.run import run_panel

    run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    st = json.loads((tmp_path / "run/clips/t/profile.json").read_text())["status"]
    assert {"upscaled_input", "short_input"} <= set(st["flags"]) and any("10x10" in n for n in st["notes"])
    import pandas as pd

    row = pd.read_parquet(tmp_path / "run" / "panel.parquet").iloc[0]
    assert row["upscaled_input"] and row["short_input"] and not row["truncated_input"]


def test_weights_without_a_published_hash_must_load_as_their_checkpoint(tmp_path):
    """Random bytes named alex.pth / model.pt fail up front (they used to pass and fail after the fit);
    a state dict with the expected keys passes."""
    import torch

    from geot2v.errors import WeightsMissing
    from geot2v.weights import LPIPS_ALEX, VGGT_1B, find_weights

    (tmp_path / "alex.pth").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(WeightsMissing, match="does not load"):
        find_weights(LPIPS_ALEX, tmp_path)
    torch.save({"other.weight": torch.zeros(2)}, tmp_path / "model.pt")
    with pytest.raises(WeightsMissing, match="lacks the aggregator"):
        find_weights(VGGT_1B, tmp_path)
    torch.save({f"lin{i}.model.1.weight": torch.zeros(1, 3, 1, 1) for i in range(5)}, tmp_path / "alex.pth")
    p, h = find_weights(LPIPS_ALEX, tmp_path)
    assert p == tmp_path / "alex.pth" and len(h) == 64


def test_the_paper_preset_names_every_missing_file_at_once(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    rc = geot2v_main(["profile", str(FIX / "frames"), "--preset", "paper", "--out", str(tmp_path / "o"),
                      "--weights-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    for name in ("alexnet-owt-7be5be79.pth", "alex.pth", "raft_large_C_T_SKHT_V2-ff5fadd5.pth", "model.pt"):
        assert name in err, name


def test_colmap_logs_stay_in_the_clip_folder(tmp_path):
    """COLMAP's glog files go to the camera stage's work folder, not /tmp (dozens after a panel before)."""
    import glob
    import tempfile

    from geot2v.camera.colmap import ColmapCameras

    before = set(glob.glob(str(Path(tempfile.gettempdir()) / "*.log.*")))
    rng = np.random.default_rng(1)
    cams = ColmapCameras().estimate((rng.random((6, 48, 48, 3)) * 255).astype(np.uint8), tmp_path / "work")
    assert not cams.ok and (tmp_path / "work" / "log").is_dir()
    assert set(glob.glob(str(Path(tempfile.gettempdir()) / "*.log.*"))) == before


def test_the_smoke_preset_on_a_clip_without_ground_truth_names_the_way_out(tmp_path, capsys):
    out = tmp_path / "p"
    assert geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--out", str(out)]) == 1
    st = json.loads((out / "profile.json").read_text())["status"]
    assert st["failed_stage"] == "cameras" and "--camera colmap" in st["reason"]
    err = capsys.readouterr().err
    assert "ingest done" in err and "flow done" in err  # the stages as they finish
