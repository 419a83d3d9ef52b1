"""The OpenCV flow backends against known displacements and procedural ground truth."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geot2v.errors import SpecError
from geot2v.flow import get_flow_backend
from geot2v.metrics.flow import endpoint_error
from tests.helpers import textured


@settings(max_examples=8, deadline=None)
@given(
    st.sampled_from(["farneback", "dis"]),
    st.integers(-3, 3),
    st.integers(-3, 3),
    st.integers(0, 100),
)
def test_integer_translation_is_recovered(name, dx, dy, seed):
    big = textured(160, 160, seed)
    a = big[32:128, 32:128]
    b = big[32 - dy : 128 - dy, 32 - dx : 128 - dx]  # content moves by (+dx, +dy)
    f = get_flow_backend(name)(a, b)
    inner = f[16:-16, 16:-16]
    assert (
        np.abs(np.median(inner[..., 0]) - dx) < 0.3 and np.abs(np.median(inner[..., 1]) - dy) < 0.3
    )


def test_farneback_epe_on_procedural_gt(small_lateral):
    frames, gt = small_lateral
    fb = get_flow_backend("farneback")
    epe = endpoint_error(fb(frames[0], frames[1]), gt.flow[0], gt.flow_valid[0])
    zero = endpoint_error(np.zeros_like(gt.flow[0]), gt.flow[0], gt.flow_valid[0])
    assert epe < 0.5 * zero


def test_unknown_backend_suggests():
    with pytest.raises(SpecError, match="did you mean farneback"):
        get_flow_backend("farnebak")
