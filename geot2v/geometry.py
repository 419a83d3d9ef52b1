"""Pure camera geometry shared by every layer (OpenCV world-to-camera convention).

``T`` is a (..., 3, 4) or (..., 4, 4) world-to-camera matrix: ``x_cam = R x_world + t``.
"""

from __future__ import annotations

import numpy as np


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World-to-camera (3,4) for a camera at ``center`` looking at ``target``.

    World "up" defaults to -y so that image y (down) agrees with world +y (down).

    >>> T = look_at((0, 0, -5), (0, 0, 0))
    >>> np.allclose(T[:, :3] @ np.array([0, 0, 0.0]) + T[:, 3], [0, 0, 5])
    True
    """
    c = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0, 0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ c)[:, None]], 1)


def camera_centers(T: np.ndarray) -> np.ndarray:
    """Camera centres ``-R^T t`` of (N,3,4) world-to-camera matrices -> (N,3)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def rot_axis_angle(axis, angle: float) -> np.ndarray:
    """The rotation matrix of ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees (broadcasts over leading dims)."""
    Rr = np.einsum("...ij,...kj->...ik", Ra, Rb)
    c = (np.trace(Rr, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def intrinsics(f: float, w: int, h: int) -> np.ndarray:
    """Pinhole K with principal point at the image centre (pixel-centre convention +0.5)."""
    return np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])


def focal_from_fov(fov_deg: float, width: int) -> float:
    """The focal length in pixels of a horizontal field of view of ``fov_deg`` over ``width``
    pixels."""
    return 0.5 * width / np.tan(np.radians(fov_deg) / 2)


def hfov_deg(K: np.ndarray, width: int) -> np.ndarray:
    """Horizontal field of view in degrees of (...,3,3) intrinsics for an image ``width`` wide."""
    return np.degrees(2 * np.arctan(0.5 * width / K[..., 0, 0]))


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||dst - (s R src + t)||^2 (Umeyama 1991). src, dst: (N,3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def to_reference_frame(
    T_w2c: np.ndarray, points: np.ndarray, ref: int = 0
) -> tuple[np.ndarray, np.ndarray, float]:
    """Re-express a reconstruction in the frame of camera ``ref`` with the median distance of its
    points to that camera scaled to 1 (VGGT's output convention: first camera as world, unit scene
    scale; the median rather than the mean, so a few far outliers of a sparse SfM model do not set
    the scale). A similarity, so every projection is unchanged. Returns (T_w2c', points', s), with
    x' = s T_ref x. Without points the scale is 1.

    >>> T = np.stack([np.eye(4), np.eye(4)]); T[1, :3, 3] = [-2., 0, 0]
    >>> T2, P2, s = to_reference_frame(T, np.array([[0., 0, 10], [0, 1, 10], [0, 0, 30]]))
    >>> round(s, 4), (np.round(camera_centers(T2)[1], 4) + 0.0).tolist()
    (0.0995, [0.199, 0.0, 0.0])
    """
    T4 = np.zeros(T_w2c.shape[:-2] + (4, 4))
    T4[..., :3, :] = T_w2c[..., :3, :]
    T4[..., 3, 3] = 1.0
    R, t = T4[ref, :3, :3], T4[ref, :3, 3]
    T4 = T4 @ np.linalg.inv(T4[ref])  # unposed (NaN) rows stay NaN
    P = points.reshape(-1, 3) @ R.T + t
    med = float(np.median(np.linalg.norm(P, axis=1))) if len(P) else 0.0
    s = 1.0 / med if med > 0 else 1.0
    T4[..., :3, 3] *= s
    return T4[..., : T_w2c.shape[-2], :].astype(T_w2c.dtype), (P * s).astype(points.dtype), s


def project(K: np.ndarray, T: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points X (N,3) -> pixel coords (N,2) and camera depth z (N,)."""
    Xc = X @ T[:3, :3].T + T[:3, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def pixel_rays(
    K: np.ndarray, T: np.ndarray, h: int, w: int, ss: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and unit directions through pixel (sub)samples, row-major.

    With ``ss`` > 1 each pixel gets ss x ss regularly spaced samples (the supersampling grid).
    Returns (o, d) of shape (h*ss*w*ss, 3).
    """
    R, t = T[:3, :3], T[:3, 3]
    c = -R.T @ t
    offs = (np.arange(ss) + 0.5) / ss
    xs = (np.arange(w)[:, None] + offs[None, :]).reshape(-1)
    ys = (np.arange(h)[:, None] + offs[None, :]).reshape(-1)
    X, Y = np.meshgrid(xs, ys)
    dc = np.stack([(X - K[0, 2]) / K[0, 0], (Y - K[1, 2]) / K[1, 1], np.ones_like(X)], -1).reshape(
        -1, 3
    )
    d = dc @ R  # R^T dc for each row
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(c, d.shape).copy(), d


def rigid_flow_residual(
    flow: np.ndarray, depth: np.ndarray, K: np.ndarray, valid: np.ndarray | None = None
) -> float:
    """How much of a flow field no rigid camera motion explains: the RMS residual (px) of the best
    instantaneous rigid motion (angular velocity w, translation v) fitted by linear least squares to
    ``flow`` (H, W, 2) at pixels of known ``depth`` (H, W), intrinsics ``K`` (Longuet-Higgins and
    Prazdny's motion field: with normalised coordinates (x, y) and depth Z, the flow is u = (x y w_x
    - (1 + x^2) w_y + y w_z) + (-v_x + x v_z) / Z, v = ((1 + y^2) w_x - x y w_y - x w_z)
    + (-v_y + y v_z) / Z, scaled by the focal lengths). Small for two views of one static scene (the
    linearisation's error, second order in the rotation), large for a flow that varies across the
    image as no camera makes it.

    >>> K = np.array([[50.0, 0, 32], [0, 50, 32], [0, 0, 1]])
    >>> jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    >>> Z = 2 + jj / 64  # a slanted plane, seen by a camera moving sideways: flow -f v_x / Z
    >>> f = np.stack([-50 * 0.01 / Z, np.zeros_like(Z)], -1)
    >>> round(rigid_flow_residual(f, Z, K), 6)
    0.0
    >>> # rows sliding both ways
    >>> bands = np.stack([np.cos(np.pi * 2 * ii / 64), np.zeros_like(Z)], -1)
    >>> rigid_flow_residual(bands, Z, K) > 0.5
    True
    """
    h, w = depth.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y = (jj - cx) / fx, (ii - cy) / fy
    ok = np.isfinite(depth) & (depth > 0) & np.isfinite(flow).all(-1)
    if valid is not None:
        ok &= valid
    x, y, iz = x[ok], y[ok], 1.0 / depth[ok]
    zero = np.zeros_like(x)
    # rows: [w_x, w_y, w_z, v_x, v_y, v_z]
    Au = fx * np.stack([x * y, -(1 + x**2), y, -iz, zero, x * iz], 1)
    Av = fy * np.stack([1 + y**2, -x * y, -x, zero, -iz, y * iz], 1)
    A = np.concatenate([Au, Av])
    b = np.concatenate([flow[..., 0][ok], flow[..., 1][ok]])
    if len(b) < 12:
        return float("nan")
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = A @ sol - b
    return float(np.sqrt(np.mean(r[: len(x)] ** 2 + r[len(x) :] ** 2)))
