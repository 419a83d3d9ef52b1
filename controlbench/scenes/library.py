"""Five procedural static scene types echoing the paper's prompt categories (Sec. 4.1).

Each builder is a deterministic function of a seed and returns a :class:`Scene`: primitives plus
a camera *rig* (start eye, look-at target, orbit centre) that the camera paths are built from.
World axes: y points down (floor at y = 0, things above it at negative y), matching OpenCV
cameras whose image y points down.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controlbench.scenes.raycast import Cylinder, Disc, Rect, Sphere, Texture, box
from geot2v.errors import SpecError

SCENE_KINDS = (
    "object_centric",
    "indoor_room",
    "outdoor_street",
    "repeated_structure",
    "appearance_stress",
)


@dataclass(frozen=True)
class Scene:
    """A procedural static scene: its primitives, camera placement and orbit centre."""

    kind: str
    seed: int
    prims: tuple
    eye: tuple
    target: tuple
    orbit_center: tuple
    fov_deg: float = 60.0
    meta: dict = field(default_factory=dict)


class _Palette:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.k = 0

    def tex(
        self, scale=0.35, pattern="noise", pattern_scale=1.0, contrast=1.0, dark=0.1, bright=0.95
    ):
        r = self.rng
        base = r.random(3)
        cols = (
            tuple(np.clip(dark + 0.35 * base * r.random(3), 0, 1)),
            tuple(np.clip(0.3 + 0.6 * r.random(3), 0, 1)),
            tuple(np.clip(bright - 0.3 * r.random(3), 0, 1)),
        )
        self.k += 1
        return Texture(
            cols,
            scale=scale * (0.8 + 0.4 * r.random()),
            pattern=pattern,
            pattern_scale=pattern_scale,
            contrast=contrast,
            seed=int(r.integers(2**31)),
        )


def _room(p: _Palette, hx, hy, hz, cz=0.0, wall_pattern="noise"):
    """Floor, ceiling and four walls of a room [−hx,hx]×[−2hy,0]×[cz−hz,cz+hz]."""
    ex, ey, ez = (1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)
    return [
        Rect((0, 0, cz), ex, ez, hx, hz, p.tex(0.3, "checker", 1.0)),
        Rect((0, -2 * hy, cz), ex, ez, hx, hz, p.tex(0.5)),
        Rect((0, -hy, cz + hz), ex, ey, hx, hy, p.tex(0.35, wall_pattern, 0.8)),
        Rect((0, -hy, cz - hz), ex, ey, hx, hy, p.tex(0.35, wall_pattern, 0.8)),
        Rect((hx, -hy, cz), ez, ey, hz, hy, p.tex(0.35, "bricks", 0.9)),
        Rect((-hx, -hy, cz), ez, ey, hz, hy, p.tex(0.35)),
    ]


def object_centric(seed: int) -> Scene:
    """An object on a table in a room: the object-centric scene family."""
    rng = np.random.default_rng(seed)
    p = _Palette(rng)
    prims = _room(p, 5, 2.0, 5)
    ph = 0.8 + 0.3 * rng.random()
    prims += [
        Cylinder((0, 0, 0), 0.4, -ph, 0.0, p.tex(0.12)),
        Disc((0, -ph, 0), (0, 1.0, 0), 0.4, p.tex(0.1)),
    ]
    r = 0.3 + 0.1 * rng.random()
    prims.append(Sphere((0, -ph - r, 0), r, p.tex(0.08, "stripes", 0.15)))
    prims += box((0.25, -ph - 0.12, 0.15), (0.1, 0.12, 0.1), rng.random(), p.tex(0.06))
    for _ in range(3):  # background clutter for feature matching
        x, z = rng.uniform(-3.5, 3.5, 2)
        if abs(x) < 1.5 and abs(z) < 1.5:
            z = 3.0
        h = rng.uniform(0.3, 1.2)
        prims += box(
            (x, -h, z),
            (rng.uniform(0.2, 0.5), h, rng.uniform(0.2, 0.5)),
            rng.random() * 3,
            p.tex(0.15),
        )
    target = (0.0, -ph - 0.2, 0.0)
    return Scene(
        "object_centric",
        seed,
        tuple(prims),
        eye=(0.0, -ph - 0.9, -3.0),
        target=target,
        orbit_center=target,
    )


def indoor_room(seed: int) -> Scene:
    """A furnished room: the indoor scene family."""
    rng = np.random.default_rng(seed)
    p = _Palette(rng)
    prims = _room(p, 4, 1.5, 4)
    # table
    prims += box((1.5, -0.4, 2.0), (0.8, 0.4, 0.5), 0.3 * rng.standard_normal(), p.tex(0.15))
    prims += box((-2.6, -1.0, 1.0), (0.5, 1.0, 0.9), 0.0, p.tex(0.2, "stripes", 0.4))  # cabinet
    prims += box((0.5, -0.25, -0.5), (0.3, 0.25, 0.3), rng.random(), p.tex(0.1))
    prims.append(Sphere((1.5, -1.05, 2.0), 0.25, p.tex(0.07)))
    prims.append(Cylinder((-1.0, 0, 2.8), 0.3, -1.6, 0.0, p.tex(0.1, "checker", 0.2)))
    return Scene(
        "indoor_room",
        seed,
        tuple(prims),
        eye=(0.0, -1.4, -2.8),
        target=(0.0, -1.0, 2.0),
        orbit_center=(0.0, -1.0, 0.6),
    )


def outdoor_street(seed: int) -> Scene:
    """A street of buildings: the outdoor scene family."""
    rng = np.random.default_rng(seed)
    p = _Palette(rng)
    prims = [Rect((0, 0, 20), (1.0, 0, 0), (0, 0, 1.0), 30, 40, p.tex(0.6, "bricks", 1.5))]
    sky = Texture(
        ((0.45, 0.6, 0.85), (0.65, 0.75, 0.9), (0.95, 0.95, 0.97)),
        scale=12.0,
        seed=int(rng.integers(2**31)),
    )
    prims.append(Sphere((0, 0, 0), 120.0, sky))
    for side in (-1, 1):
        z = 2.0
        while z < 45:
            depth = rng.uniform(2.5, 5.0)
            h = rng.uniform(3, 10)
            x = side * (5.0 + rng.uniform(0, 1.5) + 2.5)
            prims += box(
                (x, -h, z + depth / 2), (2.5, h, depth / 2), 0.0, p.tex(0.5, "bricks", 1.2)
            )
            z += depth + rng.uniform(0.5, 2.0)
    for _ in range(4):
        z = rng.uniform(6, 25)
        prims.append(Cylinder((rng.choice([-1, 1]) * 3.5, 0, z), 0.15, -3.0, 0.0, p.tex(0.1)))
    return Scene(
        "outdoor_street",
        seed,
        tuple(prims),
        eye=(0.0, -1.7, -3.0),
        target=(0.0, -2.0, 12.0),
        orbit_center=(0.0, -1.7, 4.0),
    )


def repeated_structure(seed: int) -> Scene:
    """Rows of identical objects: the repeated-structure family (a matching stress)."""
    rng = np.random.default_rng(seed)
    p = _Palette(rng)
    prims = _room(p, 3.5, 1.75, 18, cz=14)
    col_tex = p.tex(0.12, "stripes", 0.3)
    for z in np.arange(0.0, 30.0, 2.5):
        for x in (-1.8, 1.8):
            prims.append(Cylinder((x, 0, z), 0.25, -3.5, 0.0, col_tex))
    prims += box((0.0, -0.5, 10.0), (0.5, 0.5, 0.5), rng.random(), p.tex(0.1))
    return Scene(
        "repeated_structure",
        seed,
        tuple(prims),
        eye=(0.0, -1.6, -2.0),
        target=(0.0, -1.6, 12.0),
        orbit_center=(0.0, -1.6, 3.0),
    )


def appearance_stress(seed: int) -> Scene:
    """Glossy, low-texture and high-contrast surfaces: the appearance-stress family."""
    rng = np.random.default_rng(seed)
    p = _Palette(rng)
    prims = _room(p, 5, 2.0, 5, wall_pattern="stripes")
    prims[0] = Rect(
        (0, 0, 0), (1.0, 0, 0), (0, 0, 1.0), 5, 5, p.tex(0.05, "checker", 0.25, contrast=1.6)
    )
    # A "reflective-looking" sphere: a high-contrast, environment-like static texture.
    prims.append(
        Sphere((0, -1.0, 0), 0.75, p.tex(0.05, "stripes", 0.12, contrast=2.0, dark=0.0, bright=1.0))
    )
    prims.append(
        Cylinder((1.6, 0, 1.2), 0.3, -1.8, 0.0, p.tex(0.04, "checker", 0.08, contrast=1.8))
    )
    prims += box(
        (-1.6, -0.5, 0.8), (0.5, 0.5, 0.5), rng.random(), p.tex(0.04, "stripes", 0.07, contrast=1.8)
    )
    target = (0.0, -1.0, 0.0)
    return Scene(
        "appearance_stress",
        seed,
        tuple(prims),
        eye=(0.0, -1.6, -3.5),
        target=target,
        orbit_center=target,
    )


BUILDERS = {
    "object_centric": object_centric,
    "indoor_room": indoor_room,
    "outdoor_street": outdoor_street,
    "repeated_structure": repeated_structure,
    "appearance_stress": appearance_stress,
}


def build_scene(kind: str, seed: int) -> Scene:
    """The scene of ``kind`` for ``seed``."""
    if kind not in BUILDERS:
        raise SpecError("scene", f"unknown scene kind {kind!r}; known: {', '.join(SCENE_KINDS)}")
    return BUILDERS[kind](int(seed))
