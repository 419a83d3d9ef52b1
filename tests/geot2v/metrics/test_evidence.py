"""Video-evidence descriptors against closed forms on synthetic frames."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geot2v.metrics.evidence import DESCRIPTORS, DYNAMIC_PX, GROUPS, video_evidence


def _texture(seed=0, n=9, hw=48):
    rng = np.random.default_rng(seed)
    f = (rng.random((hw, hw, 3)) * 255).astype(np.uint8)
    f = cv2.resize(
        cv2.resize(f, (12, 12), interpolation=cv2.INTER_AREA),
        (hw, hw),
        interpolation=cv2.INTER_CUBIC,
    )
    return np.stack([np.roll(f, 2 * t, axis=1) for t in range(n)])


def _ev(frames, pair_flow=None, f_orig=0.0):
    pf = np.zeros(len(frames) - 1) if pair_flow is None else np.asarray(pair_flow, float)
    return video_evidence(frames, pf, f_orig)


def test_every_descriptor_is_computed_and_every_group_names_descriptors():
    d = _ev(_texture())
    assert set(d) == set(DESCRIPTORS) and all(np.isfinite(list(d.values())))
    assert {n.lstrip("-") for g in GROUPS.values() for n in g} <= set(DESCRIPTORS)


def test_a_static_clip_has_no_motion_no_flicker_and_no_interpolation_error():
    f = np.repeat(_texture()[:1], 9, axis=0)
    d = _ev(f)
    assert (
        d["frame_diff"] == 0
        and d["flicker"] == 0
        and d["interp_error"] == 0
        and d["dynamic_degree"] == 0
    )
    assert d["sharpness"] > 0 and d["entropy"] > 4  # texture is still there


def test_dynamic_degree_is_the_share_of_pairs_above_its_threshold():
    d = _ev(
        _texture(n=5), pair_flow=[0.0, DYNAMIC_PX * 2, DYNAMIC_PX * 0.5, DYNAMIC_PX * 3], f_orig=1.4
    )
    assert d["dynamic_degree"] == 0.5 and d["flow"] == 1.4


def test_a_blurred_clip_is_less_sharp_with_fewer_edges():
    f = _texture()
    blurred = np.stack([cv2.GaussianBlur(x, (0, 0), 2.0) for x in f])
    a, b = _ev(f), _ev(blurred)
    assert b["sharpness"] < 0.5 * a["sharpness"] and b["edge_density"] < a["edge_density"]


def test_flicker_of_alternating_brightness_is_twice_its_amplitude_and_a_fade_has_none():
    base = np.full((9, 16, 16, 3), 128, np.uint8)
    amp = 20
    flick = base.astype(int) + amp * np.array([(-1) ** t for t in range(9)])[:, None, None, None]
    d = _ev(flick.astype(np.uint8))
    # |m_t - mean of neighbours| = 2 amp
    assert d["flicker"] == pytest.approx(2 * amp / 255, rel=1e-5)
    assert d["interp_error"] == pytest.approx(2 * amp / 255, rel=1e-5)
    fade = (base.astype(int) + 10 * np.arange(9)[:, None, None, None]).astype(np.uint8)
    e = _ev(fade)
    assert (
        e["flicker"] < 1e-6
        and e["interp_error"] < 1e-6
        and e["frame_diff"] == pytest.approx(10 / 255, rel=1e-5)
    )


def test_flat_and_two_level_frames_closed_forms():
    flat = _ev(np.full((3, 8, 8, 3), 128, np.uint8))
    assert flat["entropy"] == 0 and flat["contrast"] == 0 and flat["edge_density"] == 0
    assert flat["colorfulness"] == 0 and flat["exposure"] == 1 and flat["sharpness"] == 0
    half = np.zeros((3, 8, 8, 3), np.uint8)
    half[:, :, 4:] = 255
    d = _ev(half)
    assert (
        d["entropy"] == pytest.approx(1.0)
        and d["contrast"] == pytest.approx(0.5)
        and d["exposure"] == 0
    )
    white = _ev(np.full((3, 8, 8, 3), 255, np.uint8))
    assert white["exposure"] == 0 and white["contrast"] == 0  # every pixel clipped


def test_uniform_grey_noise_has_nearly_eight_bits_of_entropy():
    g = (np.random.default_rng(1).random((3, 128, 128, 1)) * 256).astype(np.uint8)
    assert _ev(np.repeat(g, 3, axis=-1))["entropy"] > 7.9


def test_a_short_clip_has_nan_where_it_has_no_pair_or_triple():
    d = video_evidence(_texture(n=2), np.array([0.3]), 0.3)
    assert np.isnan(d["flicker"]) and np.isnan(d["interp_error"]) and np.isfinite(d["frame_diff"])


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(3, 8))
def test_descriptors_do_not_depend_on_the_direction_of_time(seed, n):
    """Every descriptor is symmetric in time: a clip played backwards has the same values."""
    f = _texture(seed, n=n, hw=24)
    pf = np.random.default_rng(seed).random(n - 1) * 3
    a, b = video_evidence(f, pf, 1.0), video_evidence(f[::-1], pf[::-1], 1.0)
    assert a == pytest.approx(b, rel=1e-6, abs=1e-9)
