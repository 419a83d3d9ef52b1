"""DeformableGS trainer (Yang et al. 2024) with the paper's fixed settings (Table A6), for one clip
or a pack of clips fitted together on one device.

All settings are fields of :class:`TrainConfig`; presets change them with ``dataclasses.replace``.
Optimizer state lives in the trainer, never in the config.

Packing (``Trainer.fit_pack``): B clips' Gaussians live in padded (B, N, ...) parameters, their
deformation MLPs in one stacked field (batched matmuls) and their renders in one rasterizer call, so
a training iteration of B clips costs about the kernel launches of one; the loop was measured
host-bound (benchmarks/RESULTS.md). Every per-clip quantity stays per clip: its camera order, its
densification, its Adam moments (Adam is elementwise, so one optimizer over stacked tensors is B
independent ones), its split noise generator and its failure. A clip's fit therefore does not depend
on the pack it ran in, up to floating-point reduction order (``tests/geot2v/splat/test_train.py``).
A single fit is a pack of one: there is one training loop.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from geot2v.config import RESULT, Later
from geot2v.errors import StageFailed
from geot2v.metrics.image import gaussian_window, mean_ssim
from geot2v.splat import raster_cpu
from geot2v.splat.adam import adam
from geot2v.splat.deform import DeformField, deformed
from geot2v.splat.gaussians import PARAM_NAMES, init_gaussians, scene_extent
from geot2v.splat.graphs import GraphCache
from geot2v.splat.isect import Capacity
from geot2v.splat.raster_torch import quat_to_rotmat
from geot2v.splat.render import probe_grad, render_pack

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """DeformableGS training settings (A6): schedule, learning rates, densification, deformation,
    precision."""

    iterations: int = 10_000  # A6: 10,000 iterations
    warmup: int = 3_000  # A6: zero deformation for the first 3,000 iterations
    sh_degree: int = 3  # A6: spherical-harmonic degree 3
    sh_increase_every: int = 1_000  # 3DGS: one SH band more every 1,000 iterations
    position_lr_init: float = 1.6e-4  # A6
    position_lr_final: float = 1.6e-6  # A6
    position_lr_delay_mult: float = 0.01  # A6 (inactive with delay_steps 0, as in the reference)
    position_lr_delay_steps: int = 0
    position_lr_max_steps: int = 30_000  # reference default
    deform_lr_max_steps: int = 40_000  # reference default
    spatial_lr_scale: float = 5.0  # A6: spatial scale 5 on xyz and on the initial deformation lr
    feature_lr: float = 2.5e-3  # A6: feature DC
    feature_rest_lr: float = 1.25e-4  # A6: feature rest (= DC / 20)
    opacity_lr: float = 5e-2  # A6
    scaling_lr: float = (
        1e-3  # A6; the reference trainer multiplies it by spatial_lr_scale too (5e-3 in effect)
    )
    scaling_lr_spatial: bool = True  # follow the reference there (gaussian_model.training_setup)
    rotation_lr: float = 1e-3  # A6
    adam_eps: float = 1e-15  # A6
    lambda_dssim: float = 0.2  # A6: (1 - 0.2) L1 + 0.2 (1 - SSIM)
    densify_from: int = 500  # A6: after iteration 500
    densify_every: int = 100  # A6: every 100 iterations
    densify_until: int = 15_000  # A6: statistics while iteration < 15,000
    densify_grad_threshold: float = 7e-4  # A6
    percent_dense: float = 0.01  # A6
    opacity_reset_every: int = 3_000  # A6
    min_opacity: float = 0.005  # 3DGS prune threshold
    # 3DGS prunes Gaussians wider than 20 px on screen after the first reset, but its densification
    # zeroes the max-radius statistic before the prune reads it, so in the reference trainer this
    # prune never fires (and its published results depend on that:
    # graphdeco-inria/gaussian-splatting#123, #544). Enabled here it prunes the whole scene at the
    # first densification after the deformation starts, while the field's scale offsets briefly
    # spike after the opacity reset (benchmarks/RESULTS.md). None = the reference.
    max_screen_size: float | None = None
    max_gaussians: int = 2_000_000  # safety bound: densification pauses beyond it
    min_gaussians: int = (
        16  # a fit pruned below max(this, collapse_fraction x init) has collapsed: it fails
    )
    collapse_fraction: float = 0.01
    deform_depth: int = 8  # A6: 8 layers
    deform_width: int = 256  # A6: 256 wide
    xyz_freqs: int = 10  # A6: positional encoding, 10 frequencies
    t_freqs: int = 10  # A6
    # the output layer's initial weights and biases times this: 1 is nn.Linear's default law (the
    # reference's); its offsets (~0.04-0.07 in a scene of median depth 1, d_s added to the activated
    # scales) blur every Gaussian when the deformation starts, which A6's 7,000 deformation
    # iterations undo and a short CPU schedule does not (0: the field starts as the identity)
    deform_out_scale: float = 1.0
    deform: bool = True  # False: a direct static 3DGS fit (A5-figure baseline)
    rasterizer: str = "torch"  # torch | cpu | gsplat (geot2v.splat.render.BACKENDS)
    seed: int = 0
    deterministic: bool = (
        True  # torch deterministic algorithms during the fit (CPU: bit-identical reruns)
    )
    tf32: bool = (
        False  # TF32 matmuls for the deformation MLP on CUDA (measured before enabling by default)
    )
    # the deformation MLP under bf16 autocast during the fit (matmuls and activations in bf16,
    # weights, Adam and offsets fp32; the fitted field is evaluated in fp32 afterwards): halves the
    # MLP's activation traffic, which bounds packed fits (H100, pack of 16, with TF32: 29.4 -> 22.8
    # ms per deformation iteration, benchmarks/RESULTS.md)
    bf16: bool = False
    # on CUDA, each iteration's forward and backward (deformed Gaussians, render, loss) replayed as
    # one CUDA graph (geot2v.splat.graphs), with the fixed-capacity tile lists below whatever
    # fixed_isect says: one clip alone is bound by the host's cost per operation
    # (benchmarks/RESULTS.md 2026-12-17: H200, the anchor clip's fit 71.8 -> 38.8 s); off by default
    # until the GPU tests have held it to the eager fit
    cuda_graphs: bool = False
    # gsplat's tile lists in buffers of a fixed capacity (geot2v.splat.isect), checked after each
    # render (one scalar read-back, after the render instead of inside it) and drawn again where the
    # capacity was short: with cuda_graphs the whole forward and backward (deformation, render,
    # loss) is one captured graph
    fixed_isect: bool = False

    # every field's role in config hashes (geot2v.config): the last five came after results were
    # cached
    HASHED: ClassVar[dict] = {
        **dict.fromkeys(
            (
                "iterations",
                "warmup",
                "sh_degree",
                "sh_increase_every",
                "position_lr_init",
                "position_lr_final",
                "position_lr_delay_mult",
                "position_lr_delay_steps",
                "position_lr_max_steps",
                "deform_lr_max_steps",
                "spatial_lr_scale",
                "feature_lr",
                "feature_rest_lr",
                "opacity_lr",
                "scaling_lr",
                "scaling_lr_spatial",
                "rotation_lr",
                "adam_eps",
                "lambda_dssim",
                "densify_from",
                "densify_every",
                "densify_until",
                "densify_grad_threshold",
                "percent_dense",
                "opacity_reset_every",
                "min_opacity",
                "max_screen_size",
                "max_gaussians",
                "min_gaussians",
                "collapse_fraction",
                "deform_depth",
                "deform_width",
                "xyz_freqs",
                "t_freqs",
                "deform",
                "rasterizer",
                "seed",
                "deterministic",
                "tf32",
            ),
            RESULT,
        ),
        "deform_out_scale": Later(1.0),
        "bf16": Later(False),
        # the graphed step and the fixed-capacity tile lists compute the eager fit's operations
        # (held to it bit for bit on the CPU stand-in, to float rounding on CUDA); hashed when on,
        # so that a validation of the eager fit does not vouch for them before their GPU tests have
        # passed
        "cuda_graphs": Later(False),
        "fixed_isect": Later(False),
    }


def _set_deterministic(mode: bool, warn_only: bool, fill: bool | None = None) -> None:
    """``torch.use_deterministic_algorithms`` without its import of ``torch._inductor`` (to set that
    compiler's flag too; 1.5-3 s in every fresh worker process on the CPU, and the fit compiles
    nothing). Falls back to the public call where this torch lacks the setter. ``fill``: whether
    deterministic mode also fills every new tensor's memory with NaN (torch's default; a check for
    reads of uninitialised memory, which no operation of the fit makes, that costs a CPU fit about a
    tenth of its rasterizer time)."""
    setter = getattr(torch._C, "_set_deterministic_algorithms", None)
    if setter is None:
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        setter(mode, warn_only=warn_only)
    fill_setter = getattr(torch._C, "_set_deterministic_fill_uninitialized_memory", None)
    if fill is not None and fill_setter is not None:
        fill_setter(fill)


def expon_lr(
    step: int,
    lr_init: float,
    lr_final: float,
    max_steps: int,
    delay_mult: float = 1.0,
    delay_steps: int = 0,
) -> float:
    """Log-linear decay from ``lr_init`` to ``lr_final`` over ``max_steps`` (3DGS schedule)."""
    if lr_init == lr_final == 0:
        return 0.0
    if delay_steps > 0:
        delay = delay_mult + (1 - delay_mult) * math.sin(
            0.5 * math.pi * min(max(step / delay_steps, 0), 1)
        )
    else:
        delay = 1.0
    t = min(max(step / max_steps, 0.0), 1.0)
    return delay * math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


@dataclass
class FitJob:
    """One clip's inputs to a fit: uint8 frames (T, H, W, 3), cameras, initial points."""

    frames: np.ndarray
    K: np.ndarray
    T_w2c: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    train_idx: list[int] | None = None


@dataclass
class GaussianFit:
    """A trained fit: Gaussian parameters, the deformation field, its config, history and
    timings."""

    params: dict
    field: DeformField | None
    config: TrainConfig
    n_frames: int
    deform_active: bool
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    train_frames: list = field(default_factory=list)

    def tau(self, t: int) -> float:
        """The normalised time of frame ``t`` (0 to 1 over the clip)."""
        return t / max(self.n_frames - 1, 1)

    def offsets(self, tau: float):
        """The deformation offsets (position, rotation, scale) of every Gaussian at time ``tau``
        (zeros without deformation)."""
        n = len(self.params["means"])
        if not self.deform_active or self.field is None:
            z = torch.zeros(n, 3, device=self.params["means"].device)
            return z, torch.zeros(n, 4, device=z.device), z.clone()
        return self.field.offsets(self.params["means"], tau)

    def offsets_at(self, taus: list[float], rows: int = 1 << 18):
        """The offsets at every time of ``taus`` at once, each (T, N, k): the T x N (position, time)
        rows go through the field ``rows`` at a time (a few calls instead of T); equal to stacking
        :meth:`offsets` per time up to float rounding."""
        if not self.deform_active or self.field is None:
            return tuple(torch.stack(c) for c in zip(*(self.offsets(t) for t in taus)))
        x = self.params["means"].detach()
        tau = torch.tensor(list(taus), dtype=x.dtype, device=x.device).repeat_interleave(len(x))
        with torch.no_grad():
            d = self.field.offsets(x.repeat(len(taus), 1), tau, chunk=rows)
        return tuple(o.reshape(len(taus), len(x), -1) for o in d)

    def state_dict(self) -> dict:
        """Parameters and field weights on the CPU, as the fit cache stores them."""
        sd = {f"gauss.{k}": v.detach().cpu() for k, v in self.params.items()}
        if self.field is not None:
            sd |= {f"field.{k}": v.detach().cpu() for k, v in self.field.state_dict().items()}
        return sd


# what a padding row holds: opacity 0 after the sigmoid (gsplat culls it in its projection, so it is
# neither drawn nor given a gradient, and Adam leaves a zero-gradient row where it is)
_PAD = {"means": 0.0, "quats": 0.0, "scales": 0.0, "opacities": -1e4, "sh0": 0.0, "shN": 0.0}


def _padded(name: str, rows: list[torch.Tensor], fill: float | None = None) -> torch.Tensor:
    """Stack per-clip (n_b, ...) tensors into (B, max n_b, ...), padding rows filled for
    ``name``."""
    n = max(len(r) for r in rows)
    out = rows[0].new_full((len(rows), n) + rows[0].shape[1:], _PAD[name] if fill is None else fill)
    if name == "quats" and fill is None:
        out[..., 0] = 1.0
    for b, r in enumerate(rows):
        out[b, : len(r)] = r
    return out


class _Pack:
    """B clips' Gaussians as padded (B, N, ...) parameters under one Adam optimizer (six groups)."""

    def __init__(self, clips: list[dict], cfg: TrainConfig):
        self.counts = [len(c["means"]) for c in clips]
        self.params = {
            k: torch.nn.Parameter(_padded(k, [c[k] for c in clips])) for k in PARAM_NAMES
        }
        c = cfg
        lrs = {
            "means": c.position_lr_init * c.spatial_lr_scale,
            "sh0": c.feature_lr,
            "shN": c.feature_rest_lr,
            "opacities": c.opacity_lr,
            "scales": c.scaling_lr * (c.spatial_lr_scale if c.scaling_lr_spatial else 1.0),
            "quats": c.rotation_lr,
        }
        self.opt = adam(
            [{"params": [self.params[k]], "lr": lrs[k], "name": k} for k in PARAM_NAMES],
            lr=0.0,
            eps=c.adam_eps,
            device=self.params["means"].device,
        )

    def group(self, name: str) -> dict:
        return next(g for g in self.opt.param_groups if g["name"] == name)

    def clip(self, b: int) -> tuple[dict, dict]:
        """Clip ``b``'s parameters and Adam moments (exp_avg, exp_avg_sq) as (n_b, ...) views."""
        n = self.counts[b]
        p = {k: v.detach()[b, :n] for k, v in self.params.items()}
        m = {}
        for k, v in self.params.items():
            st = self.opt.state.get(v)
            m[k] = (st["exp_avg"][b, :n], st["exp_avg_sq"][b, :n]) if st else None
        return p, m

    def relayout(self, clips: list[tuple[dict, dict]]) -> None:
        """New parameters from per-clip (params, moments): the optimizer keeps each row's moments
        and step count; the new tensors carry no gradient, so this iteration's Gaussian step is
        skipped, as in the reference trainer (its densification always replaces the parameters)."""
        self.counts = [len(p["means"]) for p, _ in clips]
        for k in PARAM_NAMES:

            def moments(j, _old, k=k):
                return _padded(
                    k,
                    [m[k][j] if m[k] is not None else torch.zeros_like(p[k]) for p, m in clips],
                    fill=0.0,
                )

            self.params[k] = _swap(
                self.opt, self.group(k), 0, _padded(k, [p[k] for p, _ in clips]), moments
            )

    def reset_opacities(self, cap: float) -> None:
        """3DGS's opacity reset: every opacity capped at ``cap``, its Adam moments restarted from
        zero."""
        old = self.params["opacities"].detach()
        capped = torch.minimum(old, torch.logit(torch.tensor(cap, device=old.device)))
        self.params["opacities"] = _swap(
            self.opt, self.group("opacities"), 0, capped, lambda _j, v: v.zero_()
        )


def _swap(opt, group: dict, i: int, new: torch.Tensor, moments) -> torch.nn.Parameter:
    """Put ``new`` as a fresh parameter in place of ``group``'s i-th one; its Adam moments (j = 0:
    exp_avg, 1: exp_avg_sq) become ``moments(j, old_moment)``, its step count stays. The one home of
    optimizer surgery: densification, the opacity reset and dropping a clip from a pack."""
    p = torch.nn.Parameter(new)
    state = opt.state.pop(group["params"][i], None)
    if state is not None:
        for j, name in enumerate(("exp_avg", "exp_avg_sq")):
            state[name] = moments(j, state[name])
        opt.state[p] = state
    group["params"][i] = p
    return p


def _select_rows(opt, keep: torch.Tensor) -> list:
    """Keep rows ``keep`` (batch dim 0) of every parameter of ``opt`` and of its Adam moments; the
    new parameters in the optimizer's order."""
    return [
        _swap(opt, g, i, old.detach()[keep], lambda _j, v: v[keep])
        for g in opt.param_groups
        for i, old in enumerate(g["params"])
    ]


def densify_and_prune(
    p: dict,
    m: dict,
    grads: torch.Tensor,
    max_radii: torch.Tensor | None,
    extent: float,
    cfg: TrainConfig,
    prune_big: bool,
    gen: torch.Generator | None,
) -> tuple[dict, dict]:
    """One clip's 3DGS densification (clone small / split large Gaussians whose mean screen-space
    gradient is >= the threshold) and pruning (low opacity; after the first reset, world-size
    giants), on its parameters ``p`` and Adam moments ``m`` (new rows start from zero moments)."""
    c = cfg
    scales = torch.exp(p["scales"])
    big = scales.max(1).values > c.percent_dense * extent
    hot = grads >= c.densify_grad_threshold
    n0 = len(grads)
    n_new = 0
    prune_split = torch.zeros(n0, dtype=torch.bool, device=grads.device)
    if n0 < c.max_gaussians:
        clone, split = hot & ~big, hot & big
        new = {k: [p[k][clone]] for k in PARAM_NAMES}
        if split.any():  # two samples from each large Gaussian, scales shrunk by 1 / (0.8 * 2)
            s = scales[split].repeat(2, 1)
            samples = torch.randn(s.shape, generator=gen, device=s.device) * s
            R = quat_to_rotmat(p["quats"][split]).repeat(2, 1, 1)
            new["means"].append((R @ samples[..., None])[..., 0] + p["means"][split].repeat(2, 1))
            new["scales"].append(torch.log(s / 1.6))
            for k in ("quats", "opacities", "sh0", "shN"):
                v = p[k][split]
                new[k].append(v.repeat((2,) + (1,) * (v.ndim - 1)))
        n_new = int(clone.sum() + 2 * split.sum())
        if n_new:
            p = {k: torch.cat([p[k]] + new[k]) for k in PARAM_NAMES}
            m = {
                k: None
                if m[k] is None
                else tuple(torch.cat([v, v.new_zeros((n_new,) + v.shape[1:])]) for v in m[k])
                for k in PARAM_NAMES
            }
            prune_split = torch.cat(
                [split, torch.zeros(n_new, dtype=torch.bool, device=split.device)]
            )
        else:
            prune_split = split
    prune = prune_split | (torch.sigmoid(p["opacities"]) < c.min_opacity)
    if prune_big:
        if c.max_screen_size and max_radii is not None:
            prune |= torch.cat([max_radii, max_radii.new_zeros(n_new)]) > c.max_screen_size
        prune |= torch.exp(p["scales"]).max(1).values > 0.1 * extent
    keep = ~prune
    p = {k: v[keep] for k, v in p.items()}
    m = {k: None if v is None else (v[0][keep], v[1][keep]) for k, v in m.items()}
    return p, m


def photometric_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    window: torch.Tensor,
    lambda_dssim: float,
    compiled: bool = False,
):
    """The fit's loss per image of (B, H, W, 3) renders and targets, A6: (1 - lambda) L1 + lambda (1
    - SSIM), with SSIM over the images' NCHW views (:func:`~geot2v.metrics.image.mean_ssim`, its
    gradient in closed form). ``compiled``: the same expressions in the CPU rasterizer's compiled
    loops (:func:`geot2v.splat.raster_cpu.photometric_loss`; equal to float rounding). Returns the
    (B,) losses and their L1 terms."""
    if compiled:
        return raster_cpu.photometric_loss(pred, gt, window, lambda_dssim)
    l1 = (pred - gt).abs().mean((1, 2, 3))
    ssim = mean_ssim(pred.permute(0, 3, 1, 2), gt.permute(0, 3, 1, 2), window)
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - ssim), l1


def _camera_sequence(train_idx: list[int], iterations: int, seed: int) -> np.ndarray:
    """The frame of each iteration: the reference's random pick without replacement, epoch by
    epoch."""
    rng = np.random.default_rng(seed)
    seq, stack = [], []
    for _ in range(iterations):
        if not stack:
            stack = list(rng.permutation(train_idx))
        seq.append(int(stack.pop()))
    return np.asarray(seq, dtype=np.int64)


def _step_graph(cfg: TrainConfig, device_type: str) -> GraphCache | None:
    """The fit's CUDA-graph capture where ``cuda_graphs`` applies (on CUDA): the step, its deformed
    Gaussians, render and loss, forward and backward."""
    return GraphCache() if cfg.cuda_graphs and device_type == "cuda" else None


class Trainer:
    """Fits Gaussians (+ deformation field) to frames along fixed cameras, one clip or a pack."""

    def __init__(self, cfg: TrainConfig, device: str = "cpu"):
        self.cfg = cfg
        self.device = device

    def fit(
        self,
        frames: np.ndarray,
        K: np.ndarray,
        T_w2c: np.ndarray,
        points: np.ndarray,
        colors: np.ndarray,
        train_idx: list[int] | None = None,
        progress=None,
    ) -> GaussianFit:
        """Fit one clip (a pack of one); raises :class:`StageFailed` when the fit fails. With
        ``deterministic`` the same seed gives bit-identical results on the CPU."""
        res = self.fit_pack([FitJob(frames, K, T_w2c, points, colors, train_idx)], progress)[0]
        if isinstance(res, Exception):
            raise res
        return res

    def fit_pack(
        self, jobs: list[FitJob], progress: Callable | None = None
    ) -> list[GaussianFit | StageFailed]:
        """Fit several clips together (same frame size); one result per job: its fit, or the
        :class:`StageFailed` that stopped it (the other clips go on)."""
        if not jobs:
            return []
        sizes = {j.frames.shape[1:3] for j in jobs}
        if len(sizes) > 1:
            raise ValueError(f"a pack needs one frame size, got {sorted(sizes)}")
        was = torch.are_deterministic_algorithms_enabled()
        was_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        get_fill = getattr(torch._C, "_get_deterministic_fill_uninitialized_memory", None)
        was_fill = get_fill() if get_fill is not None else None
        was_tf32 = torch.backends.cuda.matmul.allow_tf32
        _set_deterministic(self.cfg.deterministic, warn_only=True, fill=False)
        torch.backends.cuda.matmul.allow_tf32 = self.cfg.tf32
        try:
            return self._fit_pack(jobs, progress)
        finally:
            _set_deterministic(was, warn_only=was_warn, fill=was_fill)
            torch.backends.cuda.matmul.allow_tf32 = was_tf32

    def _fit_pack(self, jobs: list[FitJob], progress) -> list:
        run = _PackRun(jobs, self.cfg, self.device)
        for it in range(1, self.cfg.iterations + 1):
            if not run.slots:
                break
            run.step(it)
            if it % 100 == 0 or it == self.cfg.iterations:
                run.check(it, progress)
            if run.fail:
                run.drop_failed()
        return run.finish()


class Densifier:
    """A6's adaptive density control, per clip of a pack: the screen-space gradient statistics of
    every Gaussian accumulated while ``it < densify_until``; every ``densify_every`` iterations
    after ``densify_from`` each clip is cloned, split and pruned on its own statistics
    (``densify_and_prune``), and a clip pruned below its collapse floor is marked failed. The
    statistics are (B, N) tensors (masked arithmetic, no host sync per step)."""

    def __init__(self, cfg: TrainConfig, pack: _Pack, device):
        self.cfg, self.device = cfg, device
        self.reset(pack)

    def reset(self, pack: _Pack) -> None:
        """Zero statistics for the pack's current layout."""
        shape = pack.params["means"].shape[:2]
        self.stats = {
            k: torch.zeros(shape, device=self.device) for k in ("grad", "count", "max_radii")
        }

    def select(self, rows: torch.Tensor, n: int) -> None:
        """Keep the statistics of the pack rows ``rows`` (their first ``n`` Gaussians)."""
        self.stats = {k: v[rows, :n] for k, v in self.stats.items()}

    def observe(self, it: int, radii: torch.Tensor, screen_grad, W: int, H: int) -> None:
        """Accumulate one iteration's visibility and NDC-scaled screen gradient
        (``screen_grad()``)."""
        if it >= self.cfg.densify_until:
            return
        vis = radii > 0
        g2 = screen_grad()
        g_ndc = torch.stack([g2[..., 0] * W * 0.5, g2[..., 1] * H * 0.5], -1).norm(dim=-1)
        self.stats["grad"] += torch.where(vis, g_ndc, 0.0)
        self.stats["count"] += vis
        if self.cfg.max_screen_size:
            torch.maximum(
                self.stats["max_radii"], torch.where(vis, radii, 0.0), out=self.stats["max_radii"]
            )

    def due(self, it: int) -> bool:
        """Whether iteration ``it`` densifies."""
        c = self.cfg
        return c.densify_from < it < c.densify_until and it % c.densify_every == 0

    def densify(self, it: int, run: _PackRun) -> None:
        """Densify and prune every clip of ``run``'s pack; relayout the pack; note collapsed
        clips."""
        c, pack, clips = self.cfg, run.pack, []
        for b in range(len(run.slots)):
            n = pack.counts[b]
            grads = self.stats["grad"][b, :n] / self.stats["count"][b, :n].clamp_min(1)
            p, m = pack.clip(b)
            job = run.slots[b]
            p, m = densify_and_prune(
                p,
                m,
                grads,
                self.stats["max_radii"][b, :n],
                run.extents[job],
                c,
                it > c.opacity_reset_every,
                run.gens[job],
            )
            n_now, n0 = len(p["means"]), run.n_init[job]
            if n_now < max(c.min_gaussians, int(c.collapse_fraction * n0)):
                run.fail[b] = StageFailed(
                    "fit",
                    f"the fit collapsed: {n_now} Gaussians left of {n0} at iteration {it} "
                    "(pruning removed nearly all of them)",
                )
            clips.append((p, m))
        pack.relayout(clips)
        self.reset(pack)


class _PackRun:
    """The state of one pack's training loop: the clips' frames and cameras on the device, the
    padded Gaussians and their optimizer (:class:`_Pack`), the stacked deformation field and its
    optimizer, the densification policy, which job each pack row holds (``slots``; a failed clip
    leaves), each clip's history, failures and results, and the CUDA-graph and tile-capacity
    machinery of a step."""

    def __init__(self, jobs: list[FitJob], c: TrainConfig, dev):
        self.cfg, self.dev = c, dev
        B0 = len(jobs)
        self.H, self.W = jobs[0].frames.shape[1:3]
        self.train = [
            list(range(len(j.frames))) if j.train_idx is None else list(j.train_idx) for j in jobs
        ]
        self.n_frames = [len(j.frames) for j in jobs]
        self.imgs, self.Vs, self.Ks, self.taus, self.seq = self._inputs(jobs)
        self.extents = [scene_extent(j.T_w2c[self.train[b]], j.points) for b, j in enumerate(jobs)]
        init = [init_gaussians(j.points, j.colors, c.sh_degree, device=dev) for j in jobs]
        self.n_init = [len(g["means"]) for g in init]
        self.pack = _Pack([{k: v.detach() for k, v in g.items()} for g in init], c)
        del init
        self.gens = []
        for _ in jobs:
            g = torch.Generator(device=dev)
            g.manual_seed(c.seed)
            self.gens.append(g)
        self.field = self.dopt = None
        if c.deform:
            self.field = DeformField(
                c.deform_depth,
                c.deform_width,
                c.xyz_freqs,
                c.t_freqs,
                batch=B0,
                seeds=[c.seed] * B0,
                out_scale=c.deform_out_scale,
            ).to(dev)
            self.dopt = adam(
                self.field.parameters(),
                lr=c.position_lr_init * c.spatial_lr_scale,
                eps=c.adam_eps,
                device=dev,
            )
        self.window = gaussian_window(device=dev)
        self.slots = list(range(B0))  # the job behind each row of the pack
        self.results: list = [None] * B0
        self.history: list[list] = [[] for _ in jobs]
        # pack row -> why its clip stops (removed at the next relayout)
        self.fail: dict[int, StageFailed] = {}
        self.densifier = Densifier(c, self.pack, dev)
        # iterations since the last check in which each clip drew something
        self.seen = torch.zeros(B0, device=dev)
        self.seq_rows = self.seq
        self.dev_type = torch.device(dev).type
        if self.dev_type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        self.graph = _step_graph(c, self.dev_type)
        # CPU seconds of the step's phases (forward, backward, densify, optimizer)
        self.phases: dict[str, float] = {}
        # cuda_graphs needs the fixed-capacity tile lists (gsplat's own read their size back inside
        # the render); the reference rasterizer has no tile lists and reports 0 pairs
        self.capacity = Capacity(sum(self.pack.counts)) if c.fixed_isect or c.cuda_graphs else None
        self.probe = None  # the screen probe of the graphed step (render_pack), (B, N, 2)
        self.B0, self.loss, self.l1 = B0, None, None
        self.t0, self.t_warm = time.perf_counter(), None

    def _inputs(self, jobs: list[FitJob]):
        """Every clip's frames (uint8, converted per step), cameras and frame times concatenated,
        and every iteration's frame of every clip (iterations, B), fixed up front: no host work or
        transfer per step."""
        dev, c = self.dev, self.cfg
        first = np.cumsum([0] + self.n_frames[:-1])  # each clip's first row below
        f32 = {"dtype": torch.float32, "device": dev}
        imgs = torch.as_tensor(np.concatenate([j.frames for j in jobs]), device=dev)
        Vs = torch.as_tensor(np.concatenate([j.T_w2c[:, :3, :4] for j in jobs]), **f32)
        Ks = torch.as_tensor(np.concatenate([j.K for j in jobs]), **f32)
        taus = torch.as_tensor(
            np.concatenate([np.arange(n) / max(n - 1, 1) for n in self.n_frames]), **f32
        )
        seq = [
            first[b] + _camera_sequence(self.train[b], c.iterations, c.seed)
            for b in range(len(jobs))
        ]
        return imgs, Vs, Ks, taus, torch.as_tensor(np.stack(seq, 1), device=dev)

    # ------------------------------------------------------------------------------------- forward
    def deform_step(self, means, quats, log_scales, tau, counts):
        """The deformed Gaussians at time ``tau``."""
        c = self.cfg
        # no autocast weight cache: a CUDA graph would replay the cast copies it held at capture
        with torch.autocast(
            self.dev_type, dtype=torch.bfloat16, enabled=c.bf16, cache_enabled=False
        ):
            d = self.field(means, tau, counts=counts)
        return deformed(
            {"means": means, "quats": quats, "scales": log_scales}, *(t.float() for t in d)
        )

    def loss_of(self, pred, frame):
        """The clips' own (B,) losses and their L1 terms (not differentiated)."""
        loss, l1 = photometric_loss(
            pred,
            self.imgs[frame].float().div_(255.0),
            self.window,
            self.cfg.lambda_dssim,
            compiled=self.cfg.rasterizer == "cpu",
        )
        return loss, l1.detach()

    def forward(
        self,
        means,
        quats,
        log_scales,
        opacities,
        sh0,
        shN,
        frame,
        probe,
        *_field,
        use_deform,
        sh_deg,
        counts,
        capacity,
    ):
        """One iteration's forward from the raw parameters: the (B,) losses, their L1 terms, the
        radii, the tile lists' pair count (gsplat on the fixed-capacity lists; else 0) and the
        screen gradient's getter."""
        if use_deform:
            means, quats, scales = self.deform_step(
                means, quats, log_scales, self.taus[frame][:, None, None], counts
            )
        else:
            scales = torch.exp(log_scales)
        out = render_pack(
            means,
            quats,
            scales,
            torch.sigmoid(opacities),
            torch.cat([sh0, shN], 2),
            sh_deg,
            self.Vs[frame],
            self.Ks[frame],
            counts,
            self.W,
            self.H,
            backend=self.cfg.rasterizer,
            isect_capacity=capacity,
            screen_probe=probe,
        )
        loss, l1 = self.loss_of(out["rgb"], frame)
        needed = out["isect_needed"]
        if needed is None:
            needed = torch.zeros((), dtype=torch.long, device=loss.device)
        return loss, l1, out["radii"], needed, out["screen_grad"]

    # ---------------------------------------------------------------------------------- iteration
    def _set_lrs(self, it: int) -> None:
        c = self.cfg
        self.pack.group("means")["lr"] = expon_lr(
            it,
            c.position_lr_init * c.spatial_lr_scale,
            c.position_lr_final * c.spatial_lr_scale,
            c.position_lr_max_steps,
            c.position_lr_delay_mult,
            c.position_lr_delay_steps,
        )
        if self.dopt is not None:
            dlr = expon_lr(
                it,
                c.position_lr_init * c.spatial_lr_scale,
                c.position_lr_final,
                c.deform_lr_max_steps,
                c.position_lr_delay_mult,
                c.position_lr_delay_steps,
            )
            for g in self.dopt.param_groups:
                g["lr"] = dlr

    def _render(self, it: int, use_deform: bool):
        """The forward (and, graphed, the backward) of iteration ``it``, drawn again with a larger
        tile capacity where the render needed more pairs than the capacity held."""
        c, P = self.cfg, self.pack.params
        frame = self.seq_rows[it - 1]  # (B,) indices into the concatenated frames
        args = (P["means"], P["quats"], P["scales"], P["opacities"], P["sh0"], P["shN"], frame)
        opts = {
            "use_deform": use_deform,
            "sh_deg": min(c.sh_degree, (it - 1) // c.sh_increase_every),
            "counts": tuple(self.pack.counts),
            "capacity": None,
        }
        if self.graph is not None and (
            self.probe is None or self.probe.shape != P["means"].shape[:2] + (2,)
        ):
            self.probe = torch.zeros(
                P["means"].shape[:2] + (2,), device=self.dev, requires_grad=True
            )
        while True:  # once, or again where the render needed more tile pairs than the capacity held
            opts["capacity"] = None if self.capacity is None else self.capacity.value
            if self.graph is not None:  # the whole forward and backward as one graph
                loss, l1, radii, needed = self.graph.run(
                    lambda *a: self.forward(*a, **opts)[:4],
                    args + (self.probe, *(self.field.parameters() if use_deform else ())),
                    key=tuple(opts.items()),
                )
                screen_grad = functools.partial(probe_grad, self.probe)
            else:
                loss, l1, radii, needed, screen_grad = self.forward(*args, None, **opts)
            # the one read-back of an iteration
            if self.capacity is None or self.capacity.fits(needed):
                return loss, l1, radii, screen_grad

    def step(self, it: int) -> None:
        """Iteration ``it``: learning rates, render and loss, backward, densification and opacity
        reset, then the optimizer steps (last, as in the reference trainer: on a densify or reset
        iteration the replaced Gaussian tensors carry no gradient and skip this step)."""
        c = self.cfg
        self._set_lrs(it)
        # the reference's `iteration < warm_up` test
        use_deform = self.field is not None and it >= c.warmup
        if use_deform and self.t_warm is None:
            self.t_warm = time.perf_counter() - self.t0
        with self._phase("forward"):
            loss, l1, radii, screen_grad = self._render(it, use_deform)
        self.loss, self.l1 = loss, l1
        self.seen += (radii > 0).any(1)
        if not loss.requires_grad:  # no Gaussian of any clip is visible: nothing to learn this step
            return
        with self._phase("backward"):
            loss.sum().backward()  # disjoint parameters: each clip gets exactly its own gradient
        with torch.no_grad(), self._phase("densify"):
            self.densifier.observe(it, radii, screen_grad, self.W, self.H)
            if self.densifier.due(it):
                self.densifier.densify(it, self)
            if it % c.opacity_reset_every == 0:
                self.pack.reset_opacities(0.01)
        with torch.no_grad(), self._phase("optimizer"):
            self.pack.opt.step()
            self.pack.opt.zero_grad(set_to_none=True)
            if self.probe is not None:
                self.probe.grad = None
            if self.dopt is not None:
                if use_deform:
                    self.dopt.step()
                self.dopt.zero_grad(set_to_none=True)

    @contextlib.contextmanager
    def _phase(self, name: str):
        """On the CPU, add the block's wall time to the fit's ``phase_<name>_s`` timing (where a
        fit's time goes; on a GPU a host clock would need a synchronisation per phase, so none is
        taken)."""
        if self.dev_type != "cpu":
            yield
            return
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phases[name] = self.phases.get(name, 0.0) + time.perf_counter() - t0

    def check(self, it: int, progress) -> None:
        """Every 100 iterations and at the end (one host sync): each clip's history, and the
        failures that cannot recover (a loss that is not finite; nothing drawn for 100 iterations);
        progress."""
        c = self.cfg
        lv, l1v = self.loss.detach().cpu().tolist(), self.l1.detach().cpu().tolist()
        seen_v = self.seen.cpu().tolist()
        for b, job in enumerate(self.slots):
            self.history[job].append(
                {"iteration": it, "loss": lv[b], "l1": l1v[b], "n_gaussians": self.pack.counts[b]}
            )
            if not math.isfinite(lv[b]) and b not in self.fail:
                self.fail[b] = StageFailed("fit", f"the loss is {lv[b]} at iteration {it}")
            # nothing drawn, so nothing can recover
            elif it % 100 == 0 and seen_v[b] == 0 and b not in self.fail:
                self.fail[b] = StageFailed(
                    "fit",
                    f"no Gaussian was visible from the training cameras in any of the "
                    f"100 iterations up to {it} (the scene left the views or degenerated; "
                    f"last loss {lv[b]:.4g})",
                )
        self.seen.zero_()
        if self.capacity is not None:
            self.capacity.settle()
        if progress:
            progress(
                it,
                c.iterations,
                self.history[self.slots[0]][-1] | {"clips_in_pack": len(self.slots)},
            )
        if it % 1000 == 0:
            el = time.perf_counter() - self.t0
            n_pad = (
                len(self.slots) * self.pack.params["means"].shape[1] / max(sum(self.pack.counts), 1)
                - 1
            )
            log.info(
                "fit %d/%d: %.1f s, %.2f ms/it, %d clip(s), "
                "%d Gaussians (padding %.0f %%), loss %.4f%s",
                it,
                c.iterations,
                el,
                1000 * el / it,
                len(self.slots),
                sum(self.pack.counts),
                100 * n_pad,
                float(np.mean(lv)),
                f", {self.field.last_path} MLP"
                if self.field is not None and it >= c.warmup
                else "",
            )

    def drop_failed(self) -> None:
        """Take the failed clips out of the pack (their result is their failure); the others go
        on."""
        keep = [b for b in range(len(self.slots)) if b not in self.fail]
        for b, err in self.fail.items():
            self.results[self.slots[b]] = err
        self.fail.clear()
        clips = [self.pack.clip(b) for b in keep]
        self.slots = [self.slots[b] for b in keep]
        if not clips:
            return
        self.pack.relayout(clips)
        idx = torch.as_tensor(keep, device=self.dev)
        self.seq_rows = self.seq[:, self.slots]
        if self.field is not None:
            new = _select_rows(self.dopt, idx)
            nw = len(self.field.weights)
            for i in range(nw):
                self.field.weights[i] = new[i]
                self.field.biases[i] = new[nw + i]
            self.field.batch = len(self.slots)
        # the survivors' rows are unchanged, only re-padded
        self.densifier.select(idx, self.pack.params["means"].shape[1])
        self.seen = self.seen[idx]

    def finish(self) -> list:
        """Each job's :class:`GaussianFit` (or the failure that stopped it), with the pack's
        timings."""
        c = self.cfg
        total = time.perf_counter() - self.t0
        warm = self.t_warm if self.t_warm is not None else total
        timings = {
            "fit_s": total,
            "warmup_s": warm,
            "deform_s": total - warm,
            "clips_in_pack": self.B0,
            **{f"phase_{k}_s": v for k, v in self.phases.items()},
        }
        if self.graph is not None:
            timings |= {
                "cuda_graph_captures_step": self.graph.captures,
                "cuda_graph_capture_s": self.graph.capture_s,
            }
        if self.capacity is not None:
            timings |= {
                "isect_capacity": self.capacity.value,
                "isect_pairs_peak": self.capacity.peak_seen,
                "isect_regrowths": self.capacity.regrowths,
            }
        # the whole pack's peak (torch's allocator), what a GPU must hold to fit these clips
        if self.dev_type == "cuda":
            timings["peak_gpu_gib"] = torch.cuda.max_memory_allocated(self.dev) / 2**30
        for b, job in enumerate(self.slots):
            p, _ = self.pack.clip(b)
            self.results[job] = GaussianFit(
                params={k: v.clone() for k, v in p.items()},
                field=self.field.select(b) if self.field is not None else None,
                config=c,
                n_frames=self.n_frames[job],
                deform_active=bool(c.deform and c.iterations >= c.warmup),
                history=self.history[job],
                timings=dict(timings),
                train_frames=self.train[job],
            )
        return self.results
