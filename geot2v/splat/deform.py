"""The DeformableGS deformation field (Yang et al. 2024), A6 settings, for one clip or a pack of
them.

An MLP of ``depth`` x ``width`` (A6: 8 x 256) with ReLU and the input concatenated again after
layer ``depth // 2`` (A6: skip at layer 4), fed with positional encodings of the canonical
position (10 frequencies, raw input included) and of normalised time tau = t / (T - 1)
(10 frequencies, raw input included). Three linear heads give (d_mu (3), d_q (4), d_s (3)); they
are stored as one (width x 10) layer, which is the same function as three separate heads.
The canonical positions are detached at the MLP input. Applied as
``mu = mu0 + d_mu``, ``q = normalize(q0) + d_q`` (renormalised by the renderer),
``s = exp(s0) + d_s``.

A field holds ``batch`` independent MLPs, one per clip of a pack: every layer is one stacked
weight (batch x fan_in x fan_out) applied with a batched matmul, so B clips cost the kernel
launches of one. A pack's Gaussians are padded to its largest clip; when the padding costs more
than the launches it saves (clips of unequal size; ``per_clip``) each clip's MLP runs over its own
rows only (``counts``), which costs B launches per layer instead of one but no arithmetic on padding
rows. Clip b's weights are initialised from its own seeded generator (nn.Linear's default law,
U(+-1/sqrt(fan_in)) for weights and biases; the output layer times ``out_scale``), so a clip's
initial field does not depend on which pack it is fitted in.

The batched path folds each layer's bias into its matmul: every layer's input carries a constant-one
column (the encoding's is appended by ``encode(..., folded=True)``; each hidden layer's output
regenerates it through a fixed unit column of the folded matrix, and ReLU(1) = 1), so one ``bmm`` is
the whole affine map and the bias gradient is a row of the weight gradient. Widths are padded with
zero columns to multiples of ``ALIGN`` elements (84 -> 88, 257 -> 264; 16-byte rows in bf16, which
cuBLAS's aligned kernels need). ``baddbmm`` had first copied the broadcast bias into its output and
reduced the bias gradient in a pass of its own, each over every row of every layer. The folded
matrices are assembled from the parameters by small concatenations per forward (``_folded``; no
index scatter, whose deterministic CUDA form sorts); parameters, checkpoints and the per-clip path
keep the plain (fan_in x fan_out) weights and (fan_out,) biases. A single clip on CUDA takes the
per-clip path (``addmm`` puts the bias in cuBLAS's epilogue), the CPU always does.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

HEAD_DIMS = (3, 4, 3)  # d_mu, d_q, d_s


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """[x, sin(2^k x), cos(2^k x) for k < n_freqs] along the last axis."""
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    xf = x[..., None, :] * freqs[:, None]
    return torch.cat([x, torch.sin(xf).flatten(-2), torch.cos(xf).flatten(-2)], -1)


class DeformField(nn.Module):
    """The deformation MLP of DeformableGS (A6), for one clip or a pack of B clips (stacked
    weights)."""

    def __init__(
        self,
        depth: int = 8,
        width: int = 256,
        xyz_freqs: int = 10,
        t_freqs: int = 10,
        batch: int = 1,
        seeds: list[int] | None = None,
        out_scale: float = 1.0,
    ):
        super().__init__()
        self.depth, self.width, self.batch = depth, width, batch
        self.xyz_freqs, self.t_freqs = xyz_freqs, t_freqs
        self.in_dim = 3 * (1 + 2 * xyz_freqs) + 1 * (1 + 2 * t_freqs)
        self.skip = depth // 2
        self.last_path = "batched"  # the layout of the last forward (the fit's log reports it)
        self.fan_in = [
            self.in_dim if i == 0 else width + (self.in_dim if i == self.skip + 1 else 0)
            for i in range(depth)
        ] + [width]
        fan_out = [width] * depth + [sum(HEAD_DIMS)]
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(batch, i, o)) for i, o in zip(self.fan_in, fan_out)]
        )
        self.biases = nn.ParameterList([nn.Parameter(torch.empty(batch, o)) for o in fan_out])
        self._build_fold(fan_out)
        self.reset_parameters(seeds, out_scale)

    ALIGN = 8  # folded widths are multiples of this many elements

    def _build_fold(self, fan_out: list[int]) -> None:
        """The folded layout (see the module docstring), per layer: the real widths of its input's
        segments (the encoding, a hidden output, or both at the skip), each followed in the folded
        input by its constant column and zero padding; and the folded matrix's extra columns
        (``_fold_cols<i>``: for a hidden layer the unit column that regenerates the next input's
        constant column, zeros elsewhere). Buffers, not state: they follow ``.to()`` and stay out
        of checkpoints."""
        up = lambda n: -(-n // self.ALIGN) * self.ALIGN  # noqa: E731
        self.encoded_dim = up(self.in_dim + 1)  # the width of encode(..., folded=True)
        self._fold_segs = []
        for i, fo in enumerate(fan_out):
            segs = (
                [self.in_dim]
                if i == 0
                else [self.in_dim, self.width]
                if i == self.skip + 1
                else [self.width]
            )
            rows, cols = (
                sum(up(n + 1) for n in segs),
                up(self.width + 1) if i < self.depth else up(fo),
            )
            extra = torch.zeros(1, rows, cols - fo)
            if i < self.depth:
                extra[0, segs[0], 0] = (
                    1.0  # the first segment's constant column -> output column `width`
                )
            self.register_buffer(f"_fold_cols{i}", extra, persistent=False)
            # (real width, zero rows after)
            self._fold_segs.append([(n, up(n + 1) - n - 1) for n in segs])
        self.register_buffer("_fold_zero", torch.zeros(1, 1, 1), persistent=False)
        pad = torch.zeros(self.encoded_dim - self.in_dim)
        pad[0] = 1.0
        self.register_buffer("_fold_pad", pad, persistent=False)

    @torch.no_grad()
    def reset_parameters(self, seeds: list[int] | None = None, out_scale: float = 1.0) -> None:
        """nn.Linear's default law per clip from its seed; the output layer (the heads) times
        ``out_scale``."""
        seeds = list(seeds) if seeds is not None else [None] * self.batch
        for b, seed in enumerate(seeds):
            g = torch.Generator().manual_seed(seed) if seed is not None else None
            for w, bias, fan_in in zip(self.weights, self.biases, self.fan_in):
                bound = 1 / math.sqrt(fan_in)
                w[b].copy_(torch.rand(w.shape[1:], generator=g).mul_(2 * bound).sub_(bound))
                bias[b].copy_(torch.rand(bias.shape[1:], generator=g).mul_(2 * bound).sub_(bound))
        if out_scale != 1.0:
            self.weights[-1].mul_(out_scale)
            self.biases[-1].mul_(out_scale)

    @property
    def heads(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The output layer's (weight, bias): columns 0-2 d_mu, 3-6 d_q, 7-9 d_s."""
        return self.weights[-1], self.biases[-1]

    # When each clip's MLP runs over its own rows (B launches per layer) instead of one batched
    # matmul over the padded tensor. On the CPU always: launches are cheap there, no arithmetic goes
    # to padding, and the folded layout's padded widths cost more than they save (2 x 20k rows
    # forward + backward on the project's CPU: per clip 0.98-1.15 s, folded 1.25-1.65 s, the earlier
    # baddbmm 1.31-1.40 s). On CUDA the per-clip path costs launches (and small, less efficient
    # GEMMs), the batched one arithmetic on padding: padding rows per clip above which the per-clip
    # path is the cheaper, by matmul precision. From bench_gpu_components, H100, a pack of 16 x 25k
    # Gaussians, batched vs per clip (2026-12-14): fp32 41.8 vs 46.6 ms, TF32 20.8 vs 33.0, bf16
    # 13.9 vs 40.5, i.e. 25k x (per clip / batched - 1).
    CUDA_PAD_ROWS_PER_CLIP = {"fp32": 3_000, "tf32": 15_000, "bf16": 48_000}

    def forward(self, xyz: torch.Tensor, tau: torch.Tensor, counts: list[int] | None = None):
        """``xyz`` (B, N, 3) and ``tau`` (B, N, 1) or (B, 1, 1); a single clip may pass (N, 3), (N,
        1). ``counts``: each clip's real rows (the rest is padding); where the per-clip path runs
        (``per_clip``), offsets of padding rows are 0."""
        single = xyz.ndim == 2
        if single:
            xyz, tau = xyz[None], tau[None]
        B, N = xyz.shape[:2]
        counts = [N] * B if counts is None else counts
        self.last_path = "per-clip" if self.per_clip(counts, N, xyz.device) else "batched"
        x = self.encode(xyz, tau, folded=self.last_path == "batched")
        dev = x.device.type
        if torch.is_autocast_enabled(dev):
            # the encoding in the autocast dtype up front: every matmul would cast it so anyway, and
            # the skip concatenation [x, h] would otherwise promote to fp32 (a 332-wide fp32 copy of
            # every row, cast back for the next layer, and the same again for its gradient); the
            # values are unchanged
            x = x.to(torch.get_autocast_dtype(dev))
        if self.last_path == "per-clip":
            outs = [
                self._mlp(x[b, :n], w, bias)
                for b, (n, (w, bias)) in enumerate(zip(counts, self._per_clip()))
            ]
            outs = [
                o if n == N else torch.nn.functional.pad(o, (0, 0, 0, N - n))
                for o, n in zip(outs, counts)
            ]
            out = outs[0][None] if B == 1 else torch.stack(outs)
        else:
            out = self._mlp_folded(x)
        d_xyz, d_rot, d_scale = out.split(HEAD_DIMS, -1)
        return (d_xyz[0], d_rot[0], d_scale[0]) if single else (d_xyz, d_rot, d_scale)

    def per_clip(self, counts: list[int], n_rows: int, device: torch.device | str) -> bool:
        """Whether a pack padded to ``n_rows`` with real rows ``counts`` runs each clip's MLP over
        its own rows (the precision is read from the current autocast and TF32 settings)."""
        B, padding = len(counts), len(counts) * n_rows - sum(counts)
        dev = torch.device(device).type
        # one clip: addmm, with the bias in cuBLAS's epilogue, is the batched path
        if dev != "cuda" or B == 1:
            return True
        if padding <= 0:
            return False
        if torch.is_autocast_enabled(dev) and torch.get_autocast_dtype(dev) in (
            torch.bfloat16,
            torch.float16,
        ):
            precision = "bf16"
        else:
            precision = "tf32" if torch.backends.cuda.matmul.allow_tf32 else "fp32"
        return padding > B * self.CUDA_PAD_ROWS_PER_CLIP[precision]

    def encode(self, xyz: torch.Tensor, tau: torch.Tensor, folded: bool = False) -> torch.Tensor:
        """The MLP's input for (B, N, 3) positions (detached) and (B, N | 1, 1) times: (B, N,
        in_dim); ``folded``: followed by the constant-one column and zero padding, (B, N,
        encoded_dim)."""
        tau = tau.expand(xyz.shape[:-1] + (1,))
        parts = [
            positional_encoding(xyz.detach(), self.xyz_freqs),
            positional_encoding(tau, self.t_freqs),
        ]
        if folded:
            # [1, 0, 0, 0]: the constant column and the zero padding
            pad = self._fold_pad.to(xyz.dtype)
            parts.append(pad.expand(xyz.shape[:-1] + pad.shape))
        return torch.cat(parts, -1)

    def _folded(self, dtype: torch.dtype) -> list[torch.Tensor]:
        """Every layer's folded (B, rows, cols) matrix in ``dtype``: rows [W_seg; b or 0; 0...] per
        input segment, then the extra columns; two concatenations and a cast per layer, all of them
        small (the zeros are broadcast views), and their gradients views of the matrices'
        gradients."""
        mats = []
        for i, segs in enumerate(self._fold_segs):
            w, b = self.weights[i], self.biases[i]
            zero = self._fold_zero.expand(w.shape[0], -1, w.shape[2])
            parts, start = [], 0
            for k, (n, pad) in enumerate(segs):
                parts += [w[:, start : start + n], b[:, None] if k == 0 else zero]
                parts += [zero.expand(-1, pad, -1)] if pad else []
                start += n
            extra = getattr(self, f"_fold_cols{i}").expand(w.shape[0], -1, -1)
            mats.append(torch.cat([torch.cat(parts, 1), extra], 2).to(dtype))
        return mats

    def _mlp_folded(self, x: torch.Tensor) -> torch.Tensor:
        """All clips' MLPs over (B, N, encoded_dim) inputs (``encode(..., folded=True)``): one
        batched matmul and one ReLU per layer, biases folded in; (B, N, 10)."""
        mats = self._folded(x.dtype)
        h = x
        for i in range(self.depth):
            h = torch.relu(torch.bmm(h, mats[i]))
            if i == self.skip:
                h = torch.cat([x, h], -1)
        return torch.bmm(h, mats[self.depth])[..., : sum(HEAD_DIMS)]

    def _per_clip(self) -> list[tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]]:
        """Each clip's (weights, biases), views of the stacked parameters: ``squeeze`` for one clip,
        ``unbind`` for several, whose backward is a view or one stack per parameter. Indexing clip b
        instead would give every clip's gradient a zero-filled copy of the whole stacked parameter
        in the backward pass (two kernels per clip and parameter, and B - 1 additions of those
        copies)."""
        if self.weights[0].shape[0] == 1:
            return [
                (
                    tuple(w.squeeze(0) for w in self.weights),
                    tuple(b.squeeze(0) for b in self.biases),
                )
            ]
        return list(
            zip(zip(*(w.unbind(0) for w in self.weights)), zip(*(b.unbind(0) for b in self.biases)))
        )

    def _mlp(self, x: torch.Tensor, weights, biases) -> torch.Tensor:
        """One clip's MLP over its (n, in_dim) rows, given its weights and biases
        (:meth:`_per_clip`; the per-clip path: ``addmm`` puts the bias in cuBLAS's epilogue)."""
        h = x
        for i in range(self.depth):
            h = torch.relu(torch.addmm(biases[i], h, weights[i]))
            if i == self.skip:
                h = torch.cat([x, h], -1)
        return torch.addmm(biases[self.depth], h, weights[self.depth])

    def offsets(self, xyz: torch.Tensor, tau, chunk: int = 1 << 20):
        """One clip's offsets (a single-clip field) for (N, 3) canonical positions at time ``tau``:
        one float for every row, or a tensor of one time per row ((N,) or (N, 1)); ``chunk`` rows
        per call."""
        if self.batch != 1:
            raise ValueError(
                f"offsets() is for a single-clip field; this "
                f"one packs {self.batch} clips (select(b))"
            )
        if isinstance(tau, torch.Tensor):
            t = tau.to(device=xyz.device, dtype=xyz.dtype).reshape(len(xyz), 1)
        else:
            t = torch.full((len(xyz), 1), float(tau), device=xyz.device, dtype=xyz.dtype)
        if len(xyz) <= chunk:
            return self(xyz, t)
        parts = [self(xyz[i : i + chunk], t[i : i + chunk]) for i in range(0, len(xyz), chunk)]
        return tuple(torch.cat(p) for p in zip(*parts))

    def select(self, b: int) -> DeformField:
        """Clip ``b``'s MLP as a single-clip field (a detached copy)."""
        one = DeformField(self.depth, self.width, self.xyz_freqs, self.t_freqs, batch=1, seeds=[0])
        with torch.no_grad():
            for dst, src in zip(
                list(one.weights) + list(one.biases), list(self.weights) + list(self.biases)
            ):
                dst.copy_(src[b : b + 1])
        return one.to(self.weights[0].device)


def deformed(params: dict, d_xyz, d_rot, d_scale):
    """Apply offsets to the canonical Gaussians (DeformableGS additive conventions)."""
    q0 = params["quats"] / params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return params["means"] + d_xyz, q0 + d_rot, torch.exp(params["scales"]) + d_scale


def deformation_energy(
    field: DeformField,
    means: torch.Tensor,
    n_times: int = 16,
    max_gaussians: int = 50_000,
    chunk: int = 32_768,
    seed: int = 0,
) -> float:
    """E_deform = mean over tau in linspace(0,1,16) and <= 50k Gaussians of ||d_mu||_2 (Sec. 4.5,
    A6)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    idx = torch.randperm(len(means), generator=g)[:max_gaussians].to(means.device)
    x = means[idx].detach()
    total, count = torch.zeros((), dtype=torch.float64, device=x.device), 0
    with torch.no_grad():
        for tau in torch.linspace(0, 1, n_times).tolist():
            for i in range(0, len(x), chunk):
                d, _, _ = field.offsets(x[i : i + chunk], tau)
                total += d.norm(dim=-1).sum().double()  # on the device: one host sync, at the end
                count += len(d)
    return float(total) / count if count else math.nan
