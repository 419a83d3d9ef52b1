"""The fair format: temporal policy, spatial crop, the Clip record."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from geot2v.clip import SPATIAL_POLICIES, FairFormat, SpatialMap, temporal_indices, to_fair_format
from geot2v.errors import InputError, ShapeError, SpecError
from geot2v.io.video import clip_from_frames
from tests.helpers import random_frames


@pytest.mark.parametrize(
    "n,fps,expect_policy",
    [
        (49, 8.0, "head"),
        (400, 60.0, "head"),
        (300, 60.0, "uniform"),
        (16, 8.0, "uniform"),
        (20, 1.0, "head"),
        (5, 1.0, "uniform"),
    ],
)
def test_temporal_policy_auto(n, fps, expect_policy):
    idx, how = temporal_indices(n, fps, FairFormat())
    assert how == expect_policy
    assert len(idx) == 49 and idx.min() >= 0 and idx.max() <= n - 1
    assert np.all(np.diff(idx) >= 0)
    if how == "head":  # 8 fps from the start: frame k at k/8 s
        assert np.allclose(idx / fps, np.arange(49) / 8.0, atol=0.5 / fps)
    else:  # uniform over the whole clip, both ends included
        assert idx[0] == 0 and idx[-1] == n - 1


def test_temporal_head_refuses_short_and_uniform_always_spans():
    with pytest.raises(InputError, match="needs 6.000 s"):
        temporal_indices(16, 8.0, FairFormat(temporal="head"))
    idx, how = temporal_indices(1000, 30.0, FairFormat(temporal="uniform"))
    assert how == "uniform" and idx[-1] == 999


def test_one_and_zero_frames_are_errors():
    with pytest.raises(InputError, match="at least 2 frames"):
        temporal_indices(1, 8.0, FairFormat())


def test_bad_policy_is_spec_error():
    with pytest.raises(SpecError, match="temporal"):
        FairFormat(temporal="middle")


@pytest.mark.parametrize("hw", [(480, 720), (720, 480), (40, 30), (256, 256), (3000, 4000)])
def test_spatial_fair_format(hw):
    c = clip_from_frames(random_frames(4, *hw), 8.0, "x")
    f = to_fair_format(c)
    assert f.frames.shape == (49, 256, 256, 3) and f.frames.dtype == np.uint8
    assert f.meta["fair_format"]["source_hw"] == list(hw)


def test_fair_format_is_centre_crop():
    # a portrait frame whose rows encode their index: the crop keeps the middle rows
    h, w = 512, 256
    img = np.repeat(np.linspace(0, 255, h).astype(np.uint8)[:, None], w, 1)
    c = clip_from_frames(np.stack([np.stack([img] * 3, -1)] * 2), 8.0, "p")
    f = to_fair_format(c).frames[0, :, :, 0].astype(float)
    assert abs(f[128].mean() - 127.5) < 2  # middle row of the output = middle row of the input


def test_clip_rejects_bad_arrays():
    with pytest.raises(ShapeError):
        clip_from_frames(np.zeros((3, 8, 8), np.uint8), 8.0, "x")
    with pytest.raises(InputError, match="fps"):
        clip_from_frames(np.zeros((3, 8, 8, 3), np.uint8), 0.0, "x")


def test_native_temporal_policy_keeps_every_frame_at_its_rate():
    c = clip_from_frames(random_frames(20, 30, 40), 10.0, "x")
    f = to_fair_format(c, FairFormat(temporal="native", spatial="native"))
    assert f.fps == 10.0 and np.array_equal(f.frames, c.frames)
    ff = f.meta["fair_format"]
    assert (
        ff["n_frames"] == 20
        and ff["fps"] == 10.0
        and ff["temporal_applied"] == "native"
        and ff["size"] == 30
    )


def test_aspect_policy_keeps_the_whole_frame():
    c = clip_from_frames(random_frames(3, 60, 120), 8.0, "x")
    f = to_fair_format(c, FairFormat(size=32, spatial="aspect", temporal="native"))
    assert f.frames.shape == (3, 32, 64, 3) and f.short_side == 32
    with pytest.raises(SpecError, match="spatial"):
        FairFormat(spatial="stretch")


@given(
    h=st.integers(8, 400),
    w=st.integers(8, 400),
    size=st.integers(8, 300),
    spatial=st.sampled_from(SPATIAL_POLICIES),
    u=st.floats(0, 1),
    v=st.floats(0, 1),
)
def test_intrinsics_follow_the_pixels(h, w, size, spatial, u, v):
    """A scene point's pixel in the source, carried through the format's resize and crop, is where
    the mapped intrinsics project it: one map for frames and cameras (closed form of resize +
    offset)."""
    sm = SpatialMap.of((h, w), FairFormat(size=size, spatial=spatial))
    K = np.array([[1.3 * w, 0, w / 2], [0, 1.3 * w, h / 2], [0, 0, 1.0]])
    # the point seen at source pixel (u w, v h)
    X = np.linalg.inv(K) @ np.array([u * w, v * h, 1.0]) * 2.5
    p = sm.intrinsics(K) @ X
    (nh, nw), (y0, x0) = sm.resized, sm.offset
    assert np.allclose(p[:2] / p[2], [u * w * nw / w - x0, v * h * nh / h - y0])
    assert min(sm.out) == (min(h, w) if spatial == "native" else size)
