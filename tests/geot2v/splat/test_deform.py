"""The deformation field: shapes, packed fields, batched and per-clip MLP paths, precision."""

import math
from pathlib import Path

import torch


def test_deform_field_shapes_and_skip():
    from geot2v.splat.deform import DeformField, positional_encoding

    f = DeformField()
    assert f.in_dim == 63 + 21  # xyz: 3 + 3*2*10, t: 1 + 1*2*10 (A6: 10 frequencies, raw included)
    assert len(f.weights) == 8 + 1  # 8 hidden layers + the three heads as one (256 x 10) layer
    # skip at layer 4
    assert f.weights[5].shape == (1, 256 + 84, 256) and f.weights[4].shape == (
        1,
        256,
        256,
    )
    assert f.weights[-1].shape == (1, 256, 10)
    x = torch.randn(7, 3, requires_grad=True)
    d_xyz, d_rot, d_s = f(x, torch.rand(7, 1))
    assert d_xyz.shape == (7, 3) and d_rot.shape == (7, 4) and d_s.shape == (7, 3)
    d_xyz.sum().backward()
    assert x.grad is None  # canonical xyz is detached at the MLP input (A6)
    pe = positional_encoding(torch.tensor([[0.5]]), 2)
    assert torch.allclose(
        pe, torch.tensor([[0.5, math.sin(0.5), math.sin(1.0), math.cos(0.5), math.cos(1.0)]])
    )


def test_packed_field_is_independent_fields():
    """A field of B clips is B MLPs: clip b's output depends only on its own weights and input, and
    its initialisation only on its own seed (not on the pack it is in)."""
    from geot2v.splat.deform import DeformField

    pack = DeformField(4, 32, batch=3, seeds=[5, 0, 5])
    alone = DeformField(4, 32, batch=1, seeds=[0])
    x, t = torch.randn(3, 11, 3), torch.rand(3, 1, 1)
    out = pack(x, t)
    ref = alone(x[1], t[1].expand(11, 1))
    for o, r in zip(out, ref):
        assert torch.allclose(o[1], r, atol=1e-6)
    # seeds 5 and 5: same MLP
    assert torch.equal(pack(x, t)[0][0], pack(x[[0, 0, 0]], t[[0, 0, 0]])[0][2])
    sel = pack.select(1)
    assert all(
        torch.equal(a, b)
        for a, b in zip(sel(x[1], t[1].expand(11, 1)), alone(x[1], t[1].expand(11, 1)))
    )
    # the output layer is the three heads: d_mu 3, d_q 4, d_s 3
    assert [o.shape[-1] for o in out] == [3, 4, 3]


def test_a_field_with_zero_output_scale_starts_as_the_identity_and_still_learns():
    from geot2v.splat.deform import DeformField

    f = DeformField(4, 32, out_scale=0.0)
    x, t = torch.randn(20, 3), torch.rand(20, 1)
    out = f(x, t)
    assert all(torch.equal(o, torch.zeros_like(o)) for o in out)
    sum(o.square().sum() + o.sum() for o in out).backward()
    assert f.weights[-1].grad.abs().sum() > 0 and f.biases[-1].grad.abs().sum() > 0
    ref = DeformField(4, 32)  # the default law: nonzero offsets from the start
    assert float(torch.cat(ref(x, t), -1).detach().abs().mean()) > 1e-3


def test_the_folded_batched_mlp_equals_each_clips_own_mlp():
    """The two layouts of a packed field are one function: the batched one (CUDA's: biases folded
    into matmuls over zero-padded widths, a constant-one column carried through every layer) and the
    per-clip one (the CPU's, and CUDA's for ragged packs: addmm over each clip's real rows) give the
    same offsets and weight gradients in float64, the per-clip one zero offsets on padding rows;
    inside the folded layout the constant column is exactly 1 and the padding exactly 0 after every
    layer."""
    from geot2v.splat.deform import DeformField

    torch.manual_seed(0)
    f = DeformField(4, 32, batch=3, seeds=[1, 2, 3]).double()
    counts = [40, 7, 23]
    x, t = torch.randn(3, 40, 3, dtype=torch.float64), torch.rand(3, 1, 1, dtype=torch.float64)
    w = torch.randn(3, 40, 10, dtype=torch.float64)
    valid = (torch.arange(40)[None] < torch.tensor(counts)[:, None])[..., None]

    def run(batched):
        f.zero_grad()
        out = (
            f._mlp_folded(f.encode(x, t, folded=True))
            if batched
            else torch.cat(f(x, t, counts=counts), -1)
        )
        (out * w * valid).sum().backward()
        return out, [p.grad.clone() for p in f.parameters()]

    batched, g_batched = run(True)
    ragged, g_ragged = run(False)
    assert f.last_path == "per-clip"  # the CPU's layout
    assert torch.allclose(ragged * valid, batched * valid, atol=1e-12)
    assert torch.equal(ragged * ~valid, torch.zeros_like(ragged))
    assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(g_ragged, g_batched))
    mats = f._folded(torch.float64)
    # 84 + 1 -> 88, 32 + 1 -> 40
    assert f.encoded_dim == 88 and [m.shape[2] for m in mats] == [40] * 4 + [16]
    h = xa = f.encode(x, t, folded=True)
    for i, m in enumerate(mats[:-1]):
        h = torch.relu(torch.bmm(h, m))
        assert torch.equal(h[..., 32], torch.ones_like(h[..., 32])) and not h[..., 33:].any()
        if i == f.skip:
            h = torch.cat([xa, h], -1)
    # a pack that lost a clip (the trainer swaps in its survivors' parameters): still one function
    keep = [0, 2]
    with torch.no_grad():
        for ps in (f.weights, f.biases):
            for i in range(len(ps)):
                ps[i] = torch.nn.Parameter(ps[i][keep].clone())
    f.batch = len(keep)
    folded = f._mlp_folded(f.encode(x[keep], t[keep], folded=True))
    assert torch.allclose(folded, torch.cat(f(x[keep], t[keep]), -1), atol=1e-12)
    assert torch.allclose(folded, batched[keep], atol=1e-12)


def test_the_per_clip_mlp_is_chosen_where_it_is_the_cheaper(monkeypatch):
    """The per-clip layout is taken where it is the cheaper: always on the CPU; on CUDA when the
    padding's arithmetic outweighs its extra launches, by padding rows per clip against the measured
    break-even of the matmul precision (bf16 tolerates the most padding, fp32 the least)."""
    from geot2v.splat.deform import DeformField

    f = DeformField(2, 8, batch=2)
    # a pack of 16 copies that drifted apart: 4,688 padding rows per clip
    near = [30_000] + [25_000] * 15
    far = [90_000] + [20_000] * 4  # clips of unequal size: 56,000 per clip
    assert not f.per_clip([25_000] * 16, 25_000, "cuda")  # no padding: batched
    assert f.per_clip([10], 20, "cuda")  # one clip: addmm, the bias in cuBLAS's epilogue
    assert all(f.per_clip(c, max(c), "cpu") for c in (near, [40, 40, 38], [10]))  # the CPU: always
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        assert f.per_clip(near, 30_000, "cuda")  # fp32: 3,000 rows per clip
        torch.backends.cuda.matmul.allow_tf32 = True
        # TF32: 15,000
        assert not f.per_clip(near, 30_000, "cuda") and f.per_clip(far, 90_000, "cuda")
        monkeypatch.setattr(torch, "is_autocast_enabled", lambda *a: True)
        monkeypatch.setattr(torch, "get_autocast_dtype", lambda *a: torch.bfloat16)
        # bf16: 48,000
        assert not f.per_clip(near, 30_000, "cuda") and f.per_clip(far, 90_000, "cuda")
        # 32,000 per clip: batched in bf16 only
        assert not f.per_clip([60_000] + [20_000] * 4, 60_000, "cuda")
        torch.backends.cuda.matmul.allow_tf32 = False
        monkeypatch.setattr(torch, "is_autocast_enabled", lambda *a: False)
        assert f.per_clip([60_000] + [20_000] * 4, 60_000, "cuda")
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was


def test_the_benchmarked_mlp_layouts_are_the_trainers_field():
    """``bench_gpu_components.py`` times the packed MLP in its earlier batched layout (baddbmm),
    clip by clip and with bias + ReLU fused into the matmul (its own autograd function); a timing
    means something only if the function is the field's: the same outputs and weight gradients as
    the batched path, in float64."""
    import importlib.util

    from geot2v.splat.deform import DeformField

    path = Path(__file__).parents[3] / "benchmarks" / "bench_gpu_components.py"
    spec = importlib.util.spec_from_file_location("bench_gpu_components", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    torch.manual_seed(0)
    f = DeformField(4, 32, batch=2, seeds=[1, 2]).double()
    xyz, tau = torch.randn(2, 30, 3, dtype=torch.float64), torch.rand(2, 1, 1, dtype=torch.float64)
    w = torch.randn(2, 30, 10, dtype=torch.float64)

    def run(layout):
        f.zero_grad()
        # the trainer's batched path (on CUDA f(...) takes it for a pack without padding)
        if layout == "bmm":
            out = f._mlp_folded(f.encode(xyz, tau, folded=True))
        else:
            out = bench._mlp_variant(f, f.encode(xyz, tau), layout)
        (out * w).sum().backward()
        return out, [p.grad.clone() for p in f.parameters()]

    ref, g_ref = run("bmm")
    for layout in ("badd", "clip", "fused"):
        out, g = run(layout)
        assert torch.allclose(out, ref, atol=1e-12), layout
        assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(g, g_ref)), layout


def test_a_bf16_mlp_runs_in_bf16_throughout(monkeypatch):
    """Under bf16 autocast the field's MLP is the all-bf16 computation: the per-clip path (the
    CPU's) bit for bit, its skip concatenation [encoding, hidden] staying bf16 (autocast's cat would
    promote it to fp32: a 332-wide fp32 copy of every row, and of its gradient, for nothing); the
    folded batched path (CUDA's) in bf16 too, to bf16 rounding of the same function."""
    import torch

    from geot2v.splat.deform import DeformField

    f = DeformField(batch=2, seeds=[0, 1])
    xyz, tau = (
        torch.randn(2, 300, 3, generator=torch.Generator().manual_seed(0)),
        torch.full((2, 1, 1), 0.3),
    )
    cats, cat = [], torch.cat
    monkeypatch.setattr(torch, "cat", lambda ts, *a, **k: cats.append(cat(ts, *a, **k)) or cats[-1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = torch.cat(f(xyz, tau), -1)
        folded = f._mlp_folded(f.encode(xyz, tau, folded=True).bfloat16())
    skip = [c for c in cats if c.shape[-1] in (f.in_dim + f.width, f.encoded_dim + 264)]
    # 2 clips + 1
    assert (
        len(skip) == 3
        and all(c.dtype == torch.bfloat16 for c in skip)
        and folded.dtype == torch.bfloat16
    )
    x = f.encode(xyz, tau).bfloat16()
    for b in range(2):
        h = x[b]
        for i in range(f.depth):
            h = torch.relu(torch.addmm(f.biases[i][b].bfloat16(), h, f.weights[i][b].bfloat16()))
            if i == f.skip:
                h = cat([x[b], h], -1)
        assert torch.equal(
            out[b], torch.addmm(f.biases[-1][b].bfloat16(), h, f.weights[-1][b].bfloat16())
        )
    assert torch.allclose(folded.float(), out.float(), rtol=0.05, atol=0.02)
    # really bf16
    assert not torch.equal(folded.float(), f._mlp_folded(f.encode(xyz, tau, folded=True)))
