"""Similarity transforms of camera models."""

import numpy as np


def test_reference_frame_keeps_every_projection():
    """The VGGT-convention re-expression of a reconstruction (world = camera ref, median point
    distance 1) is a similarity: every pixel projection is unchanged, unposed rows stay NaN."""
    from geot2v.geometry import camera_centers, intrinsics, look_at, project, to_reference_frame

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 400.0 + [0, 0, 5000.0]  # a far, arbitrary-scale SfM model
    T = np.stack([look_at(c, [0, 0, 5000.0]) for c in rng.normal(size=(6, 3)) * 300.0])
    T[4] = np.nan  # an unposed frame
    K = intrinsics(220.0, 256, 256)
    T2, P2, s = to_reference_frame(T, pts, ref=1)
    assert np.allclose(T2[1], np.eye(4)[:3]) and np.isnan(T2[4]).all()
    assert np.isclose(np.median(np.linalg.norm(P2, axis=1)), 1.0)
    assert np.isclose(
        s * np.linalg.norm(np.diff(camera_centers(T[:2]), axis=0)),
        np.linalg.norm(np.diff(camera_centers(T2[:2]), axis=0)),
    )
    for i in (0, 1, 2, 3, 5):
        uv, z = project(K, T[i], pts)
        uv2, z2 = project(K, T2[i], P2)
        assert np.allclose(uv, uv2, atol=1e-6) and np.allclose(z * s, z2)
