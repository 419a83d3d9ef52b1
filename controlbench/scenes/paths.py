"""Parameterised, seeded camera paths: orbit, dolly (forward), lateral, pan, roll, tilt; slow and
fast.

Every path is built from a scene's rig (start eye, target, orbit centre) and returns
world-to-camera matrices (T, 3, 4) in the OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geot2v.errors import SpecError
from geot2v.geometry import camera_centers, look_at, rot_axis_angle

PATH_FAMILIES = ("orbit", "dolly", "lateral", "pan", "roll", "tilt")
SPEEDS = ("slow", "fast")

# Total motion over the clip per family and speed (orbit/pan/roll/tilt in degrees, dolly/lateral as
# a fraction of the eye-target distance).
AMOUNT = {
    "orbit": {"slow": 40.0, "fast": 100.0},
    "dolly": {"slow": 0.2, "fast": 0.45},
    "lateral": {"slow": 0.2, "fast": 0.5},
    "pan": {"slow": 20.0, "fast": 50.0},
    "roll": {"slow": 20.0, "fast": 60.0},
    "tilt": {"slow": 12.0, "fast": 30.0},
}


@dataclass(frozen=True)
class PathSpec:
    """A camera path: its family (orbit, dolly, pan, ...), speed, length and seed."""

    family: str
    speed: str = "slow"
    n_frames: int = 49
    seed: int = 0
    jitter: float = 0.0  # std of a seeded per-frame eye perturbation, as a fraction of distance

    def __post_init__(self):
        if self.family not in PATH_FAMILIES:
            raise SpecError(
                "path.family", f"unknown {self.family!r}; known: {', '.join(PATH_FAMILIES)}"
            )
        if self.speed not in SPEEDS:
            raise SpecError("path.speed", f"must be one of {SPEEDS}, got {self.speed!r}")
        if self.n_frames < 2:
            raise SpecError("path.n_frames", f"must be >= 2, got {self.n_frames}")
        if not 0 <= self.jitter <= 0.1:
            raise SpecError("path.jitter", f"must be in [0, 0.1], got {self.jitter}")


def camera_path(spec: PathSpec, eye, target, orbit_center) -> np.ndarray:
    """World-to-camera poses (T,3,4) of ``spec``'s path through ``scene``."""
    rng = np.random.default_rng(spec.seed)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    amount = AMOUNT[spec.family][spec.speed] * (0.9 + 0.2 * rng.random())
    s = np.linspace(0.0, 1.0, spec.n_frames)
    eye, target, oc = (np.asarray(x, np.float64) for x in (eye, target, orbit_center))
    dist = np.linalg.norm(target - eye)
    fwd = (target - eye) / dist
    right = np.cross(fwd, np.array([0.0, -1.0, 0.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)  # world-up-ish, orthogonal to fwd
    poses = []
    for si in s:
        if spec.family == "orbit":
            ang = np.radians(sign * amount * (si - 0.5))
            R = rot_axis_angle((0, 1.0, 0), ang)
            e = oc + R @ (eye - oc)
            tgt = oc if np.allclose(oc, target) else oc + R @ (target - oc)
            T = look_at(e, tgt)
        elif spec.family == "dolly":
            e = eye + fwd * dist * amount * si
            T = look_at(e, target + fwd * dist * amount * si)
        elif spec.family == "lateral":
            e = eye + right * sign * dist * amount * (si - 0.5)
            T = look_at(e, e + fwd * dist)
        # yaw about the camera's own vertical axis, the eye standing still
        elif spec.family == "pan":
            Rp = rot_axis_angle((0, 1.0, 0), np.radians(sign * amount * (si - 0.5)))
            T = look_at(eye, target)
            T = np.concatenate([Rp @ T[:, :3], (Rp @ T[:, 3])[:, None]], 1)
        elif spec.family == "roll":
            e = eye + fwd * dist * 0.12 * si
            T = look_at(e, e + fwd * dist)
            Rr = rot_axis_angle((0, 0, 1.0), np.radians(sign * amount * si))
            T = np.concatenate([Rr @ T[:, :3], (Rr @ T[:, 3])[:, None]], 1)
        else:  # tilt: pitch about the camera x axis while the eye rises a little
            e = eye + up * dist * 0.12 * si
            T = look_at(e, e + fwd * dist)
            Rt = rot_axis_angle((1.0, 0, 0), np.radians(sign * amount * (si - 0.5)))
            T = np.concatenate([Rt @ T[:, :3], (Rt @ T[:, 3])[:, None]], 1)
        poses.append(T)
    poses = np.stack(poses)
    if spec.jitter > 0:
        c = camera_centers(poses) + rng.normal(0, spec.jitter * dist, (spec.n_frames, 3))
        R = poses[:, :, :3]
        poses = np.concatenate([R, -np.einsum("nij,nj->ni", R, c)[..., None]], 2)
    return poses
