"""A8's family rules on ground-truth camera paths: every ControlBench path family is classified as
its own prompt family, and the rules see motion, not the world's coordinates."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controlbench.scenes import (
    PATH_FAMILIES,
    SCENE_KINDS,
    SPEEDS,
    PathSpec,
    build_scene,
    camera_path,
)
from controlbench.scenes.render import render_frame
from geot2v.families import (
    FamilyRules,
    family_compliance,
    family_rules,
    path_family,
    path_motion,
    scene_depth,
)
from geot2v.geometry import focal_from_fov, intrinsics, look_at, rot_axis_angle

#: the prompt family each procedural path family stands for (a pan is filed with lateral, as
#: "pan left/right" is by the prompt parser)
A8_FAMILY = {
    "orbit": "orbit",
    "dolly": "dolly/forward",
    "lateral": "lateral",
    "pan": "lateral",
    "roll": "roll",
    "tilt": "tilt",
}
SIZE = 24


def gt_paths(family: str):
    """Every scene kind x speed x 4 seeds x (no jitter, small jitter): poses and the GT scene depth
    of the first view (from the ray caster's hit points, through geot2v's own scene_depth)."""
    K = intrinsics(focal_from_fov(60.0, SIZE), SIZE, SIZE)
    for kind in SCENE_KINDS:
        sc = build_scene(kind, 0)
        for speed in SPEEDS:
            for seed in range(4):
                for jitter in (0.0, 0.004):
                    T = camera_path(
                        PathSpec(family, speed, 49, seed, jitter),
                        sc.eye,
                        sc.target,
                        sc.orbit_center,
                    )
                    _, z, X = render_frame(sc, K, T[0], SIZE, 1)
                    yield (kind, speed, seed, jitter), T, scene_depth(T, X[np.isfinite(z)])


@pytest.mark.parametrize("family", PATH_FAMILIES)
def test_every_ground_truth_path_family_is_classified_as_itself(family):
    got = Counter()
    misses = []
    for key, T, depth in gt_paths(family):
        assert depth is not None and depth > 0
        shown = path_family(T, depth)
        got[shown] += 1
        if shown != A8_FAMILY[family]:
            misses.append((key, shown))
        assert family_compliance(A8_FAMILY[family], T, depth).unit == "scene depth"
    n = sum(got.values())
    assert got[A8_FAMILY[family]] >= 0.9 * n, f"{family}: {dict(got)}; misses {misses[:5]}"


@pytest.mark.parametrize("family", PATH_FAMILIES)
def test_ground_truth_paths_comply_with_their_prompt_family(family):
    comp = [
        family_compliance(A8_FAMILY[family], T, depth).compliant for _, T, depth in gt_paths(family)
    ]
    assert np.mean(comp) >= 0.9


def test_a_pure_pan_is_lateral_and_not_an_orbit_and_a_pure_translation_is_no_pan():
    T0 = look_at((0, 0, -4), (0, 0, 0))
    yaw = [rot_axis_angle((0, 1, 0), a) for a in np.radians(np.linspace(-10, 10, 25))]
    pan = np.stack([np.concatenate([Q @ T0[:, :3], (Q @ T0[:, 3])[:, None]], 1) for Q in yaw])
    m = path_motion(pan, depth=4.0)
    assert m.translation < 1e-9 and np.degrees(m.rotation) == pytest.approx(20.0)
    rules = family_rules(m)
    assert rules["lateral"] and not rules["orbit"] and not rules["roll"] and not rules["tilt"]
    slide = np.stack([look_at((x, 0, -4), (x, 0, 0)) for x in np.linspace(-0.5, 0.5, 25)])
    m = path_motion(slide, depth=4.0)
    assert m.translation == pytest.approx(0.25) and m.rotation == pytest.approx(0.0, abs=1e-9)
    assert family_rules(m)["lateral"] and not family_rules(m)["orbit"]


def test_rules_without_points_fall_back_to_normalised_units_and_say_so():
    slide = np.stack([look_at((x, 0, -4), (x, 0, 0)) for x in np.linspace(-0.5, 0.5, 25)])
    c = family_compliance("lateral", slide, depth=None)
    assert c.compliant and c.unit == "normalised" and c.translation == pytest.approx(1.0)
    assert family_compliance("lateral", np.full((5, 3, 4), np.nan)).compliant is None


def test_thresholds_are_the_rules_data():
    spin = np.stack([look_at((0, 0, -4), (0, 0, 0))] * 2)
    spin[1, :, :3] = rot_axis_angle((0, 0, 1), np.radians(12)) @ spin[0, :, :3]
    assert family_rules(path_motion(spin, 4.0))["roll"]
    assert not family_rules(path_motion(spin, 4.0), FamilyRules(roll_rot_deg=13.0))["roll"]


@settings(max_examples=40, deadline=None)
@given(
    family=st.sampled_from(PATH_FAMILIES),
    seed=st.integers(0, 50),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    angle=st.floats(-np.pi, np.pi),
    shift=st.tuples(*[st.floats(-100, 100)] * 3),
    scale=st.floats(0.01, 100),
)
def test_family_is_invariant_to_a_similarity_transform_of_the_world(
    family, seed, axis, angle, shift, scale
):
    sc = build_scene("indoor_room", 0)
    T = camera_path(PathSpec(family, "slow", 25, seed), sc.eye, sc.target, sc.orbit_center)
    depth = 3.0
    Q = rot_axis_angle(axis, angle)  # world' = scale * Q world + shift
    R2 = T[:, :, :3] @ Q.T
    t2 = scale * T[:, :, 3] - np.einsum("nij,j->ni", R2, np.asarray(shift, float))
    T2 = np.concatenate([R2, t2[..., None]], 2)
    assert path_family(T2, depth * scale) == path_family(T, depth)
