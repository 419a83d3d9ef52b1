"""The command-line tools on the committed fixture."""

import json

import numpy as np

from geot2v.cli import main as geot2v_main
from tests.helpers import FIX


def test_cameras_then_trajectory_writes_a1_figure(tmp_path, capsys):
    out = tmp_path / "cams"
    assert (
        geot2v_main(
            [
                "cameras",
                str(FIX / "frames"),
                "--backend",
                "oracle",
                "--gt",
                str(FIX / "gt.npz"),
                "--size",
                "48",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "cameras.json").read_text())
    assert summary["frac_posed"] == 1.0 and (out / "colmap" / "cameras.txt").exists()
    assert geot2v_main(["trajectory", str(out)]) == 0
    traj = json.loads((out / "trajectory.json").read_text())
    assert (
        traj["ok"] and 0 < traj["turn_deg"] < 360 and (out / "trajectory.png").stat().st_size > 5000
    )
    # the COLMAP model alone is enough for the trajectory command
    assert geot2v_main(["trajectory", str(out / "colmap")]) == 0
    assert "turn" in capsys.readouterr().out


def test_profile_of_missing_file_exits_nonzero(tmp_path):
    assert (
        geot2v_main(
            [
                "profile",
                str(tmp_path / "nope.mp4"),
                "--preset",
                "smoke",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 1
    )
    prof = json.loads((tmp_path / "o" / "profile.json").read_text())
    assert prof["status"]["failed_stage"] == "ingest" and "no such file" in prof["status"]["reason"]
    assert all(v is None for v in prof["metrics"].values())  # NaN (written as null), never a number
    from geot2v.schema import validate

    assert validate(prof) == []


def test_paper_preset_fails_up_front_naming_the_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    rc = geot2v_main(
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "paper",
            "--out",
            str(tmp_path / "o"),
            "--weights-dir",
            str(tmp_path),
        ]
    )
    assert rc == 2 and "alexnet-owt-7be5be79.pth" in capsys.readouterr().err
    assert not (tmp_path / "o" / "profile.json").exists()


def test_unknown_preset_suggests(capsys):
    assert (
        geot2v_main(["profile", str(FIX / "frames"), "--preset", "ofline", "--out", "/tmp/x"]) == 2
    )
    assert "did you mean offline" in capsys.readouterr().err


def test_fixture_gt_roundtrip():
    from geot2v.groundtruth import GroundTruth

    gt = GroundTruth.load(FIX / "gt.npz")
    assert gt.K.shape == (13, 3, 3) and gt.flow is None and np.isfinite(gt.T_w2c).all()


def test_camera_option_renames_the_preset(tmp_path):
    """--camera X is --set camera=X: the profile records the preset it ran, so that a validation of
    the default camera backend does not vouch for it."""
    out = tmp_path / "p"
    geot2v_main(
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--camera",
            "colmap",
            "--until",
            "flow",
            "--out",
            str(out),
        ]
    )
    prov = json.loads((out / "profile.json").read_text())["provenance"]
    from geot2v.config import config_dict
    from geot2v.io.atomic import hash_obj
    from geot2v.presets import get_preset

    assert prov["preset"] == "smoke:camera=colmap"
    assert prov["config_hash"] == hash_obj(config_dict(get_preset("smoke:camera=colmap")))


def test_the_smoke_preset_on_a_clip_without_ground_truth_names_the_way_out(tmp_path, capsys):
    out = tmp_path / "p"
    assert (
        geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--out", str(out)]) == 1
    )
    st = json.loads((out / "profile.json").read_text())["status"]
    assert st["failed_stage"] == "cameras" and "--camera colmap" in st["reason"]
    err = capsys.readouterr().err
    assert "ingest done" in err and "flow done" in err  # the stages as they finish
