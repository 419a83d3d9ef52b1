"""Pure-PyTorch differentiable Gaussian rasterizer: the reference and the CPU path.

Per Gaussian: EWA projection of the 3D covariance (Zwicker et al. 2001) with the 3DGS 0.3 px
low-pass dilation, a 3-sigma screen footprint (``radii``), and *fragments* only for the pixels of
that footprint where the Gaussian's alpha can reach 1/255 (no dense Gaussian x pixel product; the
box of that ellipse cuts faint and elongated footprints). Fragments are sorted by (pixel, depth) and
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


def _fragment_alpha(f: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Gaussian exponent and alpha (capped at ``ALPHA_MAX``) of fragments at pixels (px, py), from
    their rows of the fragment table (u, v, conic a, b, c, opacity, ...)."""
    u, v, ca, cb, cc, o = f[:, :6].unbind(1)  # one backward for the six columns (a select each zero-fills)
    dx = px.to(f.dtype) + 0.5 - u
    dy = py.to(f.dtype) + 0.5 - v
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    return power, (o * torch.exp(power)).clamp(max=ALPHA_MAX)


def _transmittance(alpha: torch.Tensor, pid: torch.Tensor) -> torch.Tensor:
    """Each fragment's transmittance in front of it, prod (1 - alpha) over the fragments before it in its
    pixel; fragments sorted by pixel ``pid``, front to back inside each."""
    # float64: a global running sum over millions of fragments must survive the subtraction
    # of each pixel's base value without losing the few digits that matter
    logq = torch.log1p(-alpha).double()
    cs = torch.cumsum(logq, 0)
    first = torch.ones_like(pid, dtype=torch.bool)
    first[1:] = pid[1:] != pid[:-1]
    seg_id = torch.cumsum(first.long(), 0) - 1
    base = (cs - logq)[first]  # cumulative sum just before each segment
    return torch.exp(cs - logq - base[seg_id]).to(alpha.dtype)


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
              max_fragments: int = 60_000_000, screen_probe: torch.Tensor | None = None):
    """Render one view. ``opacities`` (N,) in [0,1], ``colors`` (N,3). Returns dict with
    ``rgb`` (H,W,3), ``alpha`` (H,W), ``depth`` (H,W), ``means2d`` (N,2), ``radii`` (N,).
    ``screen_probe``: zeros (N, 2) added to the projected centres, so that its gradient is theirs."""
    dev = means.device
    uv, conic, radii, z, vis = project_gaussians(means, quats, scales, viewmat, K, width, height)
    if screen_probe is not None:
        uv = uv + screen_probe
    idx = torch.nonzero(vis, as_tuple=True)[0]
    H, W = height, width
    out = {"means2d": uv, "radii": radii, "visible": vis}
    img = torch.zeros(H, W, 5, device=dev, dtype=means.dtype)  # colour, alpha, depth
    if idx.numel() == 0:
        return out | {"rgb": img[..., :3], "alpha": img[..., 3], "depth": img[..., 4]}
    u, v, r = uv[idx, 0].detach(), uv[idx, 1].detach(), radii[idx]
    # the screen box: the 3-sigma square, cut to the box of the ellipse outside which alpha < 1/255
    # (opacity * exp(-q / 2) >= 1/255 needs q = d^T cov2^-1 d <= 2 ln(255 opacity), whose bounding box
    # has half-widths sqrt(2 ln(255 opacity) cov2_xx) and .._yy); no fragment that counts is cut
    A, B, C = conic[idx].detach().unbind(-1)
    q_max = 2 * torch.log((255.0 * opacities[idx].detach()).clamp_min(1.0))
    det = (A * C - B * B).clamp_min(1e-30)
    rx = torch.minimum(r, torch.sqrt(q_max * C / det) + 1e-3)
    ry = torch.minimum(r, torch.sqrt(q_max * A / det) + 1e-3)
    x0 = torch.floor(u - rx).clamp(0, W).long()
    x1 = torch.ceil(u + rx).clamp(0, W).long()
    y0 = torch.floor(v - ry).clamp(0, H).long()
    y1 = torch.ceil(v + ry).clamp(0, H).long()
    bw, bh = (x1 - x0), (y1 - y0)
    n = bw * bh
    keep = n > 0
    idx, x0, y0, bw, n = idx[keep], x0[keep], y0[keep], bw[keep], n[keep]
    total = int(n.sum())
    if total > max_fragments:
        raise RuntimeError(f"rasterize: {total} fragments exceed max_fragments={max_fragments}")
    # fragments: every pixel of every visible Gaussian's screen box. Gathers are ``index_select`` (a
    # contiguous row copy; the advanced-indexing kernel is several times slower on the CPU), and each
    # per-Gaussian quantity a fragment reads sits in one table: one gather forward, one index_add backward
    g = torch.repeat_interleave(torch.arange(len(idx), device=dev), n)
    box = torch.stack([x0, y0, bw, torch.cumsum(n, 0) - n, idx], 1).index_select(0, g)
    local = torch.arange(total, device=dev) - box[:, 3]
    px = box[:, 0] + local % box[:, 2]
    py = box[:, 1] + local // box[:, 2]
    gi = box[:, 4]
    table = torch.cat([uv, conic, opacities[:, None], colors, z[:, None]], 1)  # (N, 10)
    with torch.no_grad():  # which fragments count (alpha >= 1/255 inside the footprint), without autograd
        power, alpha = _fragment_alpha(table[:, :6].contiguous().index_select(0, gi), px, py)
        ok = torch.nonzero((power <= 0) & (alpha >= ALPHA_MIN), as_tuple=True)[0]
        gi, pid = gi.index_select(0, ok), (py * W + px).index_select(0, ok)
        # front to back inside every pixel: one sort of (pixel, depth rank) keys, where the rank orders the
        # Gaussians by depth with ties by index (the order a stable depth sort, then a stable pixel sort gives)
        by_depth = torch.argsort(z.detach(), stable=True)
        rank = torch.empty_like(by_depth)
        rank[by_depth] = torch.arange(len(by_depth), device=dev)
        order = torch.argsort(pid * len(by_depth) + rank.index_select(0, gi))
        gi, pid = gi.index_select(0, order), pid.index_select(0, order)
        # fragments behind a pixel's saturation (transmittance under T_MIN) get zero weight and pass no
        # gradient to the ones before them: drop them before the differentiable pass (each pixel keeps a
        # prefix of its list, so every kept fragment's transmittance is unchanged)
        live = _transmittance(alpha.index_select(0, ok).index_select(0, order), pid) >= T_MIN
        if not bool(live.all()):
            keep_ = torch.nonzero(live, as_tuple=True)[0]
            gi, pid = gi.index_select(0, keep_), pid.index_select(0, keep_)
    f = table.index_select(0, gi)  # the surviving fragments' quantities, differentiable, in compositing order
    f_shape, f_rgb, f_z = f.split([6, 3, 1], 1)
    _, alpha = _fragment_alpha(f_shape, pid % W, pid // W)
    Tk = _transmittance(alpha, pid)
    w = (alpha * Tk * (Tk.detach() >= T_MIN))[:, None]
    # colour, alpha and depth accumulated in one pass
    vals = w * torch.cat([f_rgb, torch.ones_like(w), f_z], 1)
    img = img.reshape(H * W, 5).index_add(0, pid, vals).reshape(H, W, 5)
    return out | {"rgb": img[..., :3], "alpha": img[..., 3], "depth": img[..., 4]}
