"""The oracle camera backend."""

import numpy as np
import pytest


def test_oracle_backend(small_orbit):
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.groundtruth import GroundTruth

    frames, gt = small_orbit
    c = OracleCameras(max_points=2000).estimate(frames, None, gt)
    assert c.ok and len(c.points) == 2000 and c.evidence["camera_confidence"] == 1.0
    # the depth-derived points lie on the surfaces the ground-truth depth sees
    from geot2v.geometry import project

    uv, z = project(c.K[0], c.T_w2c[0], c.points.astype(np.float64))
    px, py = np.floor(uv).astype(int).T
    inside = (z > 0) & (px >= 0) & (px < 64) & (py >= 0) & (py < 64)
    d = gt.depth[0][py[inside], px[inside]]
    on_surface = np.abs(d - z[inside]) < 0.05 * z[inside]
    assert inside.sum() > 200 and on_surface.mean() > 0.6  # the rest are occluded from frame 0
    with pytest.raises(StageFailed, match="no ground-truth cameras"):
        OracleCameras().estimate(frames, None, GroundTruth())
