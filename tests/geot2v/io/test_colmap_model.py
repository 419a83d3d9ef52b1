"""The COLMAP text model round trip."""

import numpy as np

from geot2v.records import Cameras


def test_colmap_text_roundtrip_is_exact(tmp_path, small_orbit):
    from geot2v.io.colmap_model import read_colmap_model, write_colmap_text

    frames, gt = small_orbit
    rng = np.random.default_rng(0)
    K = gt.K.copy()
    K[:, 0, 0] *= 1 + 0.1 * rng.random(len(K))  # per-frame, anisotropic intrinsics
    cams = Cameras(
        K=K,
        T_w2c=gt.T_w2c,
        frame_status=["registered"] * len(K),
        points=rng.normal(0, 1, (50, 3)).astype(np.float32),
        colors=rng.integers(0, 255, (50, 3)).astype(np.uint8),
        backend="oracle",
    )
    write_colmap_text(cams, (64, 64), tmp_path / "m")
    assert {p.name for p in (tmp_path / "m").iterdir()} >= {
        "cameras.txt",
        "images.txt",
        "points3D.txt",
    }
    back = read_colmap_model(tmp_path / "m")
    assert np.allclose(back.K, K, atol=1e-9) and np.allclose(back.T_w2c, gt.T_w2c, atol=1e-9)
    assert np.allclose(np.sort(back.points, 0), np.sort(cams.points, 0), atol=1e-6)
