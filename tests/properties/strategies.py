"""Hypothesis strategies shared by the property suite (one module, as the style guide asks)."""

import numpy as np
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

seeds = st.integers(0, 2**31 - 1)
scene_kinds = st.sampled_from(
    ["object_centric", "indoor_room", "outdoor_street", "repeated_structure", "appearance_stress"]
)
path_families = st.sampled_from(["orbit", "dolly", "lateral", "roll", "tilt"])
speeds = st.sampled_from(["slow", "fast"])
strengths = st.floats(0.05, 1.0)


@st.composite
def similarity(draw):
    """A random similarity transform (s, R, t) of world space."""
    seed = draw(seeds)
    rng = np.random.default_rng(seed)
    s = float(np.exp(rng.uniform(-2, 2)))
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(0, 10, 3)
    return s, R, t


@st.composite
def camera_paths(draw, min_len=3, max_len=60):
    """A smooth-ish random path of world-to-camera poses."""
    n = draw(st.integers(min_len, max_len))
    seed = draw(seeds)
    rng = np.random.default_rng(seed)
    k = rng.normal(0, 1, (4, 3))
    tt = np.linspace(0, 1, n)[:, None]
    c = k[0] + k[1] * tt + k[2] * tt**2 + 0.05 * rng.normal(0, 1, (n, 3))
    R = Rotation.from_rotvec(
        rng.normal(0, 0.3, 3) + np.outer(tt[:, 0], rng.normal(0, 0.5, 3))
    ).as_matrix()
    t = -np.einsum("nij,nj->ni", R, c)
    return np.concatenate([R, t[..., None]], 2)
