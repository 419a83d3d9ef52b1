"""Prompt camera families and their trajectory rules (Table A8, ``tab:camera-family-diagnostics``).

A prompt's camera language names a family (:func:`prompt_family`); the estimated camera path either
does what that family asks or not (:func:`family_compliance`). The paper calls its rules "minimal
deterministic" and describes them only as "orbit rotation, dolly monotonicity, lateral dominance,
roll angle, or tilt/vertical change"; the thresholds below are ours, named in :class:`FamilyRules`,
and held by a property test: the ground-truth ControlBench path of every family is classified as its
own family (:func:`path_family`, ``tests/properties/test_family_rules.py``).

A pan is a rotation, not a translation: "pan left/right" belongs to the lateral family and "pan
up/down" to tilt (as the prompt parser files them), so the lateral rule accepts a yaw about the
camera's own vertical axis with little travel, and the tilt rule a pitch about its horizontal axis.

Translation is measured against the scene depth (net camera travel over the median depth of the
scene points in the first view, the usual baseline-to-depth ratio) when the backend gives points;
without points it falls back to A5's normalised units, and the rule record says which unit it used.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import spearmanr

from geot2v.geometry import camera_centers, rotation_angle_deg

FAMILIES = ("orbit", "dolly/forward", "lateral", "roll", "tilt", "mixed/other")
_PATTERNS = {
    "roll": r"\b(barrel[- ]roll|rolls?|rolling|dutch angle)\b",
    "orbit": r"\b(orbit\w*|360[- ]degree|circles? around|arcs? around|revolv\w*|circling)\b",
    "tilt": r"\b(tilt\w*|pans? (up|down)|panning (up|down)|crane\w*|pedestal (up|down))\b",
    "lateral": (
        r"\b(lateral\w*|truck\w*|slides?|sliding|sideways|side[- ]to[- ]side|pans? (left|right)"
        r"|panning (left|right)|strafe\w*)\b"
    ),
    "dolly/forward": (
        r"\b(dolly\w*|push(es)? in|moves? forward|forward|fly[- ]?through|walk[- ]?through"
        r"|glides? (through|toward|forward)|approach\w*|pulls? (back|out)|zoom\w*|advanc\w*"
        r"|travel\w* (through|down|along))\b"
    ),
}
#: the order in which :func:`path_family` tries the rules: the most specific motion first (a barrel
#: roll usually also travels forward, an orbit also yaws, a tilt shot may rise)
PRIORITY = ("roll", "orbit", "tilt", "dolly/forward", "lateral")


def prompt_family(prompt: str) -> str:
    """Deterministic camera-language parser: the one family whose words the prompt uses, or
    ``mixed/other`` when it uses none or several (roll wins: a barrel roll usually also travels).

    >>> prompt_family("a slow, deliberate 360-degree orbit captures a marble bust")
    'orbit'
    >>> prompt_family("The camera embarks on a dynamic barrel-roll journey through a corridor")
    'roll'
    >>> prompt_family("the camera pans left across a quiet harbour")
    'lateral'
    >>> prompt_family("a static shot of a lake")
    'mixed/other'
    """
    p = prompt.lower()
    hits = [f for f, pat in _PATTERNS.items() if re.search(pat, p)]
    if "roll" in hits:
        return "roll"
    return hits[0] if len(hits) == 1 else "mixed/other"


@dataclass(frozen=True)
class FamilyRules:
    """The thresholds of A8's rules (degrees, fractions, and travel in the motion's unit)."""

    orbit_rot_deg: float = 15.0  # an orbit turns at least this much about a near-vertical axis ...
    orbit_travel_depth: float = (
        0.1  # ... while travelling at least this fraction of the scene depth
    )
    orbit_travel_norm: float = 0.3  # (the same in A5's normalised units, without scene points)
    min_travel_depth: float = (
        0.03  # a translation rule needs this much travel (not jitter), scene depth units
    )
    axis_cone_deg: float = 45.0  # "about the camera's y / x / z axis": within this angle of it
    dolly_monotonic: float = 0.8  # |Spearman| of the centres along the mean optical axis
    dolly_forward_frac: float = 0.5  # forward share of the net displacement
    lateral_frac: float = 0.7  # sideways share of the net displacement
    pan_rot_deg: float = 8.0  # a pan: yaw of at least this much with less travel than an orbit
    roll_rot_deg: float = 10.0
    tilt_rot_deg: float = 8.0
    tilt_vertical_frac: float = (
        0.7  # or a vertical share of the net displacement (a crane, a pedestal)
    )


@dataclass(frozen=True)
class PathMotion:
    """What A8's rules read off a camera path, in the first camera's frame."""

    translation: float  # net centre displacement first -> last, in ``unit``
    unit: str  # "scene depth" or "normalised" (A5's centre scale)
    rotation: float  # geodesic rotation first -> last, radians
    axis: tuple  # its unit axis in the first camera's frame (0, 0, 0) without rotation
    along: tuple  # |share| of the net displacement along the mean camera x, y, z axes
    forward_monotonic: float  # |Spearman| of the centres' positions along the mean optical axis


def scene_depth(T_w2c: np.ndarray, points: np.ndarray | None, min_points: int = 10) -> float | None:
    """Median depth of the scene points in front of the first camera, or None with fewer than
    ``min_points`` of them.

    >>> from geot2v.geometry import look_at
    >>> T = look_at((0, 0, -4), (0, 0, 0))[None]
    >>> scene_depth(T, np.random.default_rng(0).normal(0, 0.1, (50, 3))) > 3.9
    True
    """
    if points is None or len(points) == 0:
        return None
    R, t = np.asarray(T_w2c[0][:3, :3]), np.asarray(T_w2c[0][:3, 3])
    z = (np.asarray(points, np.float64) @ R.T + t)[:, 2]
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) if len(z) >= min_points else None


def _rot_axis(R: np.ndarray) -> np.ndarray:
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(w)
    return w / n if n > 1e-12 else np.zeros(3)


def path_motion(T_w2c: np.ndarray, depth: float | None = None) -> PathMotion | None:
    """The rotation, travel and displacement shares of a path of (T, 3, 4) world-to-camera poses, or
    None when a pose is missing or there are fewer than two."""
    T = np.asarray(T_w2c, np.float64)
    if T.ndim != 3 or len(T) < 2 or not np.isfinite(T).all():
        return None
    R, c = T[:, :3, :3], camera_centers(T[:, :3])
    d = c[-1] - c[0]
    if depth is not None and depth > 0:
        scale, unit = depth, "scene depth"
    else:
        m = c - c.mean(0)  # A5's centre scale (geot2v.trajectory.normalize_centers)
        scale = max(
            float(np.percentile(np.linalg.norm(m, axis=1), 95)),
            float(np.ptp(c, axis=0).max()),
            1e-8,
        )
        unit = "normalised"
    # mean camera x, y, z axes in world
    axes = [v / max(np.linalg.norm(v), 1e-12) for v in np.mean(R, 0)]
    net = float(np.linalg.norm(d))
    along = tuple(abs(float(d @ v)) / (net + 1e-12) for v in axes)
    proj = c @ axes[2]
    mono = (
        abs(float(spearmanr(np.arange(len(proj)), proj)[0]))
        if np.ptp(proj) > 1e-12 * (1 + net)
        else 0.0
    )
    return PathMotion(
        net / scale,
        unit,
        float(np.radians(rotation_angle_deg(R[-1], R[0]))),
        tuple(_rot_axis(R[-1] @ R[0].T).tolist()),
        along,
        mono,
    )


def family_rules(m: PathMotion, r: FamilyRules = FamilyRules()) -> dict[str, bool]:
    """Which of A8's family rules a path's motion satisfies (``mixed/other``: any of them)."""
    cone = np.cos(np.radians(r.axis_cone_deg))
    # rotation about the camera's x (0), y (1) or z (2) axis
    about = lambda k: abs(m.axis[k]) >= cone
    deg = np.degrees(m.rotation)
    depth_units = m.unit == "scene depth"
    orbit_travel = r.orbit_travel_depth if depth_units else r.orbit_travel_norm
    travels = m.translation >= r.min_travel_depth if depth_units else m.translation > 0
    out = {
        "orbit": deg >= r.orbit_rot_deg and about(1) and m.translation >= orbit_travel,
        "dolly/forward": travels
        and m.forward_monotonic >= r.dolly_monotonic
        and m.along[2] >= r.dolly_forward_frac,
        "lateral": (travels and m.along[0] >= r.lateral_frac)
        or (deg >= r.pan_rot_deg and about(1) and m.translation < orbit_travel),
        "roll": deg >= r.roll_rot_deg and about(2),
        "tilt": (deg >= r.tilt_rot_deg and about(0))
        or (travels and m.along[1] >= r.tilt_vertical_frac),
    }
    return {k: bool(v) for k, v in out.items()} | {"mixed/other": any(out.values())}


def path_family(
    T_w2c: np.ndarray, depth: float | None = None, r: FamilyRules = FamilyRules()
) -> str:
    """The one family a camera path shows: the first of :data:`PRIORITY` whose rule holds, else
    ``mixed/other`` (also for a path with a missing pose).

    >>> from geot2v.geometry import look_at
    >>> T = np.stack([look_at((x, 0, -4), (x, 0, 0)) for x in np.linspace(0, 1, 9)])
    >>> path_family(T, depth=4.0)
    'lateral'
    """
    m = path_motion(T_w2c, depth)
    if m is None:
        return "mixed/other"
    ok = family_rules(m, r)
    return next((f for f in PRIORITY if ok[f]), "mixed/other")


@dataclass(frozen=True)
class Compliance:
    """Whether a clip's camera path does what its prompt's camera family asks (A8), with the
    numbers."""

    family: str
    compliant: bool | None
    translation: float  # net centre displacement, in ``unit``
    rotation: float  # geodesic rotation first -> last, radians
    rule: str
    unit: str = ""
    path_family: str = ""  # the family the path itself shows (path_family)

    def as_dict(self) -> dict:
        """The JSON form recorded in ``profile.json``."""
        return asdict(self)


def family_compliance(
    family: str, T_w2c: np.ndarray, depth: float | None = None, r: FamilyRules = FamilyRules()
) -> Compliance:
    """A8: does the path satisfy the rule of the prompt's ``family`` (``mixed/other``: any rule)?
    ``None`` for a path with a missing pose, which no rule can judge."""
    m = path_motion(T_w2c, depth)
    if m is None:
        return Compliance(
            family, None, float("nan"), float("nan"), "no camera path: a pose is missing"
        )
    ok = family_rules(m, r)
    shown = next((f for f in PRIORITY if ok[f]), "mixed/other")
    return Compliance(
        family,
        ok[family],
        m.translation,
        m.rotation,
        "any family rule" if family == "mixed/other" else family,
        m.unit,
        shown,
    )
