"""Pure-PyTorch differentiable Gaussian rasterizer: the reference and the CPU path.

Per Gaussian: EWA projection of the 3D covariance (Zwicker et al. 2001) with the 3DGS 0.3 px
low-pass dilation, a 3-sigma screen footprint (``radii``), and *fragments* only for the pixels of
that footprint where the Gaussian's alpha can reach 1/255 (no dense Gaussian x pixel product: each
row of the footprint's box is cut to the span of that ellipse, in closed form). Fragments are sorted
by (pixel, depth) and composited front to back with a segmented exclusive cumulative product of
(1 - alpha); the per-fragment alpha is capped at 0.99, fragments under 1/255 are dropped and
compositing stops once transmittance falls below 1e-4, as in 3DGS. Which fragments count, their
order and their transmittance are found without autograd; the compositing's gradient is written in
closed form (:class:`_Composite`), and autograd carries it from there through the projection.
Returns colour, alpha and expected depth on a black background, plus the screen-space means (for
densification statistics).

Pixel convention: pixel (row i, col j) is sampled at image point (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import math

import torch

from geot2v.splat.raster_cpu import composite, project

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
NEAR = 0.01
EPS2D = 0.3
LOG_T_MIN = math.log(T_MIN)
PASS_FRAGMENTS = 16  # a front-to-back slice's live box pixels per image pixel (see _live_fragments)
TILE = 8  # the pieces a box is cut into behind a slice (see _live_fragments)
# fragments a pixel over which rasterize slices front to back (a fit of real frames: ~50-300)
SLICE_ABOVE = 512


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N,4) quaternions (w, x, y, z), normalised here, -> (N,3,3)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(-1, 3, 3)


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
    J = torch.stack([fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2], -1).reshape(
        -1, 2, 3
    )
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


def _segments(pid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """In fragments sorted by pixel ``pid``: where each pixel's run begins (bool) and each
    fragment's run index."""
    first = torch.ones_like(pid, dtype=torch.bool)
    first[1:] = pid[1:] != pid[:-1]
    return first, torch.cumsum(first, 0) - 1


def _log_q(alpha: torch.Tensor) -> torch.Tensor:
    """log(1 - alpha) at ``alpha``'s precision, held in float64: a running sum of such values over a
    render's fragments is then exact (a float32 value keeps 29 spare bits in float64), so a pixel's
    sum does not depend on the fragments before its pixel (the sliced and the one-pass fragment
    lists give the same image bit for bit). Evaluated in float64, where ``log1p`` is vectorised (in
    float32 it is not: six times slower)."""
    return torch.log1p(-alpha.double()).to(alpha.dtype).double()


def _transmittance(alpha: torch.Tensor, pid: torch.Tensor) -> torch.Tensor:
    """Each fragment's transmittance in front of it, prod (1 - alpha) over the fragments before it
    in its pixel; fragments sorted by pixel ``pid``, front to back inside each."""
    logq = _log_q(alpha)
    before = torch.cumsum(logq, 0) - logq  # the running sum before each fragment
    first, seg = _segments(pid)
    return torch.exp(before - before[first].index_select(0, seg)).to(alpha.dtype)


def _cells(x0, y0, nx, ny):
    """Every cell of ``nx`` x ``ny`` grids starting at (``x0``, ``y0``), row by row: the grid it
    belongs to (its index) and its (x, y). Gathers are ``index_select`` (a contiguous copy; the
    advanced-indexing kernel is several times slower on the CPU), the row a float64 division (exact
    for these integers, and vectorised where an integer one is not)."""
    n = nx * ny
    k = torch.repeat_interleave(torch.arange(len(n), device=n.device), n)
    start = torch.stack([x0, y0, nx, torch.cumsum(n, 0) - n]).index_select(1, k)
    local = torch.arange(int(n.sum()), device=n.device) - start[3]
    row = torch.div(local.double(), start[2].double()).floor_().long()
    return k, start[0] + local - row * start[2], start[1] + row


def _span_cells(shape: torch.Tensor, gidx, x0, x1, y0, y1, W: int):
    """The pixels of the screen boxes [x0, x1) x [y0, y1) on which Gaussian ``gidx`` can reach alpha
    1/255, found row by row: on row y, a fragment counts only where q = a dx^2 + 2 b dx dy + c dy^2
    <= 2 ln(255 o) (dx = x + 0.5 - u, dy = y + 0.5 - v), an interval of x in closed form; the bound
    is widened a little against rounding, since the exact test is the caller's. Returns each pixel's
    Gaussian, pixel id and exponent p = -q / 2, and the Gaussian's opacity there."""
    k, _, y = _cells(torch.zeros_like(y0), y0, torch.ones_like(y0), y1 - y0)  # the boxes' rows
    g = gidx.index_select(0, k)
    u, v, ca, cb, cc, o = shape.index_select(1, g)
    dy = y.to(shape.dtype) + 0.5 - v
    q_max = 2 * torch.log((255.0 * o).clamp_min(1.0)) * (1 + 1e-4) + 1e-4
    bdy, cdy2 = cb * dy, cc * dy * dy
    half = torch.sqrt((bdy * bdy - ca * (cdy2 - q_max)).clamp_min(0.0)) / ca
    mid = u - 0.5 - bdy / ca  # the span's centre in pixel indices
    xs = torch.maximum(x0.index_select(0, k), torch.ceil(mid - half).long())
    xe = torch.minimum(x1.index_select(0, k), torch.floor(mid + half).long() + 1)
    n = (xe - xs).clamp_min(0)
    r = torch.repeat_interleave(torch.arange(len(n), device=n.device), n)  # each pixel's row
    row_start = xs - torch.cumsum(n, 0) + n  # a row's first x less its first pixel's index
    px = torch.arange(int(n.sum()), device=n.device) + row_start.index_select(0, r)
    ints = torch.stack([g, y * W]).index_select(1, r)
    dx = px.to(shape.dtype) + (0.5 - u).index_select(0, r)
    a_, bdy_, cdy2_, o_ = torch.stack([ca, bdy, cdy2, o]).index_select(1, r)
    return ints[0], ints[1] + px, -0.5 * (a_ * dx * dx + cdy2_) - bdy_ * dx, o_


def _counting(shape: torch.Tensor, gidx, x0, x1, y0, y1, W: int, live: torch.Tensor | None = None):
    """The fragments of these boxes that count (alpha >= 1/255 inside the footprint, and on a
    ``live`` pixel where given): Gaussian, pixel id and alpha (capped at ``ALPHA_MAX``) of each
    (``shape``: the table's first six rows). Without ``live``, the few pixels of the spans' rounding
    margin that do not count stay, with alpha 0: they add nothing, leave the transmittance as it is
    and receive no gradient, which costs less than cutting them out."""
    gi, pid, power, o = _span_cells(shape, gidx, x0, x1, y0, y1, W)
    alpha = (o * torch.exp(power)).clamp(max=ALPHA_MAX)
    ok = (power <= 0) & (alpha >= ALPHA_MIN)
    if live is None:
        return gi, pid, torch.where(ok, alpha, torch.zeros_like(alpha))
    ok = torch.nonzero(ok & live.index_select(0, pid), as_tuple=True)[0]
    return gi.index_select(0, ok), pid.index_select(0, ok), alpha.index_select(0, ok)


def _box_sums(sat: torch.Tensor, x0, x1, y0, y1) -> torch.Tensor:
    """Sums over the boxes [x0, x1) x [y0, y1) from a summed-area table ``sat`` (H + 1, W + 1)."""
    return sat[y1, x1] - sat[y0, x1] - sat[y1, x0] + sat[y0, x0]


def _tiles(boxes: torch.Tensor, sat: torch.Tensor) -> torch.Tensor:
    """The boxes (rows Gaussian, x0, x1, y0, y1) cut along a grid of ``TILE``-pixel tiles, keeping
    the pieces that hold a live pixel (``sat``: summed-area table of the live pixels)."""
    _, x0, x1, y0, y1 = boxes.unbind(1)
    tx0, ty0 = x0 // TILE, y0 // TILE
    k, tx, ty = _cells(tx0, ty0, (x1 - 1) // TILE - tx0 + 1, (y1 - 1) // TILE - ty0 + 1)
    row = boxes.index_select(0, k)
    px0, px1 = torch.maximum(row[:, 1], tx * TILE), torch.minimum(row[:, 2], (tx + 1) * TILE)
    py0, py1 = torch.maximum(row[:, 3], ty * TILE), torch.minimum(row[:, 4], (ty + 1) * TILE)
    pieces = torch.stack([row[:, 0], px0, px1, py0, py1], 1)
    return pieces[_box_sums(sat, px0, px1, py0, py1) > 0]


def _live_fragments(shape, z, idx, x0, x1, y0, y1, W: int, H: int, front_pass: bool):
    """The fragments that count and are not hidden behind a saturated front (transmittance under
    ``T_MIN``), sorted by pixel and front to back inside each: Gaussian, pixel id, alpha and
    transmittance of each.

    ``front_pass``: the Gaussians go front to back in slices of about ``PASS_FRAGMENTS`` live pixels
    a pixel; after each slice, the pixels whose transmittance fell under ``T_MIN`` (less a rounding
    margin) are dead: a Gaussian whose box holds no live pixel is skipped whole, the ``TILE``-pixel
    pieces of a box without one are not generated, and a fragment on a dead pixel is not kept. Every
    fragment skipped so lies behind a saturated front, where the exact cut below drops it anyway.
    """
    # front to back inside every pixel: one sort of (pixel, depth rank) keys, where the rank orders
    # the Gaussians by depth with ties by index (the order a stable depth sort, then a stable pixel
    # sort gives)
    by_depth = torch.argsort(z, stable=True)
    rank = torch.empty_like(by_depth)
    rank[by_depth] = torch.arange(len(by_depth), device=z.device)
    if not front_pass:
        gi, pid, alpha = _counting(shape, idx, x0, x1, y0, y1, W)
    else:
        order = torch.argsort(rank.index_select(0, idx))
        # visible boxes, front first
        rest = torch.stack([idx, x0, x1, y0, y1], 1).index_select(0, order)
        log_t = torch.zeros(H * W, dtype=torch.float64, device=z.device)
        live, sat = None, torch.zeros(H + 1, W + 1, dtype=torch.long, device=z.device)
        parts = []
        while len(rest):
            if live is None:  # no pixel dead yet: the boxes as they are
                n = (rest[:, 2] - rest[:, 1]) * (rest[:, 4] - rest[:, 3])
            else:  # each box's live pixels, from a summed-area table
                sat[1:, 1:] = live.view(H, W).long().cumsum(0).cumsum(1)
                n = _box_sums(sat, *rest[:, 1:].unbind(1))
                rest, n = rest[n > 0], n[n > 0]
                if not len(rest):
                    break
            m = max(
                1, int(torch.searchsorted(torch.cumsum(n, 0), PASS_FRAGMENTS * H * W, right=True))
            )
            part, rest = rest[:m], rest[m:]
            gi, pid, alpha = _counting(
                shape, *(part if live is None else _tiles(part, sat)).unbind(1), W, live
            )
            parts.append((gi, pid, alpha))
            log_t.index_add_(0, pid, _log_q(alpha))
            live = log_t >= LOG_T_MIN - 1e-6
            if bool(live.all()):
                live = None
        gi, pid, alpha = (torch.cat(c) for c in zip(*parts))
    key = pid * len(by_depth) + rank.index_select(0, gi)
    if W * H * len(by_depth) < 2**31:  # a 32-bit sort where the keys fit: a third faster
        key = key.int()
    order = torch.argsort(key)
    gi, pid, alpha = (
        gi.index_select(0, order),
        pid.index_select(0, order),
        alpha.index_select(0, order),
    )
    # fragments behind a pixel's saturation (transmittance under T_MIN) get zero weight and pass no
    # gradient to the ones before them: drop them (each pixel keeps a prefix of its list, so every
    # kept fragment's transmittance is unchanged)
    Tk = _transmittance(alpha, pid)
    live_ = Tk >= T_MIN
    if not bool(live_.all()):
        keep = torch.nonzero(live_, as_tuple=True)[0]
        gi, pid, alpha, Tk = (t.index_select(0, keep) for t in (gi, pid, alpha, Tk))
    return gi, pid, alpha, Tk


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the sorted, visible fragments into colour, alpha and depth,
    (5, H * W), with its gradient in closed form.

    Fragment k of a pixel has weight w_k = alpha_k T_k, with T_k = prod_{j<k} (1 - alpha_j), and
    adds w_k (rgb_k, 1, z_k). With g the loss gradient at its pixel and v_k = (rgb_k, 1, z_k):

    - dL/d(rgb_k, z_k) = w_k (g_rgb, g_z);
    - dL/dalpha_k = T_k <g, v_k> - S_k / (1 - alpha_k), S_k = sum_{j>k} w_j <g, v_j> (a suffix sum
      inside the pixel), since every later T_j carries the factor (1 - alpha_k);
    - alpha_k = min(o_k exp(p_k), ALPHA_MAX), p_k = -(a dx^2 + c dy^2) / 2 - b dx dy at
      dx = x + 0.5 - u, dy = y + 0.5 - v: the chain rule through it gives each fragment's gradient
      on its Gaussian's column of the table (u, v, a, b, c, o, rgb, z), summed per Gaussian.

    Autograd would build a graph of some thirty operations over the fragments for the same
    expressions; this is one pass (held to finite differences by
    ``tests/geot2v/splat/test_raster_torch.py``).
    """

    @staticmethod
    def forward(ctx, table, gi, pid, alpha, Tk, width: int, height: int):
        w = alpha * Tk
        grad = ctx.needs_input_grad[0]
        f = table.index_select(1, gi) if grad else table[6:].index_select(1, gi)
        rgbz = f[6:] if grad else f
        vals = torch.stack([w * rgbz[0], w * rgbz[1], w * rgbz[2], w, w * rgbz[3]])
        img = torch.zeros(5, height * width, dtype=table.dtype, device=table.device).index_add_(
            1, pid, vals
        )
        if grad:
            ctx.save_for_backward(f, gi, pid, alpha, Tk, w)
            ctx.width, ctx.n = width, table.shape[1]
        return img

    @staticmethod
    def backward(ctx, g_img):
        f, gi, pid, alpha, Tk, w = ctx.saved_tensors
        g = g_img.contiguous().index_select(1, pid)  # (5, M): rgb, alpha, depth
        gv = g[0] * f[6] + g[1] * f[7] + g[2] * f[8] + g[3] + g[4] * f[9]
        # S_k: the pixel's total less the running sum through k, in float64 (a running sum over
        # every fragment)
        run = torch.cumsum((w * gv).double(), 0)
        first, seg = _segments(pid)
        # each pixel's last fragment: where the next one starts a pixel, and the list's end (if any)
        ends = torch.cat([first[1:], first.new_ones(min(1, len(first)))])
        last = torch.nonzero(ends, as_tuple=True)[0]
        S = (run[last].index_select(0, seg) - run).to(alpha.dtype)
        d_raw = (Tk * gv - S / (1 - alpha)) * (alpha < ALPHA_MAX)  # the cap passes no gradient
        u, v, ca, cb, cc, o = f[:6]
        py = torch.div(pid.double(), ctx.width).floor_()
        dx = (pid - py * ctx.width).to(f.dtype) + 0.5 - u
        dy = py.to(f.dtype) + 0.5 - v
        d_p = d_raw * alpha  # d alpha / d p = alpha below the cap
        rows = torch.stack(
            [
                d_p * (ca * dx + cb * dy),
                d_p * (cc * dy + cb * dx),
                -0.5 * d_p * dx * dx,
                -d_p * dx * dy,
                -0.5 * d_p * dy * dy,
                d_raw * alpha / o,
                w * g[0],
                w * g[1],
                w * g[2],
                w * g[4],
            ]
        )
        grad = torch.zeros(10, ctx.n, dtype=f.dtype, device=f.device).index_add_(1, gi, rows)
        return grad, None, None, None, None, None, None


def _with_image(out: dict, img: torch.Tensor) -> dict:
    """``out`` with the (H, W, 5) image's colour, alpha and depth."""
    return out | {"rgb": img[..., :3], "alpha": img[..., 3], "depth": img[..., 4]}


def rasterize(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmat,
    K,
    width: int,
    height: int,
    max_fragments: int = 60_000_000,
    screen_probe: torch.Tensor | None = None,
    front_pass: bool = True,
    kernel: str = "torch",
):
    """Render one view. ``opacities`` (N,) in [0,1], ``colors`` (N,3). Returns dict with ``rgb``
    (H,W,3), ``alpha`` (H,W), ``depth`` (H,W), ``means2d`` (N,2), ``radii`` (N,). ``screen_probe``:
    zeros (N, 2) added to the projected centres, so that its gradient is theirs. ``front_pass``:
    where the screen boxes hold over ``SLICE_ABOVE`` fragments a pixel, generate them front to back
    in depth slices and skip what lies behind saturated pixels (the same image, the same gradients
    to float rounding; False: all at once, the plain form the tests compare against). ``kernel``:
    ``torch`` composites with the tensor operations here, ``cpu`` with the compiled loops of
    :mod:`geot2v.splat.raster_cpu` (the same arithmetic; CPU tensors only)."""
    if kernel not in ("torch", "cpu"):
        raise ValueError(f"rasterize: unknown kernel {kernel!r} (torch or cpu)")
    if kernel == "cpu":
        return _rasterize_cpu(
            means, quats, scales, opacities, colors, viewmat, K, width, height, screen_probe
        )
    dev = means.device
    uv, conic, radii, z, vis = project_gaussians(means, quats, scales, viewmat, K, width, height)
    if screen_probe is not None:
        uv = uv + screen_probe
    idx = torch.nonzero(vis, as_tuple=True)[0]
    H, W = height, width
    out = {"means2d": uv, "radii": radii, "visible": vis}
    img = torch.zeros(H, W, 5, device=dev, dtype=means.dtype)  # colour, alpha, depth
    if idx.numel() == 0:
        return _with_image(out, img)
    u, v, r = uv[idx, 0].detach(), uv[idx, 1].detach(), radii[idx]
    # the screen box: the 3-sigma square, cut to the box of the ellipse outside which alpha < 1/255
    # (opacity * exp(-q / 2) >= 1/255 needs q = d^T cov2^-1 d <= 2 ln(255 opacity), whose bounding
    # box has half-widths sqrt(2 ln(255 opacity) cov2_xx) and .._yy); no fragment that counts is cut
    A, B, C = conic[idx].detach().unbind(-1)
    q_max = 2 * torch.log((255.0 * opacities[idx].detach()).clamp_min(1.0))
    det = (A * C - B * B).clamp_min(1e-30)
    rx = torch.minimum(r, torch.sqrt(q_max * C / det) + 1e-3)
    ry = torch.minimum(r, torch.sqrt(q_max * A / det) + 1e-3)
    x0 = torch.floor(u - rx).clamp(0, W).long()
    x1 = torch.ceil(u + rx).clamp(0, W).long()
    y0 = torch.floor(v - ry).clamp(0, H).long()
    y1 = torch.ceil(v + ry).clamp(0, H).long()
    keep = (x1 > x0) & (y1 > y0)
    idx, x0, x1, y0, y1 = idx[keep], x0[keep], x1[keep], y0[keep], y1[keep]
    total = int(((x1 - x0) * (y1 - y0)).sum())
    if total > max_fragments:
        raise RuntimeError(f"rasterize: {total} fragments exceed max_fragments={max_fragments}")
    # the table: one column a Gaussian (u, v, conic a, b, c, opacity, rgb, depth), gathered per
    # fragment
    table = torch.cat([uv.T, conic.T, opacities[None], colors.T, z[None]])
    # which fragments count, in compositing order, their alpha and transmittance
    with torch.no_grad():
        frags = _live_fragments(
            table[:6].detach(),
            z.detach(),
            idx,
            x0,
            x1,
            y0,
            y1,
            W,
            H,
            front_pass and total > SLICE_ABOVE * H * W,
        )
    img = _Composite.apply(table, *frags, W, H).T.reshape(H, W, 5)  # colour, alpha, depth
    return _with_image(out, img)


def _rasterize_cpu(means, quats, scales, opacities, colors, viewmat, K, W, H, screen_probe):
    """:func:`rasterize` with the compiled kernels of :mod:`geot2v.splat.raster_cpu`: the
    projection, the screen boxes and the front-to-back order (depth, ties by index) in one loop over
    the Gaussians, then the compositing: the expressions above, equal to float rounding."""
    uv, conic, z, radii, vis, order, boxes, total = project(
        means, quats, scales, opacities.detach(), viewmat, K, W, H, NEAR, EPS2D
    )
    if screen_probe is not None:
        uv = uv + screen_probe
    out = {"means2d": uv, "radii": radii, "visible": vis}
    if not bool(vis.any()):
        img = torch.zeros(H, W, 5, dtype=means.dtype)
        return _with_image(out, img)
    table = torch.cat([uv.T, conic.T, opacities[None], colors.T, z[None]])
    img = composite(table, order, boxes, W, H, total, (ALPHA_MIN, ALPHA_MAX, T_MIN))
    img = img.reshape(H, W, 5)
    return _with_image(out, img)
