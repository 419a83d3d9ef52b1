"""GPU benchmark: where one DeformableGS iteration spends its time (issue 8).

Times the pieces of one training iteration in isolation with CUDA events, at the anchor's size
(256^2) and at Gaussian counts around the anchor's (20k, 80k): the deformation MLP forward +
backward (fp32, TF32, bf16 autocast), the rasterizer forward + backward (``raster_ms``: the
``render`` call the trainer makes; with gsplat also ``raster_sh_in_torch_ms``, the first version's
call with SH evaluated in PyTorch; rows from before 49d6c46 have ``raster_ms`` = that call and
``raster_gsplat_sh_ms`` = SH inside gsplat), the L1 + SSIM loss, and the fused Adam step over all
Gaussian parameters. Synthetic inputs (random Gaussians in front of one camera): the point is cost,
not quality. Prints a table and writes JSON with the card's name. ``--packs 1,4,16`` also times the
packed pieces (``Trainer.fit_pack``) for B copies of one scene of ``--pack-gaussians`` per clip: the
stacked MLP in fp32 / TF32 / bf16 (batched matmuls with the biases folded in, the trainer's layout;
``badd``: batched ``baddbmm``, its layout before 2026-12-15; clip by clip; clip by clip with bias +
ReLU fused into the matmul), one ``render_pack`` call over the B scenes, the batched loss (SSIM's
blur as banded matmuls, the trainer's, and as cuDNN grouped convolutions, ``loss_conv_ms``, its path
before 2026-12-14), Adam, and whole iterations (and again with the ``badd`` MLP) with a profiler
table each, per pack and per clip, so the scaling with B is visible without whole fits.

    python benchmarks/bench_gpu_components.py --json benchmarks/gpu_components.json \\
        --packs 1,4,16 --trace t
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import time
from pathlib import Path


def _time(fn, reps: int, warm: int = 5) -> float:
    """Median milliseconds of ``fn`` over ``reps`` runs, timed with CUDA events (wall clock on the
    CPU)."""
    import time

    import torch

    for _ in range(warm):
        fn()
    out = []
    if not torch.cuda.is_available():
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            out.append(1000 * (time.perf_counter() - t))
        return sorted(out)[len(out) // 2]
    torch.cuda.synchronize()
    for _ in range(reps):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        torch.cuda.synchronize()
        out.append(a.elapsed_time(b))
    out.sort()
    return out[len(out) // 2]


def _synthetic(n: int, dev: str) -> dict:
    """``n`` raw Gaussians (log-scales, opacity logits, degree-3 SH) in front of an identity
    camera."""
    import torch

    g = torch.Generator(device=dev).manual_seed(0)
    means = (torch.rand(n, 3, device=dev, generator=g) - 0.5) * torch.tensor(
        [4.0, 4.0, 2.0], device=dev
    )
    means[:, 2] += 5.0
    return {
        "means": means,
        "quats": torch.randn(n, 4, device=dev, generator=g),
        "scales": torch.full((n, 3), -3.5, device=dev),
        "opacities": torch.zeros(n, device=dev),
        "sh": 0.3 * torch.randn(n, 16, 3, device=dev, generator=g),
    }


def main(argv=None) -> int:
    import torch

    from geot2v.io.atomic import append_json
    from geot2v.metrics.image import gaussian_window
    from geot2v.splat.deform import DeformField
    from geot2v.splat.render import _render_gsplat, render, view_colors
    from geot2v.splat.train import photometric_loss

    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="20000,80000")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--rasterizer", default="gsplat")
    ap.add_argument("--json", required=True)
    ap.add_argument(
        "--packs", default="", help="pack sizes B to time the packed pieces at, e.g. 1,4,8"
    )
    ap.add_argument(
        "--pack-gaussians", type=int, default=25_000, help="Gaussians per clip of the packed pieces"
    )
    ap.add_argument(
        "--mlp-only",
        action="store_true",
        help="of the packed pieces, only the MLP rows (no gsplat needed)",
    )
    ap.add_argument(
        "--trace",
        default=None,
        help="write a torch-profiler table of 10 iterations to TRACE.<n>.txt",
    )
    ap.add_argument(
        "--host-rows",
        action="store_true",
        help="only the loss and per-clip MLP rows against their "
        "forms before 2026-12-16, one clip and each --packs size (runs on the CPU too)",
    )
    a = ap.parse_args(argv)
    dev = "cuda" if torch.cuda.is_available() else "cpu"  # the CPU only to try the script out
    H = W = 256
    K = torch.tensor([[222.2, 0, 128], [0, 222.2, 128], [0, 0, 1]], device=dev)
    V = torch.eye(4, device=dev)[:3]
    gt = torch.rand(H, W, 3, device=dev)
    window = gaussian_window(device=dev)
    rows = []
    if a.host_rows:
        return _host_rows(a, dev, window)
    for n in (int(s) for s in a.sizes.split(",") if s):  # --sizes "" : the packed pieces only
        P = {k: v.requires_grad_() for k, v in _synthetic(n, dev).items()}
        field = DeformField().to(dev)
        tau = torch.full((n, 1), 0.5, device=dev)

        def mlp(mode):
            def run():
                with torch.autocast(dev, dtype=torch.bfloat16, enabled=mode == "bf16"):
                    dx, dq, ds = field(P["means"], tau)
                (dx.float().sum() + dq.float().sum() + ds.float().sum()).backward()

            return run

        def raster():
            out = render(
                P["means"],
                P["quats"],
                torch.exp(P["scales"]),
                torch.sigmoid(P["opacities"]),
                P["sh"],
                3,
                V,
                K,
                W,
                H,
                backend=a.rasterizer,
            )
            out["rgb"].sum().backward()

        # the first version's gsplat call: SH evaluated in PyTorch, RGB to gsplat
        def raster_sh_in_torch():
            out = _render_gsplat(
                P["means"],
                P["quats"],
                torch.exp(P["scales"]),
                torch.sigmoid(P["opacities"]),
                view_colors(P["means"], P["sh"], 3, V),
                V,
                K,
                W,
                H,
            )
            out["rgb"].sum().backward()

        pred = torch.rand(1, H, W, 3, device=dev, requires_grad=True)

        def loss():
            photometric_loss(pred, gt[None], window, 0.2)[0].sum().backward()

        for p in P.values():
            p.grad = torch.zeros_like(p)
        opt = torch.optim.Adam(list(P.values()), lr=1e-4, eps=1e-15, fused=dev == "cuda")
        res = {"n_gaussians": n}
        was = torch.backends.cuda.matmul.allow_tf32
        for mode in ("fp32", "tf32", "bf16"):
            torch.backends.cuda.matmul.allow_tf32 = mode == "tf32"
            res[f"mlp_{mode}_ms"] = _time(mlp(mode), a.reps)
        torch.backends.cuda.matmul.allow_tf32 = was
        res["raster_ms"] = _time(raster, a.reps)
        if a.rasterizer == "gsplat":
            res["raster_sh_in_torch_ms"] = _time(raster_sh_in_torch, a.reps)
        res["loss_ms"] = _time(loss, a.reps)
        with _autograd_ssim():
            res["loss_autograd_ms"] = _time(loss, a.reps)
        res["adam_ms"] = _time(opt.step, a.reps)
        rows.append(res)
        # one synthetic iteration (MLP, render, loss, Adam) under the profiler
        if a.trace and dev == "cuda":
            from torch.profiler import ProfilerActivity, profile

            def iteration():
                mlp("fp32")()
                raster()
                loss()
                opt.step()

            for _ in range(3):
                iteration()
            torch.cuda.synchronize()
            with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                for _ in range(10):
                    iteration()
                torch.cuda.synchronize()
            table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30)
            Path(a.trace).with_suffix(f".{n}.txt").write_text(table)
            print(table[:4000])
    pack_rows = _packed(a, dev, K, V, window) if a.packs else []
    card = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
    cols = [
        "n_gaussians",
        "mlp_fp32_ms",
        "mlp_tf32_ms",
        "mlp_bf16_ms",
        "raster_ms",
        "raster_sh_in_torch_ms",
        "loss_ms",
        "loss_autograd_ms",
        "adam_ms",
    ]
    print(f"card: {card}, torch {torch.__version__}, rasterizer {a.rasterizer}, {H}x{W}")
    print("| " + " | ".join(cols) + " |")
    for r in rows:
        print(
            "| "
            + " | ".join(
                f"{r[c]:.3f}" if isinstance(r.get(c), float) else str(r.get(c, "-")) for c in cols
            )
            + " |"
        )
    if pack_rows:
        print("| pack | Gaussians per clip | piece | ms per pack | ms per clip |")
        for r in pack_rows:
            for c in (k for k in r if k.endswith("_ms")):
                print(
                    f"| {r['pack']} | {r['n_gaussians_per_clip']} "
                    f"| {c[:-3]} | {r[c]:.3f} | {r[c] / r['pack']:.3f} |"
                )
    append_json(
        a.json,
        {
            "card": card,
            "torch": torch.__version__,
            "rasterizer": a.rasterizer,
            "size": [H, W],
            "reps": a.reps,
            "rows": rows,
            "pack_rows": pack_rows,
        },
    )
    return 0


@functools.cache
def _fused_linear_relu():
    """relu(x @ w + b) with the ReLU in cuBLAS's epilogue (``torch._addmm_activation``) as an
    autograd function (the op has no derivative of its own): a candidate for the deformation MLP's
    hidden layers, measured here before it goes anywhere near the trainer. Built once (torch is
    imported lazily)."""
    import torch

    class FusedLinearReLU(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x, w, b):
            y = torch._addmm_activation(b, x, w)
            ctx.save_for_backward(x, w, y)
            return y

        @staticmethod
        def backward(ctx, g):
            x, w, y = ctx.saved_tensors
            g = torch.ops.aten.threshold_backward(g, y, 0)
            return g @ w.T, x.T @ g, g.sum(0)

    return FusedLinearReLU


def _mlp_variant(field, x, variant: str):
    """The stacked field's function over (B, N, in_dim) inputs (``field.encode``) in other layouts:
    "clip" is the trainer's own per-clip path (``field._mlp(x_b, *field._per_clip()[b])``, addmm per
    clip and layer: cuBLAS picks its own split of the long reduction in the weight gradients),
    "fused" the same with bias + ReLU fused into the matmul, "badd" the batched path before
    2026-12-15 (``baddbmm`` over the unpadded widths, which first copies the broadcast bias into its
    output); the trainer's batched path is ``field(...)`` (biases folded into padded matmuls)."""
    import torch

    if variant == "clip":
        return torch.stack(
            [field._mlp(x[b], w, bias) for b, (w, bias) in enumerate(field._per_clip())]
        )
    if variant == "badd":
        h = x
        for i in range(field.depth):
            h = torch.relu(torch.baddbmm(field.biases[i][:, None], h, field.weights[i]))
            if i == field.skip:
                h = torch.cat([x, h], -1)
        return torch.baddbmm(field.biases[-1][:, None], h, field.weights[-1])
    outs = []
    for b in range(x.shape[0]):
        h0 = h = x[b]
        for i in range(field.depth):
            w, bias = field.weights[i][b], field.biases[i][b]
            if torch.is_autocast_enabled(h.device.type):
                dt = torch.get_autocast_dtype(h.device.type)
                with torch.autocast(h.device.type, enabled=False):
                    h = _fused_linear_relu().apply(h.to(dt), w.to(dt), bias.to(dt))
            else:
                h = _fused_linear_relu().apply(h, w, bias)
            if i == field.skip:
                h = torch.cat([h0.to(h.dtype), h], -1)
        outs.append(torch.addmm(field.biases[-1][b], h, field.weights[-1][b]))
    return torch.stack(outs)


def _packed(a, dev, K, V, window) -> list[dict]:
    """Packed pieces for B copies of one synthetic scene of ``--pack-gaussians`` Gaussians per clip
    (the anchor clip's TF32 pack of 16 ran at ~25k per clip): the deformation MLP forward + backward
    in every precision and layout, one ``render_pack`` over the B scenes, the batched loss, the
    fused Adam step over the pack's Gaussian parameters, and whole iterations (MLP, deformation,
    render, loss, backward, both Adam steps) in TF32 and bf16; with ``--trace``, a torch-profiler
    table of each whole iteration sorted by GPU time (TRACE.pack<B>_<mode>.txt)."""
    import torch

    from geot2v.splat.deform import DeformField, deformed
    from geot2v.splat.render import render_pack
    from geot2v.splat.train import photometric_loss

    H = W = 256
    n = a.pack_gaussians
    out = []
    for B in (int(s) for s in a.packs.split(",")):
        syn = _synthetic(n, dev)
        P = {
            "means": syn["means"],
            "quats": syn["quats"],
            "scales": syn["scales"],
            "opacities": syn["opacities"],
            "sh0": syn["sh"][:, :1],
            "shN": syn["sh"][:, 1:],
        }
        P = {
            k: torch.nn.Parameter(v.repeat((B,) + (1,) * v.ndim).contiguous()) for k, v in P.items()
        }
        field = DeformField(batch=B, seeds=list(range(B))).to(dev)
        opt = torch.optim.Adam(
            [{"params": [v]} for v in P.values()], lr=1e-4, eps=1e-15, fused=dev == "cuda"
        )
        dopt = torch.optim.Adam(field.parameters(), lr=1e-4, eps=1e-15, fused=dev == "cuda")
        tau = torch.full((B, 1, 1), 0.5, device=dev)
        Vs, Ks = V.repeat(B, 1, 1), K.repeat(B, 1, 1)
        gt = torch.rand(B, H, W, 3, device=dev)
        # in the trainer's layout: gsplat's (B, H, W, 3) images, SSIM over their NCHW views (rows
        # before 2026-12-15 timed a contiguous NCHW prediction, which cuDNN convolves faster than
        # these views)
        pred = torch.rand(B, H, W, 3, device=dev, requires_grad=True)
        counts = [n] * B

        def mlp(mode, layout="bmm"):
            def run():
                with torch.autocast(dev, dtype=torch.bfloat16, enabled=mode == "bf16"):
                    if layout == "bmm":
                        dx, dq, ds = field(P["means"], tau)
                    else:
                        x = field.encode(P["means"], tau)
                        # as the trainer's forward: bf16 from the start
                        if torch.is_autocast_enabled(dev):
                            x = x.to(torch.bfloat16)
                        dx, dq, ds = _mlp_variant(field, x, layout).split((3, 4, 3), -1)
                (dx.float().sum() + dq.float().sum() + ds.float().sum()).backward()

            return run

        def raster():
            o = render_pack(
                P["means"],
                P["quats"],
                torch.exp(P["scales"]),
                torch.sigmoid(P["opacities"]),
                torch.cat([P["sh0"], P["shN"]], 2),
                3,
                Vs,
                Ks,
                counts,
                W,
                H,
                backend=a.rasterizer,
            )
            o["rgb"].sum().backward()

        def loss():
            photometric_loss(pred, gt, window, 0.2)[0].sum().backward()

        def iteration(mode):
            def run():  # the trainer's deformation iteration, densification statistics left out
                with torch.autocast(dev, dtype=torch.bfloat16, enabled=mode == "bf16"):
                    d = field(P["means"], tau, counts=counts)
                means, quats, scales = deformed(P, *(t.float() for t in d))
                o = render_pack(
                    means,
                    quats,
                    scales,
                    torch.sigmoid(P["opacities"]),
                    torch.cat([P["sh0"], P["shN"]], 2),
                    3,
                    Vs,
                    Ks,
                    counts,
                    W,
                    H,
                    backend=a.rasterizer,
                )
                photometric_loss(o["rgb"], gt, window, 0.2)[0].sum().backward()
                opt.step()
                opt.zero_grad(set_to_none=True)
                dopt.step()
                dopt.zero_grad(set_to_none=True)

            return run

        res = {"pack": B, "n_gaussians_per_clip": n}
        was = torch.backends.cuda.matmul.allow_tf32
        try:
            for mode in ("fp32", "tf32", "bf16"):
                torch.backends.cuda.matmul.allow_tf32 = mode == "tf32"
                for layout in ("bmm", "badd", "clip", "fused"):
                    key = f"mlp_{mode}_ms" if layout == "bmm" else f"mlp_{layout}_{mode}_ms"
                    res[key] = _time(mlp(mode, layout), a.reps)
                    field.zero_grad(set_to_none=True)
            torch.backends.cuda.matmul.allow_tf32 = True
            if a.mlp_only:
                out.append(res)
                print(res)
                continue
            res["raster_ms"] = _time(raster, a.reps)
            res["loss_ms"] = _time(loss, a.reps)
            with _autograd_ssim():  # before 2026-12-16: autograd through the SSIM map
                res["loss_autograd_ms"] = _time(loss, a.reps)
            with _conv_ssim():  # before 2026-12-14: the blur as cuDNN grouped convolutions
                res["loss_conv_ms"] = _time(loss, a.reps)
            for v in P.values():
                v.grad = torch.zeros_like(v)
            res["adam_ms"] = _time(opt.step, a.reps)
            for mode in ("tf32", "bf16"):
                res[f"iteration_{mode}_ms"] = _time(iteration(mode), a.reps)
                with _badd_field(field):  # before 2026-12-15: the batched MLP by baddbmm
                    res[f"iteration_badd_{mode}_ms"] = _time(iteration(mode), a.reps)
                if a.trace and dev == "cuda":
                    res[f"trace_{mode}"], launches, syncs = _trace(
                        iteration(mode), f"{a.trace}.pack{B}_{mode}.txt"
                    )
                    res[f"launches_per_it_{mode}"], res[f"syncs_per_it_{mode}"] = launches, syncs
        finally:
            torch.backends.cuda.matmul.allow_tf32 = was
        out.append(res)
        print(
            {
                k: round(v, 3) if isinstance(v, float) else v
                for k, v in res.items()
                if not k.startswith("trace")
            }
        )
    return out


@contextlib.contextmanager
def _badd_field(field):
    """``field``'s batched path as it was before 2026-12-15 (``baddbmm`` over the unfolded encoding)
    inside."""
    from geot2v.splat.deform import DeformField

    field.encode = lambda xyz, tau, folded=False: DeformField.encode(field, xyz, tau)
    field._mlp_folded = lambda x: _mlp_variant(field, x, "badd")
    try:
        yield
    finally:
        del field.encode, field._mlp_folded


def _host_rows(a, dev: str, window) -> int:
    """The two pieces of a step whose work 2026-12-16 cut, each against its former form in the same
    process, for B = 1 and each ``--packs`` size: the trainer's loss over B 256^2 images (SSIM's
    gradient in closed form; before: autograd through the map) and the per-clip MLP forward +
    backward over ``--pack-gaussians`` rows per clip (each clip's weights as views; before: indexed,
    which the backward turns into zero-filled copies of the stacked parameters). Milliseconds and
    ATen operations dispatched per call (views included: a device-independent count of the host's
    work, which bounds one clip alone on a GPU). On CUDA also the field (encoding, MLP and heads)
    and the loss each replayed as a CUDA graph (``GraphCache``) against eager (2026-12-17), and the
    render three ways (2026-12-17, :func:`_render_rows`; needs gsplat installed). Appends one entry
    to ``--json``; runs on the CPU too (without the CUDA rows)."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    from geot2v.io.atomic import append_json
    from geot2v.splat.deform import DeformField
    from geot2v.splat.train import photometric_loss

    class _Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.n += 1
            return func(*args, **(kwargs or {}))

    def measure(fn, row, name):
        row[f"{name}_ms"] = _time(fn, a.reps)
        with _Count() as count:
            fn()
        row[f"{name}_aten_ops"] = count.n

    rows = []
    for B in sorted({1} | {int(s) for s in a.packs.split(",") if s}):
        g = torch.Generator(device=dev).manual_seed(B)
        gt = torch.rand(B, 256, 256, 3, device=dev, generator=g)
        pred = (
            (gt + 0.1 * torch.randn(gt.shape, device=dev, generator=g)).clamp(0, 1).requires_grad_()
        )
        field = DeformField(batch=B, seeds=list(range(B))).to(dev)
        xyz, tau = (
            torch.randn(B, a.pack_gaussians, 3, device=dev, generator=g),
            torch.rand(B, 1, 1, device=dev),
        )
        x = field.encode(xyz, tau)

        def loss():
            photometric_loss(pred, gt, window, 0.2)[0].sum().backward()

        def mlp():
            field.zero_grad(set_to_none=True)
            _mlp_variant(field, x, "clip").sum().backward()

        row = {"pack": B, "n_gaussians_per_clip": a.pack_gaussians}
        measure(loss, row, "loss")
        with _autograd_ssim():
            measure(loss, row, "loss_autograd")
        measure(mlp, row, "mlp_clip_views")
        with _indexed_clips():
            measure(mlp, row, "mlp_clip_indexed")
        # 2026-12-17: the field (encoding, MLP, heads) and the loss as the trainer's cuda_graphs
        # replays them
        counts, params = [a.pack_gaussians] * B, tuple(field.parameters())

        def field_eager():
            field.zero_grad(set_to_none=True)
            sum(o.sum() for o in field(xyz, tau, counts=counts)).backward()

        measure(field_eager, row, "field_eager")
        if dev == "cuda":
            from geot2v.splat.graphs import GraphCache

            graphs = {"field": GraphCache(), "loss": GraphCache()}

            def field_graphed():
                field.zero_grad(set_to_none=True)
                out = graphs["field"].run(
                    lambda p, t, *_: field(p, t, counts=counts), (xyz, tau, *params)
                )
                sum(o.sum() for o in out).backward()

            def loss_graphed():
                graphs["loss"].run(lambda p, t: photometric_loss(p, t, window, 0.2), (pred, gt))[
                    0
                ].sum().backward()

            measure(field_graphed, row, "field_graphed")
            measure(loss_graphed, row, "loss_graphed")
            try:  # new in 2026-12-17 and first run on a GPU there: its failure keeps the rows above
                row |= _render_rows(measure, B, a.pack_gaussians, graphs)
            except Exception as e:  # noqa: BLE001 - recorded in the row and printed
                row["render_rows_error"] = f"{type(e).__name__}: {e}"
            # 1 each: replays were timed
            row["graph_captures"] = {k: g.captures for k, g in graphs.items()}
        rows.append(row)
        print(row)
    card = (
        torch.cuda.get_device_name(0)
        if dev == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)"
    )
    print(
        f"card: {card}, torch {torch.__version__}, 256x256, "
        f"{a.pack_gaussians} rows per clip, median of {a.reps}"
    )
    print("| clips | piece | ms | ATen ops | before 2026-12-16: ms | ATen ops |")
    for r in rows:
        for now, before in (("loss", "loss_autograd"), ("mlp_clip_views", "mlp_clip_indexed")):
            print(
                f"| {r['pack']} | {now} | {r[now + '_ms']:.2f} "
                f"| {r[now + '_aten_ops']} | {r[before + '_ms']:.2f} | "
                f"{r[before + '_aten_ops']} |"
            )
    if dev == "cuda":
        print("| clips | piece | graphed ms | ATen ops on the host | eager ms | ATen ops |")
        for r in rows:
            for graphed, eager in (
                ("field_graphed", "field_eager"),
                ("loss_graphed", "loss"),
                ("render_fixed_graphed", "render_fixed"),
                ("render_fixed", "render_gsplat"),
            ):
                if graphed + "_ms" not in r:
                    continue
                print(
                    f"| {r['pack']} | {graphed} | {r[graphed + '_ms']:.2f} "
                    f"| {r[graphed + '_aten_ops']} | "
                    f"{r[eager + '_ms']:.2f} | {r[eager + '_aten_ops']} |"
                )
    append_json(
        a.json,
        {
            "card": card,
            "torch": torch.__version__,
            "size": [256, 256],
            "reps": a.reps,
            "date": time.strftime("%Y-%m-%d"),
            "host_rows": rows,
        },
    )
    return 0


def _render_rows(measure, B: int, n: int, graphs: dict) -> dict:
    """2026-12-17: B scenes of ``n`` Gaussians (degree-3 SH) rendered at 256^2, forward + backward,
    three ways: gsplat's ``rasterization`` (its tile intersection reads the pair count back to the
    host), the same kernels with the fixed-capacity tile lists (``render_pack(isect_capacity=...)``:
    no host synchronisation) and that call replayed as a CUDA graph. The capacity is 1.5x the
    scenes' pair count."""
    import torch

    from geot2v.splat.render import render_pack

    dev = "cuda"
    scenes = [_synthetic(n, dev) for _ in range(B)]
    P = {k: torch.stack([s[k] for s in scenes]) for k in scenes[0]}
    P["scales"], P["opacities"] = torch.exp(P["scales"]), torch.sigmoid(P["opacities"])
    P = {k: v.requires_grad_() for k, v in P.items()}
    V = torch.eye(4, device=dev)[:3].repeat(B, 1, 1)
    K = torch.tensor([[222.2, 0, 128], [0, 222.2, 128], [0, 0, 1]], device=dev).repeat(B, 1, 1)
    args = (P["means"], P["quats"], P["scales"], P["opacities"], P["sh"])

    def draw(m, q, s, o, sh, capacity=None):
        return render_pack(
            m, q, s, o, sh, 3, V, K, [n] * B, 256, 256, backend="gsplat", isect_capacity=capacity
        )

    needed = int(draw(*args, capacity=1)["isect_needed"])
    cap = int(1.5 * needed)

    def run(capacity):
        def f():
            for p in args:
                p.grad = None
            draw(*args, capacity=capacity)["rgb"].sum().backward()

        return f

    def graphed():
        for p in args:
            p.grad = None
        graphs["render"].run(
            lambda *t: draw(*t, capacity=cap)["rgb"], args, key=cap
        ).sum().backward()

    from geot2v.splat.graphs import GraphCache

    graphs["render"] = GraphCache()
    row = {"isect_pairs": needed, "isect_capacity": cap}
    measure(run(None), row, "render_gsplat")
    measure(run(cap), row, "render_fixed")
    measure(graphed, row, "render_fixed_graphed")
    with torch.no_grad():
        ref, fixed = draw(*args)["rgb"], draw(*args, capacity=cap)["rgb"]
    row["render_fixed_max_abs_diff"] = float((ref - fixed).abs().max())
    return row


@contextlib.contextmanager
def _indexed_clips():
    """The per-clip MLP path as before 2026-12-16 inside: each clip's weights indexed out of the
    stack."""
    from geot2v.splat.deform import DeformField

    views = DeformField._per_clip
    DeformField._per_clip = lambda f: [
        (tuple(w[b] for w in f.weights), tuple(bias[b] for bias in f.biases))
        for b in range(f.weights[0].shape[0])
    ]
    try:
        yield
    finally:
        DeformField._per_clip = views


def _ssim_map_s13(a, b, taps):
    """The SSIM map as 2026-12-14 to 2026-12-16 computed it (the loss differentiated it by
    autograd): this formula, kept here to time the loss as it was (``loss_autograd_ms``)."""
    import torch

    from geot2v.metrics import image

    c = a.shape[1]
    m = image._blur(torch.cat([a, b, a * a, b * b, a * b], 1), taps)
    mu_a, mu_b = m[:, :c], m[:, c : 2 * c]
    saa, sbb, sab = (
        m[:, 2 * c : 3 * c] - mu_a**2,
        m[:, 3 * c : 4 * c] - mu_b**2,
        m[:, 4 * c :] - mu_a * mu_b,
    )
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))


@contextlib.contextmanager
def _autograd_ssim():
    """The trainer's loss with its SSIM as before 2026-12-16 inside: autograd through
    :func:`_ssim_map_s13`."""
    from geot2v.splat import train

    closed_form = train.mean_ssim
    train.mean_ssim = lambda a, b, w: _ssim_map_s13(a, b, w).mean((1, 2, 3))
    try:
        yield
    finally:
        train.mean_ssim = closed_form


@contextlib.contextmanager
def _conv_ssim():
    """SSIM's blur as the grouped convolutions (the CPU's path, CUDA's before 2026-12-14) inside."""
    from geot2v.metrics import image

    blur = image._blur
    image._blur = image.conv_blur
    try:
        yield
    finally:
        image._blur = blur


_LAUNCHES = (
    "cudaLaunchKernel",
    "cudaLaunchKernelExC",
    "cuLaunchKernel",
    "cuLaunchKernelEx",
    "cudaMemcpyAsync",
    "cudaMemsetAsync",
)
_SYNCS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize")


def _trace(fn, path: str, iters: int = 5) -> tuple[str, float, float]:
    """A torch-profiler table of ``iters`` runs of ``fn``, sorted by GPU time, written to ``path``;
    with the runs' kernel launches (and asynchronous copies / memsets) and host synchronisations per
    run: one clip alone is bound by the host issuing these, so their count is what a single-clip
    speed-up must cut."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    table = prof.key_averages().table(
        sort_by="self_device_time_total", row_limit=40, max_name_column_width=90
    )
    names = [e.name for e in prof.events()]
    launches = sum(n in _LAUNCHES for n in names) / iters
    syncs = (sum(n in _SYNCS for n in names) - 1) / iters  # less the synchronize that ends the runs
    Path(path).write_text(
        table + f"\nper run: {launches:.1f} launches, {syncs:.1f} host synchronisations\n"
    )
    print(table[:6000])
    print(f"per run: {launches:.1f} launches, {syncs:.1f} host synchronisations")
    return path, launches, syncs


if __name__ == "__main__":
    raise SystemExit(main())
