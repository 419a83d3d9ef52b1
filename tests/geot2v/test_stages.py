"""The declared stages: what each computes and records."""


import numpy as np

from geot2v.io.video import write_png_folder
from geot2v.records import Cameras
from geot2v.runspec import RunSpec


def test_small_presets_estimate_cameras_at_the_camera_size_and_scale_the_intrinsics(tmp_path, monkeypatch):
    """A preset working at 64² with estimated cameras (smoke with --camera colmap) gives the backend
    the clip at camera_size (256²) and scales K to 64² (the same centre crop): f and c divide by 4."""
    import glob

    import geot2v.camera as cam
    from geot2v.profile import Profiler

    seen = []

    class Fake:
        name = "fake"

        def estimate(self, frames, workdir, gt=None):
            n, h, w = frames.shape[:3]
            seen.append((h, w))
            K = np.tile(np.array([[1.2 * w, 0, w / 2], [0, 1.2 * w, h / 2], [0, 0, 1.0]]), (n, 1, 1))
            T = np.tile(np.eye(4)[:3], (n, 1, 1))
            return Cameras(K=K, T_w2c=T, frame_status=["registered"] * n, points=np.zeros((8, 3), np.float32),
                           colors=np.zeros((8, 3), np.uint8), backend="fake")

        def config(self):
            return {}

    monkeypatch.setattr(cam, "get_camera_backend", lambda name, **kw: Fake())
    rng = np.random.default_rng(0)
    src = tmp_path / "clip"
    write_png_folder(src, rng.integers(0, 255, (49, 300, 400, 3), dtype=np.uint8))
    Profiler(RunSpec.build("smoke", ["camera=colmap"], until="cameras"), out=tmp_path / "out").run(str(src))
    assert seen == [(256, 256)]
    z = np.load(glob.glob(str(tmp_path / "out" / "stages" / "cameras-*.npz"))[0])
    assert np.allclose(z["K"][0], [[1.2 * 64, 0, 32], [0, 1.2 * 64, 32], [0, 0, 1]])
