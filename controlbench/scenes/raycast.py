"""Analytic ray casting of textured primitives (rectangles, spheres, vertical cylinders, discs).

This renderer is deliberately independent of the Gaussian machinery under test: it intersects
rays with closed-form surfaces, so depth and rigid flow are exact.

Conventions (shared by the whole project):
  * world-to-camera pose ``T = [R | t]`` (OpenCV): ``x_cam = R @ x_world + t``; the camera looks
    along +z, x to the right, y down;
  * intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, with the centre of pixel
    (row i, column j) at image coordinates ``(j + 0.5, i + 0.5)`` (COLMAP convention), so a
    centred principal point is ``(W/2, H/2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Texture:
    """Procedural texture: multi-octave value noise blended between colours, plus a pattern.

    ``pattern``: ``noise`` | ``checker`` | ``stripes`` | ``bricks``. ``scale``: world units per
    base noise cell. The lattice is drawn from ``seed`` so the texture is deterministic.
    """

    colors: tuple  # 3 RGB colours in [0, 1]
    scale: float = 0.5
    pattern: str = "noise"
    pattern_scale: float = 1.0
    contrast: float = 1.0
    seed: int = 0

    def lattice(self) -> np.ndarray:
        """The random lattice of the value noise (fixed by the texture's seed)."""
        return np.random.default_rng(self.seed).random((4, 64, 64))


def _value_noise(lat: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    n = lat.shape[0]
    x0f, y0f = np.floor(u), np.floor(v)
    fx, fy = u - x0f, v - y0f
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    x0 = x0f.astype(np.int64) % n
    y0 = y0f.astype(np.int64) % n
    x1, y1 = (x0 + 1) % n, (y0 + 1) % n
    a, b = lat[y0, x0], lat[y0, x1]
    c, d = lat[y1, x0], lat[y1, x1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def shade_texture(tex: Texture, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """RGB in [0,1] of texture ``tex`` at surface coordinates (u, v) (world units)."""
    lat = tex.lattice()
    s = 1.0 / tex.scale
    n = (
        0.5 * _value_noise(lat[0], u * s, v * s)
        + 0.3 * _value_noise(lat[1], u * s * 2.7 + 11.3, v * s * 2.7 + 5.1)
        + 0.2 * _value_noise(lat[2], u * s * 6.1 + 3.7, v * s * 6.1 + 17.9)
    )
    n = np.clip(0.5 + (n - 0.5) * 1.8 * tex.contrast, 0, 1)
    c = np.asarray(tex.colors, np.float64)
    col = np.where(
        n[..., None] < 0.5,
        c[0] + (c[1] - c[0]) * (2 * n[..., None]),
        c[1] + (c[2] - c[1]) * (2 * n[..., None] - 1),
    )
    ps = tex.pattern_scale
    if tex.pattern == "checker":
        m = ((np.floor(u / ps) + np.floor(v / ps)) % 2)[..., None]
        col = col * (0.55 + 0.45 * m)
    elif tex.pattern == "stripes":
        m = (0.5 + 0.5 * np.sin(2 * np.pi * (u + 0.3 * v) / ps))[..., None]
        col = col * (0.5 + 0.5 * m)
    elif tex.pattern == "bricks":
        row = np.floor(v / (0.5 * ps))
        uu = u + 0.5 * ps * (row % 2)
        mortar = (np.abs(((uu / ps) % 1) - 0.5) > 0.46) | (
            np.abs(((v / (0.5 * ps)) % 1) - 0.5) > 0.43
        )
        col = np.where(mortar[..., None], 0.85 * np.array([0.8, 0.8, 0.78]), col)
    elif tex.pattern != "noise":
        raise ValueError(f"unknown texture pattern {tex.pattern!r}")
    return np.clip(col, 0, 1)


# --------------------------------------------------------------------------------------------
# Primitives. Each ``intersect(o, d)`` takes ray origins/directions (N,3) and returns
# (t (N,), u (N,), v (N,), normal (N,3)); t = inf where the ray misses.
# --------------------------------------------------------------------------------------------

_EPS = 1e-6


@dataclass(frozen=True)
class Rect:
    """A textured rectangle (floors, walls, table tops)."""

    center: tuple
    axis_u: tuple  # unit vector
    axis_v: tuple  # unit vector, orthogonal to axis_u
    half_u: float
    half_v: float
    texture: Texture

    def bound(self):
        """Its bounding sphere (centre, radius)."""
        return np.asarray(self.center, np.float64), float(np.hypot(self.half_u, self.half_v))

    def intersect(self, o, d):
        """Ray hit distances (inf: no hit) and texture coordinates."""
        c, a, b = (np.asarray(x, np.float64) for x in (self.center, self.axis_u, self.axis_v))
        n = np.cross(a, b)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c - o) @ n) / denom
        p = o + t[:, None] * d
        pu, pv = (p - c) @ a, (p - c) @ b
        hit = (
            (np.abs(denom) > _EPS)
            & (t > _EPS)
            & (np.abs(pu) <= self.half_u)
            & (np.abs(pv) <= self.half_v)
        )
        t = np.where(hit, t, np.inf)
        return t, pu, pv, np.broadcast_to(n, d.shape)


@dataclass(frozen=True)
class Disc:
    """A textured disc."""

    center: tuple
    normal: tuple
    radius: float
    texture: Texture

    def bound(self):
        """Its bounding sphere (centre, radius)."""
        return np.asarray(self.center, np.float64), float(self.radius)

    def intersect(self, o, d):
        """Ray hit distances (inf: no hit) and texture coordinates."""
        c, n = np.asarray(self.center, np.float64), np.asarray(self.normal, np.float64)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c - o) @ n) / denom
        p = o + t[:, None] * d
        q = p - c
        hit = (np.abs(denom) > _EPS) & (t > _EPS) & (np.einsum("ij,ij->i", q, q) <= self.radius**2)
        return np.where(hit, t, np.inf), q[:, 0], q[:, 2], np.broadcast_to(n, d.shape)


@dataclass(frozen=True)
class Sphere:
    """A textured sphere."""

    center: tuple
    radius: float
    texture: Texture

    def bound(self):
        """Its bounding sphere (centre, radius)."""
        return np.asarray(self.center, np.float64), float(self.radius)

    def intersect(self, o, d):
        """Ray hit distances (inf: no hit) and texture coordinates."""
        c = np.asarray(self.center, np.float64)
        oc = o - c
        b = np.einsum("ij,ij->i", oc, d)
        cc = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        dd = np.einsum("ij,ij->i", d, d)
        disc = b * b - dd * cc
        sq = np.sqrt(np.maximum(disc, 0))
        t0, t1 = (-b - sq) / dd, (-b + sq) / dd
        t = np.where(t0 > _EPS, t0, t1)
        t = np.where((disc >= 0) & (t > _EPS), t, np.inf)
        p = o + np.where(np.isfinite(t), t, 0)[:, None] * d - c
        nrm = p / self.radius
        lon = np.arctan2(nrm[:, 0], nrm[:, 2])
        lat = np.arcsin(np.clip(nrm[:, 1], -1, 1))
        return t, lon * self.radius, lat * self.radius, nrm


@dataclass(frozen=True)
class Cylinder:
    """Vertical (world-y axis) cylinder side surface between y0 and y1 (caps: add Discs)."""

    center: tuple  # (x, z) of the axis given as (x, _, z); y ignored
    radius: float
    y0: float
    y1: float
    texture: Texture

    def bound(self):
        """Its bounding sphere (centre, radius)."""
        c = np.array([self.center[0], 0.5 * (self.y0 + self.y1), self.center[2]], np.float64)
        return c, float(np.hypot(self.radius, 0.5 * (self.y1 - self.y0)))

    def intersect(self, o, d):
        """Ray hit distances (inf: no hit) and texture coordinates."""
        cx, cz = self.center[0], self.center[2]
        ox, oz = o[:, 0] - cx, o[:, 2] - cz
        dx, dz = d[:, 0], d[:, 2]
        a = dx * dx + dz * dz
        b = ox * dx + oz * dz
        c = ox * ox + oz * oz - self.radius**2
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-b - sq) / a, (-b + sq) / a
        ok = (disc >= 0) & (a > _EPS)
        best = np.full(len(o), np.inf)
        for tt in (t1, t0):  # t0 last so the nearer valid hit wins
            y = o[:, 1] + tt * d[:, 1]
            good = ok & (tt > _EPS) & (y >= self.y0) & (y <= self.y1)
            best = np.where(good & (tt < best), tt, best)
        tf = np.where(np.isfinite(best), best, 0)
        px, py, pz = ox + tf * dx, o[:, 1] + tf * d[:, 1], oz + tf * dz
        ang = np.arctan2(px, pz)
        nrm = np.stack([px / self.radius, np.zeros_like(px), pz / self.radius], 1)
        return best, ang * self.radius, py, nrm


@dataclass(frozen=True)
class Box:
    """A box rotated by ``yaw`` about world y, intersected with the slab method."""

    center: tuple
    half: tuple
    yaw: float
    texture: Texture

    def bound(self):
        """Its bounding sphere (centre, radius)."""
        return np.asarray(self.center, np.float64), float(np.linalg.norm(self.half))

    def intersect(self, o, d):
        """Ray hit distances (inf: no hit) and texture coordinates."""
        cy, sy = np.cos(self.yaw), np.sin(self.yaw)
        Rl = np.array([[cy, 0, -sy], [0, 1.0, 0], [sy, 0, cy]])  # rows: local axes in world
        ol = (o - np.asarray(self.center, np.float64)) @ Rl.T
        dl = d @ Rl.T
        h = np.asarray(self.half, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1, t2 = (-h - ol) * inv, (h - ol) * inv
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        tmin = np.nan_to_num(tmin, nan=-np.inf)
        tmax = np.nan_to_num(tmax, nan=np.inf)
        t_near, axis_near = tmin.max(1), tmin.argmax(1)
        t_far, axis_far = tmax.min(1), tmax.argmin(1)
        inside = t_near <= _EPS
        t = np.where(inside, t_far, t_near)
        axis = np.where(inside, axis_far, axis_near)
        hit = (t_near <= t_far) & (t > _EPS)
        t = np.where(hit, t, np.inf)
        p = ol + np.where(hit, t, 0)[:, None] * dl
        # surface coordinates: the two coordinates of the face plane
        ua = np.where(axis == 0, 2, 0)
        va = np.where(axis == 1, 2, 1)
        rows = np.arange(len(o))
        u, v = p[rows, ua], p[rows, va]
        nl = np.zeros_like(p)
        nl[rows, axis] = 1.0
        return t, u, v, nl @ Rl


def box(center, half, yaw: float, texture: Texture) -> list:
    """An oriented box (rotated by ``yaw`` about world y) as one slab-tested primitive."""
    return [Box(tuple(center), tuple(half), float(yaw), texture)]


def cast(prims: list, o: np.ndarray, d: np.ndarray, light=(0.35, -0.8, -0.45)):
    """Nearest hit over all primitives. Returns (t, rgb (N,3) in [0,1], prim_index)."""
    n = len(o)
    t_best = np.full(n, np.inf)
    idx = np.full(n, -1, np.int64)
    u_best = np.zeros(n)
    v_best = np.zeros(n)
    n_best = np.zeros((n, 3))
    for k, p in enumerate(prims):
        # Bounding-sphere culling: only rays that pass within the bound, nearer than their
        # current hit, are intersected exactly.
        bc, br = p.bound()
        oc = bc - o
        along = np.einsum("ij,ij->i", oc, d)
        perp2 = np.einsum("ij,ij->i", oc, oc) - along**2
        cand = (perp2 <= br * br) & (along + br > 0) & (along - br < t_best)
        sel = np.flatnonzero(cand)
        if sel.size == 0:
            continue
        t, u, v, nrm = p.intersect(o[sel], d[sel])
        closer = t < t_best[sel]
        if not closer.any():
            continue
        rows = sel[closer]
        t_best[rows] = t[closer]
        idx[rows] = k
        u_best[rows] = u[closer]
        v_best[rows] = v[closer]
        n_best[rows] = nrm[closer]
    rgb = np.zeros((n, 3))
    lvec = np.asarray(light, np.float64)
    lvec = lvec / np.linalg.norm(lvec)
    # Lambertian shading with a fixed light: view-independent, so the scene stays static.
    shade = 0.6 + 0.4 * np.abs(n_best @ lvec)
    for k in np.unique(idx[idx >= 0]):
        m = idx == k
        rgb[m] = shade_texture(prims[k].texture, u_best[m], v_best[m]) * shade[m, None]
    return t_best, rgb, idx
