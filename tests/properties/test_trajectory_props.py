"""Properties of the A5 trajectory descriptors and the gate."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geot2v.trajectory import (
    GateConfig,
    active_gate,
    arc_resample,
    cumulative_turn_deg,
    sg_order,
    sg_window,
    trajectory_descriptors,
)
from tests.properties.strategies import camera_paths, similarity


def transform_poses(T, s, R, t):
    """Cameras after x_world' = s R x_world + t (the same images)."""
    Rc, tc = T[:, :, :3], T[:, :, 3]
    Rn = Rc @ R.T
    tn = s * tc - np.einsum("nij,j->ni", Rn, t)
    return np.concatenate([Rn, tn[..., None]], 2)


@settings(max_examples=60, deadline=None)
@given(camera_paths(), similarity())
def test_descriptors_invariant_to_similarity(T, sim):
    a = trajectory_descriptors(T)
    b = trajectory_descriptors(transform_poses(T, *sim))
    assert a.ok == b.ok
    if a.ok:
        assert np.isclose(a.turn_deg, b.turn_deg, atol=1e-6, rtol=1e-6)
        assert np.isclose(a.jitter, b.jitter, rtol=1e-6)
        # A5's scale uses the *per-axis* range, which a rotation changes (by at most sqrt 3),
        # so the normalised path length is invariant to translation and scale but only bounded
        # under rotation. Checked exactly for (s, I, t) and as a bound for (s, R, t).
        s, R, t = sim
        c = trajectory_descriptors(transform_poses(T, s, np.eye(3), t))
        assert np.isclose(a.path_per_step, c.path_per_step, rtol=1e-6, atol=1e-12)
        ratio = b.path_per_step / a.path_per_step
        assert 1 / np.sqrt(3) - 1e-9 <= ratio <= np.sqrt(3) + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 500))
def test_sg_window_rule(n):
    w = sg_window(n)
    if n < 3:
        assert w == 0
    else:
        assert w % 2 == 1 and 3 <= w <= min(11, n)
        assert w == 11 or w + 2 > n  # the largest that fits
        assert sg_order(w) == min(3, w - 1)


def _circle_poses(n, turns=1.0, radius=3.0):
    a = np.linspace(0, 2 * np.pi * turns, n)
    c = np.stack([radius * np.cos(a), np.zeros(n), radius * np.sin(a)], 1)
    T = np.zeros((n, 3, 4))
    T[:, :, :3] = np.eye(3)
    T[:, :, 3] = -c
    return T


@settings(max_examples=30, deadline=None)
@given(st.integers(30, 200), st.floats(0.1, 100))
def test_circle_turns_one_revolution(n, radius):
    # 10 arc-length samples of a closed circle: 9 chords of 40 deg each, 8 turns -> 320 deg (= 8/9 x
    # 360)
    tr = trajectory_descriptors(_circle_poses(n, 1.0, radius))
    assert abs(tr.turn_deg - 320.0) < 6.0
    assert tr.turn_deg <= 360.0


@settings(max_examples=50, deadline=None)
@given(st.integers(5, 100), similarity())
def test_straight_line_turns_zero(n, sim):
    s, R, t = sim
    c = np.outer(np.linspace(0, 1, n), R[0]) * s + t
    T = np.zeros((n, 3, 4))
    T[:, :, :3] = np.eye(3)
    T[:, :, 3] = -c
    tr = trajectory_descriptors(T)
    assert tr.ok and tr.turn_deg < 1e-3 and abs(tr.jitter - 1) < 1e-6


def test_arc_of_phi_gives_eight_ninths_phi():
    for phi in (30, 90, 180):
        a = np.radians(np.linspace(0, phi, 400))
        pts = np.stack([np.cos(a), np.sin(a), 0 * a], 1)
        assert abs(cumulative_turn_deg(arc_resample(pts)) - phi * 8 / 9) < 0.5


def test_failed_trajectories_are_records_not_numbers():
    T = _circle_poses(20)
    T[3] = np.nan
    assert not trajectory_descriptors(T).ok and "non-finite" in trajectory_descriptors(T).reason
    assert "at least 3" in trajectory_descriptors(T[:2]).reason
    still = np.repeat(T[:1], 10, 0)
    r = trajectory_descriptors(still)
    assert not r.ok and "degenerate" in r.reason and np.isnan(r.turn_deg)
    g = active_gate(5.0, r)
    assert not g.active and not g.camera_ok and "failed camera" in g.reasons[0]


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 10), st.floats(0, 10), camera_paths())
def test_gate_monotone_in_flow(f1, f2, T):
    tr = trajectory_descriptors(T)
    lo, hi = sorted((f1, f2))
    assert active_gate(hi, tr).active >= active_gate(lo, tr).active


def test_gate_thresholds_are_config():
    tr = trajectory_descriptors(_circle_poses(49, 0.5))
    assert active_gate(0.27, tr).active and not active_gate(0.25, tr).active
    assert not active_gate(0.27, tr, GateConfig(turn_threshold=100)).active
    assert "cumulative turn" in active_gate(0.27, tr, GateConfig(turn_threshold=100)).reasons[0]


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000), st.integers(3, 200))
def test_straight_paths_do_not_turn(seed, n):
    """Collinear points in any direction and at any spacing: Theta_s = 0 to rounding. Stored points
    sit off their line by ~eps * |p|, which tilts a chord of length c by ~eps * |p| / c, so the
    rounding bound is eps * max|p| * sum(2 / c) (the worst of 12k draws reaches 0.84 of it; an
    arccos of the chord cosines would add ~1e-6 degrees per joint whatever the spacing)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    pts = rng.normal(0, 10, 3) + np.sort(rng.uniform(0, 5, n))[:, None] * d
    pts = pts[np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]]
    if len(pts) >= 3:
        chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        rounding = np.degrees(np.finfo(float).eps * np.abs(pts).max() * (2 / chords).sum())
        assert cumulative_turn_deg(pts) <= 2 * rounding
