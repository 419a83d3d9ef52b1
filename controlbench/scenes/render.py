"""Render a procedural scene along a camera path, with exact ground truth.

Colour is supersampled (``ss`` x ``ss`` rays per pixel, box filter). Depth, rigid flow and its
validity come from the ray through each pixel centre: the world point hit there is projected into
the next camera; it is valid when it lands inside the image, in front of the camera, and agrees
with the next frame's depth at that pixel (so it is not occluded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controlbench.scenes.library import Scene, build_scene
from controlbench.scenes.paths import PathSpec, camera_path
from controlbench.scenes.raycast import cast
from geot2v.geometry import focal_from_fov, intrinsics, pixel_rays, project
from geot2v.groundtruth import GroundTruth

OCCLUSION_RTOL = 0.02


@dataclass(frozen=True)
class RenderSpec:
    """How a clip is rendered: frame size and supersampling."""

    size: int = 256
    ss: int = 2  # supersampling factor per axis


def render_frame(scene: Scene, K: np.ndarray, T: np.ndarray, size: int, ss: int):
    """One frame: (rgb uint8 HxWx3, depth HxW, world points HxWx3) for a size x size image."""
    o, d = pixel_rays(K, T, size, size, ss)
    _, rgb, _ = cast(scene.prims, o, d)
    rgb = rgb.reshape(size, ss, size, ss, 3).mean((1, 3))
    o1, d1 = pixel_rays(K, T, size, size, 1)
    t1, _, _ = cast(scene.prims, o1, d1)
    X = o1 + np.where(np.isfinite(t1), t1, 0)[:, None] * d1
    z = (X - o1) @ T[2, :3]  # camera z of the hit = t * (d . optical axis)
    z = np.where(np.isfinite(t1), z, np.inf)
    img = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    return img, z.reshape(size, size), X.reshape(size, size, 3)


def rigid_flow(K, T_next, X: np.ndarray, depth_next: np.ndarray, depth: np.ndarray):
    """Flow (H,W,2) from world points X (H,W,3) of one frame into the next, and its validity."""
    h, w = depth.shape
    uv, z = project(K, T_next, X.reshape(-1, 3))
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    flow = uv.reshape(h, w, 2) - np.stack([jj, ii], -1)
    px = np.floor(uv[:, 0]).astype(np.int64)
    py = np.floor(uv[:, 1]).astype(np.int64)
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h) & (z > 1e-6)
    dn = np.full(z.shape, np.nan)
    dn[inside] = depth_next[py[inside], px[inside]]
    visible = inside & (np.abs(dn - z) <= OCCLUSION_RTOL * z)
    valid = visible.reshape(h, w) & np.isfinite(depth)
    return flow.astype(np.float32), valid


def render_clip(scene_kind: str, scene_seed: int, path: PathSpec, spec: RenderSpec = RenderSpec()):
    """Frames (T,H,W,3) uint8 and GroundTruth for a procedural scene along ``path``."""
    scene = build_scene(scene_kind, scene_seed)
    poses = camera_path(path, scene.eye, scene.target, scene.orbit_center)
    K = intrinsics(focal_from_fov(scene.fov_deg, spec.size), spec.size, spec.size)
    frames, depths, points = [], [], []
    for T in poses:
        img, z, X = render_frame(scene, K, T, spec.size, spec.ss)
        frames.append(img)
        depths.append(z)
        points.append(X)
    flows, valids = [], []
    for t in range(len(poses) - 1):
        f, v = rigid_flow(K, poses[t + 1], points[t], depths[t + 1], depths[t])
        flows.append(f)
        valids.append(v)
    gt = GroundTruth(
        K=np.repeat(K[None], len(poses), 0),
        T_w2c=poses,
        depth=np.stack(depths).astype(np.float32),
        flow=np.stack(flows),
        flow_valid=np.stack(valids),
        notes={
            "source": "procedural",
            "scene": scene_kind,
            "path": path.family,
            "speed": path.speed,
        },
    )
    return np.stack(frames), gt
