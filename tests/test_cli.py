"""The command-line tools on the committed fixture."""

import json
from pathlib import Path

import numpy as np
import pytest

from geot2v.cli import main as geot2v_main

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "tiny_orbit"


def test_cameras_then_trajectory_writes_a1_figure(tmp_path, capsys):
    out = tmp_path / "cams"
    assert geot2v_main(["cameras", str(FIX / "frames"), "--backend", "oracle", "--gt", str(FIX / "gt.npz"),
                        "--size", "48", "--out", str(out)]) == 0
    summary = json.loads((out / "cameras.json").read_text())
    assert summary["frac_posed"] == 1.0 and (out / "colmap" / "cameras.txt").exists()
    assert geot2v_main(["trajectory", str(out)]) == 0
    traj = json.loads((out / "trajectory.json").read_text())
    assert traj["ok"] and 0 < traj["turn_deg"] < 360 and (out / "trajectory.png").stat().st_size > 5000
    # the COLMAP model alone is enough for the trajectory command
    assert geot2v_main(["trajectory", str(out / "colmap")]) == 0
    assert "turn" in capsys.readouterr().out


def test_profile_of_missing_file_exits_nonzero(tmp_path):
    assert geot2v_main(["profile", str(tmp_path / "nope.mp4"), "--preset", "smoke", "--out", str(tmp_path / "o")]) == 1
    prof = json.loads((tmp_path / "o" / "profile.json").read_text())
    assert prof["status"]["failed_stage"] == "ingest" and "no such file" in prof["status"]["reason"]
    assert all(v is None for v in prof["metrics"].values())  # NaN (written as null), never a number
    from geot2v.schema import validate

    assert validate(prof) == []


def test_paper_preset_fails_up_front_naming_the_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    rc = geot2v_main(["profile", str(FIX / "frames"), "--preset", "paper", "--out", str(tmp_path / "o"),
                      "--weights-dir", str(tmp_path)])
    assert rc == 2 and "alexnet-owt-7be5be79.pth" in capsys.readouterr().err
    assert not (tmp_path / "o" / "profile.json").exists()


def test_unknown_preset_suggests(capsys):
    assert geot2v_main(["profile", str(FIX / "frames"), "--preset", "ofline", "--out", "/tmp/x"]) == 2
    assert "did you mean offline" in capsys.readouterr().err


def test_fixture_gt_roundtrip():
    from geot2v.groundtruth import GroundTruth

    gt = GroundTruth.load(FIX / "gt.npz")
    assert gt.K.shape == (13, 3, 3) and gt.flow is None and np.isfinite(gt.T_w2c).all()


def test_profile_until_stops_and_resumes(tmp_path):
    """--until cameras stops after that stage (marked retry, not ok); a rerun finishes from the cache."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.io.video import write_png_folder
    from geot2v.profile import Profiler
    from geot2v.runspec import RunSpec

    preset = "smoke"
    _, gt_small = render_clip("object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(32, 1))
    frames, gt = render_clip("object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(64, 1))
    write_png_folder(tmp_path / "clip", frames)
    gt_small.save(tmp_path / "gt_small.npz")  # a ground truth that does not belong to these frames
    bad = Profiler(preset, out=tmp_path / "bad").run(tmp_path / "clip", gt_path=tmp_path / "gt_small.npz").to_dict()
    assert bad["status"]["failed_stage"] == "ingest" and "32x32 depth maps for 64x64" in bad["status"]["reason"]
    gt.save(tmp_path / "gt.npz")
    p1 = Profiler(RunSpec.build(preset, until="cameras"), out=tmp_path / "out").run(tmp_path / "clip",
                                                                               gt_path=tmp_path / "gt.npz").to_dict()
    st = p1["status"]
    assert not st["ok"] and st["retry"] and st["stopped_after"] == "cameras"
    assert st["completed"] == ["ingest", "flow", "cameras"] and "fit" in st["skipped"]
    cached = sorted(p.name.split("-")[0] for p in (tmp_path / "out" / "stages").iterdir())
    assert "cameras" in cached and "fit" not in cached
    p2 = Profiler(preset, out=tmp_path / "out").run(tmp_path / "clip", gt_path=tmp_path / "gt.npz").to_dict()
    assert p2["status"]["ok"] and p2["metrics"]["flow"] == p1["metrics"]["flow"]
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate

    for d in ("bad", "out"):
        assert validate(read_json(tmp_path / d / "profile.json")) == []


def test_code_hash_names_the_sources_that_ran(tmp_path):
    """Provenance's code_sha256 is a function of the package's Python sources alone: the same for a
    copy, different after a one-byte edit (a copied tree with a stale .git still says what ran)."""
    import shutil
    from pathlib import Path

    import geot2v
    from geot2v.profile import code_sha256

    src = Path(geot2v.__file__).parent
    copy = tmp_path / "geot2v"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert code_sha256(copy) == code_sha256() and len(code_sha256()) == 16
    f = copy / "metrics" / "__init__.py"
    f.write_text(f.read_text() + "\n")
    assert code_sha256(copy) != code_sha256()


def test_preset_settings_give_one_canonical_name():
    """--set FIELD=VALUE: the changed preset is named by its settings (sorted, defaults dropped), the
    name parses back to the same preset, and a wrong field or type is a SpecError naming it."""
    import pytest

    from geot2v.config import config_dict
    from geot2v.errors import SpecError
    from geot2v.io.atomic import hash_obj
    from geot2v.presets import get_preset, preset_spec

    spec = preset_spec("offline", ["train.tf32=true", "train.densify_grad_threshold=2e-4", "heldout_every=0"])
    assert spec == "offline:train.densify_grad_threshold=0.0002,train.tf32=True"
    assert preset_spec("offline", ["train.tf32=True", "train.densify_grad_threshold=0.0002"]) == spec
    assert preset_spec("offline", ["train.tf32=false"]) == "offline"  # the preset's own value
    p, base = get_preset(spec), get_preset("offline")
    assert p.name == spec and get_preset(p.name) == p and preset_spec(spec) == spec
    assert p.train.tf32 and p.train.densify_grad_threshold == 2e-4 and p.train.iterations == base.train.iterations
    assert p.camera == base.camera and hash_obj(config_dict(p)) != hash_obj(config_dict(base))
    assert get_preset(preset_spec("smoke", ["camera=colmap"])).camera == "colmap"
    assert preset_spec("smoke", ["camera=colmap"]) == "smoke:camera=colmap"
    for bad, why in (("train.nope=1", "not a settable field"), ("train.tf32=1", "expected bool"),
                     ("train.iterations=1.5", "expected int"), ("distances=dssim", "only scalar fields"),
                     ("name=x", "not a settable field"), ("tf32", "not FIELD=VALUE")):
        with pytest.raises(SpecError, match=why):
            preset_spec("offline", [bad])


def test_profile_records_the_preset_settings(tmp_path):
    from geot2v.io.atomic import read_json

    rc = geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--set", "train.iterations=100",
                      "--heldout-every", "4", "--out", str(tmp_path / "o"), "--until", "ingest"])
    assert rc == 1  # stopped after ingest, not ok
    prov = read_json(tmp_path / "o" / "profile.json")["provenance"]
    assert prov["preset"] == "smoke:heldout_every=4,train.iterations=100"


def test_write_npz_is_a_standard_npz_written_whole_or_not_at_all(tmp_path):
    """write_npz: np.load reads back every array with its dtype and shape (JSON strings and 0-d values
    included), the members are deflated at NPZ_LEVEL, and an array that would need pickling is refused
    without leaving a file behind."""
    import zipfile

    from geot2v.io.atomic import NPZ_LEVEL, write_npz

    arrays = {"frames": np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3), "K": np.eye(3),
              "meta": np.array('{"backend": "colmap"}'), "render_s": np.array(1.5)}
    write_npz(tmp_path / "a.npz", **arrays)
    z = np.load(tmp_path / "a.npz", allow_pickle=False)
    assert sorted(z.files) == sorted(arrays)
    assert all(np.array_equal(z[k], v) and z[k].dtype == v.dtype and z[k].shape == v.shape for k, v in arrays.items())
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED} and NPZ_LEVEL == 1
    with pytest.raises(ValueError, match="allow_pickle"):
        write_npz(tmp_path / "b.npz", o=np.array([{"a": 1}], dtype=object))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_append_json_grows_a_list_and_refuses_anything_else(tmp_path):
    """append_json (the benchmarks' result files): a missing file becomes a one-entry list, each call adds
    one entry at the end, and a file that is not a JSON list is an InputError naming it, left unchanged."""
    from geot2v.errors import InputError
    from geot2v.io.atomic import append_json, read_json

    path = tmp_path / "sub" / "rows.json"
    append_json(path, {"run": 1})
    append_json(path, {"run": 2})
    assert read_json(path) == [{"run": 1}, {"run": 2}]
    bad = tmp_path / "bad.json"
    bad.write_text('{"run": 0}\n')
    with pytest.raises(InputError, match="bad.json.*not a JSON list"):
        append_json(bad, {"run": 3})
    assert bad.read_text() == '{"run": 0}\n'
