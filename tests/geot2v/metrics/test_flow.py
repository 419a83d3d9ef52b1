"""CEMR and its pairs in closed form."""

import numpy as np
import pytest

from geot2v.clip import FairFormat, temporal_indices
from geot2v.metrics.flow import cemr, cemr_pair, cemr_pairs, mean_flow_magnitude


def test_cemr_closed_forms():
    rng = np.random.default_rng(0)
    f = rng.normal(0, 2, (3, 16, 16, 2))
    assert cemr(f, f)[0] == 1.0  # renders that move like the video
    assert abs(cemr(f, np.zeros_like(f))[0]) < 1e-5  # a static render explains nothing
    assert abs(cemr(f, -f)[0] + 1) < 1e-5  # opposite motion: 1 - 2|f| / (|f| + eps)
    assert cemr(np.zeros_like(f), f)[0] == -1.0  # frozen video, moving render
    assert cemr(np.zeros_like(f), np.zeros_like(f))[0] == -1.0  # no motion to explain
    # the norm is taken on the residual field: a rotated field of equal magnitude is not "explained"
    rot = np.stack([-f[..., 1], f[..., 0]], -1)
    assert cemr_pair(f[0], rot[0]) < 0
    assert cemr_pairs(49) == [0, 23, 47] and mean_flow_magnitude(np.zeros((1, 2, 2, 2))) == 0


def test_cemr_pairs_avoid_fair_format_repeats():

    # distinct frames: the paper's pairs
    assert cemr_pairs(49, source_indices=list(range(49))) == [
        0,
        23,
        47,
    ]
    for n_src in (13, 16, 25, 48):
        src, how = temporal_indices(n_src, 8.0, FairFormat())
        assert how == "uniform" and len(src) == 49
        pairs = cemr_pairs(49, source_indices=src)
        assert len(pairs) == 3 and all(src[i + 1] != src[i] for i in pairs)
        assert pairs[0] <= 2 and pairs[-1] >= 45  # still spread from the start to the end
    # one source frame: the 0/0 rule applies
    assert cemr_pairs(49, source_indices=[0] * 49) == [
        0,
        23,
        47,
    ]
    with pytest.raises(ValueError):
        cemr_pairs(49, source_indices=[0, 1])
