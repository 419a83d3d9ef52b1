"""DeformableGS trainer (Yang et al. 2024) with the paper's fixed settings (Table A6).

All settings are fields of :class:`TrainConfig`; presets change them with ``dataclasses.replace``.
Optimizer state lives in :class:`Trainer`, never in the config.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from geot2v.errors import StageFailed
from geot2v.metrics.image import gaussian_window, ssim_map
from geot2v.splat.deform import DeformField, deformed
from geot2v.splat.gaussians import PARAM_NAMES, init_gaussians, scene_extent
from geot2v.splat.render import render

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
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
    scaling_lr: float = 1e-3  # A6; the reference trainer multiplies it by spatial_lr_scale too (5e-3 in effect)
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
    # 3DGS prunes Gaussians wider than 20 px on screen after the first reset, but its densification zeroes the
    # max-radius statistic before the prune reads it, so in the reference trainer this prune never fires (and
    # its published results depend on that: graphdeco-inria/gaussian-splatting#123, #544). Enabled here it
    # prunes the whole scene at the first densification after the deformation starts, while the field's
    # scale offsets briefly spike after the opacity reset (benchmarks/RESULTS.md). None = the reference.
    max_screen_size: float | None = None
    max_gaussians: int = 2_000_000  # safety bound: densification pauses beyond it
    min_gaussians: int = 16  # a fit pruned below max(this, collapse_fraction x init) has collapsed: it fails
    collapse_fraction: float = 0.01
    deform_depth: int = 8  # A6: 8 layers
    deform_width: int = 256  # A6: 256 wide
    xyz_freqs: int = 10  # A6: positional encoding, 10 frequencies
    t_freqs: int = 10  # A6
    deform: bool = True  # False: a direct static 3DGS fit (A5-figure baseline)
    rasterizer: str = "torch"  # torch | gsplat
    seed: int = 0
    deterministic: bool = True  # torch deterministic algorithms during the fit (CPU: bit-identical reruns)
    tf32: bool = False  # TF32 matmuls for the deformation MLP on CUDA (measured before enabling by default)


def _fused(t: torch.Tensor):
    """Adam's fused kernel on CUDA (the same update rule as the per-tensor loop); default elsewhere."""
    return True if t.is_cuda else None


def expon_lr(step: int, lr_init: float, lr_final: float, max_steps: int, delay_mult: float = 1.0,
             delay_steps: int = 0) -> float:
    """Log-linear decay from ``lr_init`` to ``lr_final`` over ``max_steps`` (3DGS schedule)."""
    if lr_init == lr_final == 0:
        return 0.0
    if delay_steps > 0:
        delay = delay_mult + (1 - delay_mult) * math.sin(0.5 * math.pi * min(max(step / delay_steps, 0), 1))
    else:
        delay = 1.0
    t = min(max(step / max_steps, 0.0), 1.0)
    return delay * math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


@dataclass
class GaussianFit:
    params: dict
    field: DeformField | None
    config: TrainConfig
    n_frames: int
    deform_active: bool
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    train_frames: list = field(default_factory=list)

    def tau(self, t: int) -> float:
        return t / max(self.n_frames - 1, 1)

    def offsets(self, tau: float):
        n = len(self.params["means"])
        if not self.deform_active or self.field is None:
            z = torch.zeros(n, 3, device=self.params["means"].device)
            return z, torch.zeros(n, 4, device=z.device), z.clone()
        return self.field.offsets(self.params["means"], tau)

    def state_dict(self) -> dict:
        sd = {f"gauss.{k}": v.detach().cpu() for k, v in self.params.items()}
        if self.field is not None:
            sd |= {f"field.{k}": v.detach().cpu() for k, v in self.field.state_dict().items()}
        return sd


class Trainer:
    """Fits Gaussians (+ deformation field) to frames along fixed cameras."""

    def __init__(self, cfg: TrainConfig, device: str = "cpu"):
        self.cfg = cfg
        self.device = device

    # ----------------------------------------------------------------- optimizer surgery
    def _setup(self, params, extent):
        c = self.cfg
        groups = [
            {"params": [params["means"]], "lr": c.position_lr_init * c.spatial_lr_scale, "name": "means"},
            {"params": [params["sh0"]], "lr": c.feature_lr, "name": "sh0"},
            {"params": [params["shN"]], "lr": c.feature_rest_lr, "name": "shN"},
            {"params": [params["opacities"]], "lr": c.opacity_lr, "name": "opacities"},
            {"params": [params["scales"]], "lr": c.scaling_lr * (c.spatial_lr_scale if c.scaling_lr_spatial else 1.0),
             "name": "scales"},
            {"params": [params["quats"]], "lr": c.rotation_lr, "name": "quats"},
        ]
        return torch.optim.Adam(groups, lr=0.0, eps=c.adam_eps, fused=_fused(params["means"]))

    @staticmethod
    def _replace(opt, params, name, new_tensor, keep=None, extra=0):
        """Swap a parameter in the optimizer, keeping Adam moments of kept rows (+zeros for new)."""
        group = next(g for g in opt.param_groups if g["name"] == name)
        old = group["params"][0]
        state = opt.state.pop(old, None)
        p = torch.nn.Parameter(new_tensor.contiguous())
        if state is not None:
            for k in ("exp_avg", "exp_avg_sq"):
                v = state[k] if keep is None else state[k][keep]
                if extra:
                    v = torch.cat([v, torch.zeros((extra,) + v.shape[1:], device=v.device, dtype=v.dtype)])
                state[k] = v
            opt.state[p] = state
        group["params"][0] = p
        params[name] = p

    def _densify_and_prune(self, opt, params, stats, extent, prune_big: bool):
        c = self.cfg
        grads = stats["grad"] / stats["count"].clamp_min(1)
        grads[stats["count"] == 0] = 0
        scales = torch.exp(params["scales"].detach())
        big = scales.max(1).values > c.percent_dense * extent
        hot = grads >= c.densify_grad_threshold
        n0 = len(grads)
        if n0 < c.max_gaussians:
            clone = hot & ~big
            split = hot & big
            new = {k: [] for k in PARAM_NAMES}
            for k in PARAM_NAMES:
                new[k].append(params[k].detach()[clone])
            # split: two samples drawn from each large Gaussian, scales shrunk by 1 / (0.8 * 2)
            if split.any():
                from geot2v.splat.raster_torch import quat_to_rotmat

                s = scales[split].repeat(2, 1)
                samples = torch.randn_like(s, generator=None) * s
                R = quat_to_rotmat(params["quats"].detach()[split]).repeat(2, 1, 1)
                means = (R @ samples[..., None])[..., 0] + params["means"].detach()[split].repeat(2, 1)
                new["means"].append(means)
                new["scales"].append(torch.log(s / 1.6))
                for k in ("quats", "opacities", "sh0", "shN"):
                    v = params[k].detach()[split]
                    new[k].append(v.repeat((2,) + (1,) * (v.ndim - 1)))
            n_new = int(clone.sum() + 2 * split.sum())
            if n_new:
                for k in PARAM_NAMES:
                    self._replace(opt, params, k, torch.cat([params[k].detach()] + new[k]), extra=n_new)
            prune_split = torch.cat([split, torch.zeros(n_new, dtype=torch.bool, device=split.device)])
        else:
            prune_split = torch.zeros(n0, dtype=torch.bool, device=grads.device)
            n_new = 0
        op = torch.sigmoid(params["opacities"].detach())
        prune = prune_split | (op < c.min_opacity)
        if prune_big:
            if c.max_screen_size:
                radii = torch.cat([stats["max_radii"], torch.zeros(n_new, device=grads.device)])
                prune |= radii > c.max_screen_size
            prune |= torch.exp(params["scales"].detach()).max(1).values > 0.1 * extent
        keep = ~prune
        if prune.any():
            for k in PARAM_NAMES:
                self._replace(opt, params, k, params[k].detach()[keep], keep=keep)
        return self._fresh_stats(len(params["means"]))

    def _fresh_stats(self, n):
        d = self.device
        return {"grad": torch.zeros(n, device=d), "count": torch.zeros(n, device=d), "max_radii": torch.zeros(n, device=d)}

    # ------------------------------------------------------------------------------ fit
    def fit(self, frames: np.ndarray, K: np.ndarray, T_w2c: np.ndarray, points: np.ndarray, colors: np.ndarray,
            train_idx: list[int] | None = None, progress=None) -> GaussianFit:
        """Fit; with ``deterministic`` the same seed gives bit-identical results on the CPU (index_add
        and scatter reductions are otherwise thread-order dependent)."""
        was = torch.are_deterministic_algorithms_enabled()
        was_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        was_tf32 = torch.backends.cuda.matmul.allow_tf32
        torch.use_deterministic_algorithms(self.cfg.deterministic, warn_only=True)
        torch.backends.cuda.matmul.allow_tf32 = self.cfg.tf32
        try:
            return self._fit(frames, K, T_w2c, points, colors, train_idx, progress)
        finally:
            torch.use_deterministic_algorithms(was, warn_only=was_warn)
            torch.backends.cuda.matmul.allow_tf32 = was_tf32

    def _fit(self, frames, K, T_w2c, points, colors, train_idx, progress) -> GaussianFit:
        c = self.cfg
        dev = self.device
        torch.manual_seed(c.seed)
        rng = np.random.default_rng(c.seed)
        n_frames, H, W = frames.shape[:3]
        train_idx = list(range(n_frames)) if train_idx is None else list(train_idx)
        imgs = torch.as_tensor(frames, device=dev).float().div_(255.0)
        Ks = torch.as_tensor(K, dtype=torch.float32, device=dev)
        Vs = torch.as_tensor(T_w2c[:, :3, :4], dtype=torch.float32, device=dev)
        extent = scene_extent(T_w2c[train_idx], points)
        params = init_gaussians(points, colors, c.sh_degree, device=dev)
        opt = self._setup(params, extent)
        field = None
        dopt = None
        if c.deform:
            field = DeformField(c.deform_depth, c.deform_width, c.xyz_freqs, c.t_freqs).to(dev)
            dopt = torch.optim.Adam(field.parameters(), lr=c.position_lr_init * c.spatial_lr_scale, eps=c.adam_eps,
                                    fused=_fused(params["means"]))
        window = gaussian_window(device=dev)
        stats = self._fresh_stats(len(params["means"]))
        n_init = len(params["means"])
        stack: list[int] = []
        history = []
        t0 = time.perf_counter()
        t_warm = None
        for it in range(1, c.iterations + 1):
            lr = expon_lr(it, c.position_lr_init * c.spatial_lr_scale, c.position_lr_final * c.spatial_lr_scale,
                          c.position_lr_max_steps, c.position_lr_delay_mult, c.position_lr_delay_steps)
            next(g for g in opt.param_groups if g["name"] == "means")["lr"] = lr
            if dopt is not None:
                dlr = expon_lr(it, c.position_lr_init * c.spatial_lr_scale, c.position_lr_final, c.deform_lr_max_steps,
                               c.position_lr_delay_mult, c.position_lr_delay_steps)
                for g in dopt.param_groups:
                    g["lr"] = dlr
            sh_deg = min(c.sh_degree, (it - 1) // c.sh_increase_every)
            if not stack:
                stack = list(rng.permutation(train_idx))
            t = int(stack.pop())
            use_deform = field is not None and it >= c.warmup
            if use_deform and t_warm is None:
                t_warm = time.perf_counter() - t0
            if use_deform:
                tau = torch.full((len(params["means"]), 1), t / max(n_frames - 1, 1), device=dev)
                d_xyz, d_rot, d_scale = field(params["means"], tau)
                means, quats, scales = deformed(params, d_xyz, d_rot, d_scale)
            else:
                means, quats, scales = params["means"], params["quats"], torch.exp(params["scales"])
            sh = torch.cat([params["sh0"], params["shN"]], 1)
            out = render(means, quats, scales, torch.sigmoid(params["opacities"]), sh, sh_deg, Vs[t], Ks[t], W, H,
                         backend=c.rasterizer)
            means2d = out["means2d"]
            if means2d.requires_grad and c.rasterizer == "torch":
                means2d.retain_grad()
            gt = imgs[t]
            pred = out["rgb"]
            l1 = (pred - gt).abs().mean()
            ssim = ssim_map(pred.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None], window).mean()
            loss = (1 - c.lambda_dssim) * l1 + c.lambda_dssim * (1 - ssim)
            if not loss.requires_grad:  # no Gaussian visible from this camera: nothing to learn here
                continue
            loss.backward()
            with torch.no_grad():
                if it < c.densify_until:  # masked arithmetic, not boolean indexing: no host sync per step
                    radii = out["radii"].float()
                    vis = radii > 0
                    g2 = out.get("_means2d_full", means2d).grad
                    if g2 is not None:
                        g2 = g2.reshape(-1, 2)
                        g_ndc = torch.stack([g2[:, 0] * W * 0.5, g2[:, 1] * H * 0.5], -1).norm(dim=-1)
                        stats["grad"] += torch.where(vis, g_ndc, 0.0)
                        stats["count"] += vis
                    if c.max_screen_size:
                        torch.maximum(stats["max_radii"], torch.where(vis, radii, 0.0), out=stats["max_radii"])
                if it < c.densify_until and it > c.densify_from and it % c.densify_every == 0:
                    stats = self._densify_and_prune(opt, params, stats, extent, it > c.opacity_reset_every)
                    n_now = len(params["means"])
                    if n_now < max(c.min_gaussians, int(c.collapse_fraction * n_init)):
                        raise StageFailed("fit", f"the fit collapsed: {n_now} Gaussians left of {n_init} at "
                                          f"iteration {it} (pruning removed nearly all of them)")
                if it % c.opacity_reset_every == 0:
                    newop = torch.minimum(params["opacities"].detach(), torch.logit(torch.tensor(0.01, device=dev)))
                    self._replace(opt, params, "opacities", newop)
                    st = opt.state.get(params["opacities"])
                    if st:  # as in 3DGS, the reset opacities start again from zero Adam moments
                        st["exp_avg"].zero_()
                        st["exp_avg_sq"].zero_()
                # the optimizer steps come last, as in the reference trainer: on a densify or reset
                # iteration the replaced Gaussian tensors carry no gradient and skip this step
                opt.step()
                opt.zero_grad(set_to_none=True)
                if dopt is not None:
                    if use_deform:
                        dopt.step()
                    dopt.zero_grad(set_to_none=True)
            if it % 100 == 0 or it == c.iterations:
                history.append({"iteration": it, "loss": float(loss.detach()), "l1": float(l1.detach()), "n_gaussians": len(params["means"])})
                if not math.isfinite(history[-1]["loss"]):
                    raise StageFailed("fit", f"the loss is {history[-1]['loss']} at iteration {it}")
                if progress:
                    progress(it, c.iterations, history[-1])
                if it % 1000 == 0:
                    el = time.perf_counter() - t0
                    log.info("fit %d/%d: %.1f s, %.2f ms/it, %d Gaussians, loss %.4f", it, c.iterations, el,
                             1000 * el / it, len(params["means"]), history[-1]["loss"])
        total = time.perf_counter() - t0
        warm = t_warm if t_warm is not None else total
        timings = {"fit_s": total, "warmup_s": warm, "deform_s": total - warm}
        return GaussianFit(params={k: v.detach() for k, v in params.items()}, field=field, config=c, n_frames=n_frames,
                           deform_active=bool(c.deform and c.iterations > c.warmup), history=history, timings=timings,
                           train_frames=train_idx)
