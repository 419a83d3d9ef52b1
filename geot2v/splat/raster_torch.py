"""Pure-PyTorch differentiable Gaussian rasterizer: the reference and the CPU path.

Per Gaussian: EWA projection of the 3D covariance (Zwicker et al. 2001) with the 3DGS 0.3 px
low-pass dilation, a 3-sigma screen footprint, and *fragments* only for the pixels inside that
footprint (no dense Gaussian x pixel product). Fragments are sorted by (pixel, depth) and
composited front to back with a segmented exclusive cumulative product of (1 - alpha); the
per-fragment alpha is capped at 0.99, fragments under 1/255 are dropped and compositing stops
once transmittance falls below 1e-4, as in 3DGS. Returns colour, alpha and expected depth on a
black background, plus the screen-space means (for densification statistics).

Pixel convention: pixel (row i, col j) is sampled at image point (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
NEAR = 0.01
EPS2D = 0.3


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N,4) quaternions (w, x, y, z), normalised here, -> (N,3,3)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def project_gaussians(means, quats, scales, viewmat, K, width, height):
    """Screen-space means (N,2), conics (N,3: a, b, c of the inverse 2D covariance), radii (N,),
    camera depths (N,) and a visibility mask."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    xc = means @ R.T + t
    z = xc[:, 2]
    visible = z > NEAR
    zs = torch.where(visible, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # clamp the Jacobian's evaluation point to 1.3x the field of view (3DGS)
    lx, ly = 1.3 * (0.5 * width) / fx, 1.3 * (0.5 * height) / fy
    tx = (xc[:, 0] / zs).clamp(-lx, lx) * zs
    ty = (xc[:, 1] / zs).clamp(-ly, ly) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2], -1).reshape(-1, 2, 3)
    Rg = quat_to_rotmat(quats)
    M = Rg * scales[:, None, :]
    cov3 = M @ M.transpose(1, 2)
    JW = J @ R
    cov2 = JW @ cov3 @ JW.transpose(1, 2)
    a = cov2[:, 0, 0] + EPS2D
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + EPS2D
    det = (a * c - b * b).clamp_min(1e-12)
    conic = torch.stack([c / det, -b / det, a / det], -1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
    radius = torch.ceil(3.0 * torch.sqrt(lam)).detach()
    u = fx * xc[:, 0] / zs + cx
    v = fy * xc[:, 1] / zs + cy
    uv = torch.stack([u, v], -1)
    on_screen = (u + radius > 0) & (u - radius < width) & (v + radius > 0) & (v - radius < height)
    visible = visible & on_screen & (det > 1e-12)
    return uv, conic, torch.where(visible, radius, torch.zeros_like(radius)), z, visible


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
              max_fragments: int = 60_000_000):
    """Render one view. ``opacities`` (N,) in [0,1], ``colors`` (N,3). Returns dict with
    ``rgb`` (H,W,3), ``alpha`` (H,W), ``depth`` (H,W), ``means2d`` (N,2), ``radii`` (N,)."""
    dev = means.device
    uv, conic, radii, z, vis = project_gaussians(means, quats, scales, viewmat, K, width, height)
    idx = torch.nonzero(vis, as_tuple=True)[0]
    H, W = height, width
    rgb = torch.zeros(H * W, 3, device=dev, dtype=means.dtype)
    acc = torch.zeros(H * W, device=dev, dtype=means.dtype)
    dep = torch.zeros(H * W, device=dev, dtype=means.dtype)
    out = {"means2d": uv, "radii": radii, "visible": vis}
    if idx.numel() == 0:
        return out | {"rgb": rgb.reshape(H, W, 3), "alpha": acc.reshape(H, W), "depth": dep.reshape(H, W)}
    u, v, r = uv[idx, 0].detach(), uv[idx, 1].detach(), radii[idx]
    x0 = torch.floor(u - r).clamp(0, W).long()
    x1 = torch.ceil(u + r).clamp(0, W).long()
    y0 = torch.floor(v - r).clamp(0, H).long()
    y1 = torch.ceil(v + r).clamp(0, H).long()
    bw, bh = (x1 - x0), (y1 - y0)
    n = bw * bh
    keep = n > 0
    idx, x0, y0, bw, n = idx[keep], x0[keep], y0[keep], bw[keep], n[keep]
    total = int(n.sum())
    if total > max_fragments:
        raise RuntimeError(f"rasterize: {total} fragments exceed max_fragments={max_fragments}")
    g = torch.repeat_interleave(torch.arange(len(idx), device=dev), n)
    start = torch.cumsum(n, 0) - n
    local = torch.arange(total, device=dev) - start[g]
    px = x0[g] + local % bw[g]
    py = y0[g] + local // bw[g]
    gi = idx[g]
    dx = px.to(means.dtype) + 0.5 - uv[gi, 0]
    dy = py.to(means.dtype) + 0.5 - uv[gi, 1]
    cg = conic[gi]
    power = -0.5 * (cg[:, 0] * dx * dx + cg[:, 2] * dy * dy) - cg[:, 1] * dx * dy
    alpha = (opacities[gi] * torch.exp(power)).clamp(max=ALPHA_MAX)
    ok = (power <= 0) & (alpha >= ALPHA_MIN)
    gi, px, py, alpha = gi[ok], px[ok], py[ok], alpha[ok]
    pid = py * W + px
    # sort by depth, then (stably) by pixel: front-to-back order inside every pixel
    o1 = torch.argsort(z[gi].detach(), stable=True)
    o2 = torch.argsort(pid[o1], stable=True)
    order = o1[o2]
    gi, pid, alpha = gi[order], pid[order], alpha[order]
    # float64: a global running sum over millions of fragments must survive the subtraction
    # of each pixel's base value without losing the few digits that matter
    logq = torch.log1p(-alpha).double()
    cs = torch.cumsum(logq, 0)
    first = torch.ones_like(pid, dtype=torch.bool)
    first[1:] = pid[1:] != pid[:-1]
    seg_id = torch.cumsum(first.long(), 0) - 1
    base = (cs - logq)[first]  # cumulative sum just before each segment
    Tk = torch.exp(cs - logq - base[seg_id]).to(alpha.dtype)
    w = alpha * Tk * (Tk.detach() >= T_MIN)
    rgb = rgb.index_add(0, pid, w[:, None] * colors[gi])
    acc = acc.index_add(0, pid, w)
    dep = dep.index_add(0, pid, w * z[gi])
    return out | {"rgb": rgb.reshape(H, W, 3), "alpha": acc.reshape(H, W), "depth": dep.reshape(H, W)}
