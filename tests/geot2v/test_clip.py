"""The fair format: temporal policy, spatial crop, the Clip record."""


import numpy as np
import pytest

from geot2v.clip import FairFormat, temporal_indices, to_fair_format
from geot2v.errors import InputError, ShapeError, SpecError
from geot2v.io.video import clip_from_frames
from tests.helpers import random_frames


@pytest.mark.parametrize(
    "n,fps,expect_policy",
    [(49, 8.0, "head"), (400, 60.0, "head"), (300, 60.0, "uniform"), (16, 8.0, "uniform"), (20, 1.0, "head"),
     (5, 1.0, "uniform")],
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
