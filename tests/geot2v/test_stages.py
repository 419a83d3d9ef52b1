"""The declared stages: what each computes and records."""

import numpy as np

from geot2v.io.video import write_png_folder
from geot2v.records import Cameras
from geot2v.runspec import RunSpec


def test_small_presets_estimate_cameras_at_the_camera_size_and_scale_the_intrinsics(
    tmp_path, monkeypatch
):
    """A preset working at 64² with estimated cameras (smoke with --camera colmap) gives the backend
    the clip at camera_size (256²) and scales K to 64² (the same centre crop): f and c divide by
    4."""
    import glob

    import geot2v.stages as stages
    from geot2v.profile import Profiler

    seen = []

    class Fake:
        name = "fake"

        def estimate(self, frames, workdir, gt=None):
            n, h, w = frames.shape[:3]
            seen.append((h, w))
            K = np.tile(
                np.array([[1.2 * w, 0, w / 2], [0, 1.2 * w, h / 2], [0, 0, 1.0]]), (n, 1, 1)
            )
            T = np.tile(np.eye(4)[:3], (n, 1, 1))
            return Cameras(
                K=K,
                T_w2c=T,
                frame_status=["registered"] * n,
                points=np.zeros((8, 3), np.float32),
                colors=np.zeros((8, 3), np.uint8),
                backend="fake",
            )

        def config(self):
            return {}

    monkeypatch.setattr(stages, "get_camera_backend", lambda name, weights_dir=None, **kw: Fake())
    rng = np.random.default_rng(0)
    src = tmp_path / "clip"
    write_png_folder(src, rng.integers(0, 255, (49, 300, 400, 3), dtype=np.uint8))
    Profiler(RunSpec.build("smoke", ["camera=colmap"], until="cameras"), out=tmp_path / "out").run(
        str(src)
    )
    assert seen == [(256, 256)]
    z = np.load(glob.glob(str(tmp_path / "out" / "stages" / "cameras-*.npz"))[0])
    assert np.allclose(z["K"][0], [[1.2 * 64, 0, 32], [0, 1.2 * 64, 32], [0, 0, 1]])


def test_metrics_stage_adds_flow_backends_and_static_baselines_without_a_refit(
    tiny_profile, tmp_path
):
    """``cemr_flows`` recomputes CEMR with further flow backends on the same MedianGS renders (the
    fit and the primary CEMR are reused unchanged); a backend without weights gives NaN with its
    reason. Image proxies of a moving camera's clip are far worse static models than MedianGS."""
    import shutil

    from geot2v.cli import main
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate
    from tests.helpers import FIX

    base = read_json(tiny_profile / "profile.json")
    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    fits = sorted(p.name for p in (out / "stages").glob("fit-*"))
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
                "cemr_flows=dis+raft",
                "--weights-dir",
                str(tmp_path / "none"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    prof = read_json(out / "profile.json")
    m, b = prof["metrics"], prof["cemr"]["backends"]
    assert validate(prof) == [] and sorted(p.name for p in (out / "stages").glob("fit-*")) == fits
    assert m["cemr"] == base["metrics"]["cemr"] and m["e_med"] == base["metrics"]["e_med"]
    assert -1 <= m["cemr_dis"] <= 1 and len(b["dis"]["per_pair"]) == len(prof["cemr"]["pairs"])
    assert (
        m["cemr_raft"] is None
        and "raft" in b["raft"]["reason"].lower()
        and b["raft"]["per_pair"] == []
    )
    assert any(n.startswith("CEMR with raft not computed") for n in prof["status"]["notes"])
    for k in ("e_image_median", "e_image_mean", "e_image_sharp"):
        assert m[k] > 2 * m["e_med"], k
    assert m["e_mean"] == m["e_mean_dssim"] and m["flow_med_residual"] >= 0
