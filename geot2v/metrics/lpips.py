"""LPIPS with the AlexNet backbone (Zhang et al. 2018), the paper's distance d (A6).

The architecture is built here (torchvision AlexNet features, five 1x1 linear heads) from the two
state dicts it is given: the backbone's (``alexnet-owt-7be5be79.pth``) and the heads' (the ``lpips``
package's ``weights/v0.1/alex.pth``). Finding and loading those files is
:func:`geot2v.weights.load_lpips`'s job (``torch.load(..., weights_only=True)``), so this module
does no I/O. ``random_init=True`` is for plumbing tests only.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from geot2v.errors import BackendUnavailable
from geot2v.metrics.image import _to_nchw

# LPIPS input scaling layer (constants of the published model)
_SHIFT = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
_SCALE = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)
_CHANNELS = (64, 192, 384, 256, 256)
_SLICES = ((0, 2), (2, 5), (5, 8), (8, 10), (10, 12))  # relu1 .. relu5 of alexnet.features


class LPIPSAlex(nn.Module):
    """LPIPS-AlexNet as a per-image distance: built from the backbone's and the heads' state dicts
    (``hashes`` names the files they came from, for provenance), or, with ``random_init``, from
    none."""

    name = "lpips-alex"

    def __init__(
        self,
        backbone: dict | None = None,
        heads: dict | None = None,
        hashes: dict | None = None,
        random_init: bool = False,
        device: str = "cpu",
    ):
        super().__init__()
        if not random_init and (backbone is None or heads is None):
            raise ValueError(
                "LPIPSAlex needs both state dicts (geot2v.weights.load_lpips) or random_init=True"
            )
        try:
            from torchvision.models import alexnet  # optional
        except ImportError as e:
            raise BackendUnavailable(
                f"LPIPS needs torchvision (pip install '.[paper]'): {e}"
            ) from None
        feats = alexnet(weights=None).features
        if not random_init:
            feats.load_state_dict(
                {k[len("features.") :]: v for k, v in backbone.items() if k.startswith("features.")}
            )
        self.slices = nn.ModuleList(
            [nn.Sequential(*[feats[i] for i in range(a, b)]) for a, b in _SLICES]
        )
        self.heads = nn.ModuleList(
            [nn.Sequential(nn.Dropout(), nn.Conv2d(c, 1, 1, bias=False)) for c in _CHANNELS]
        )
        if not random_init:
            for i, head in enumerate(self.heads):
                head[1].weight.data.copy_(heads[f"lin{i}.model.1.weight"])
        self.hashes = (
            dict(hashes or {})
            if not random_init
            else {"alexnet": "random-init", "lpips_alex": "random-init"}
        )
        self.eval().requires_grad_(False).to(device)
        self.device = device

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Per-image LPIPS of NCHW tensors in [0, 1]."""
        x, y = (a * 2 - 1 - _SHIFT.to(a)) / _SCALE.to(a), (b * 2 - 1 - _SHIFT.to(b)) / _SCALE.to(b)
        total = 0
        for sl, head in zip(self.slices, self.heads):
            x, y = sl(x), sl(y)
            nx = x / (x.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            ny = y / (y.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + head((nx - ny) ** 2).mean((2, 3))
        return total[:, 0]

    def per_frame(self, video, render, batch: int = 16) -> np.ndarray:
        """Per-frame LPIPS of two uint8 (T,H,W,3) videos (float64), in batches of ``batch``
        frames."""
        a, b = _to_nchw(video), _to_nchw(render)
        out = []
        with torch.no_grad():
            for i in range(0, len(a), batch):
                out.append(
                    self(a[i : i + batch].to(self.device), b[i : i + batch].to(self.device)).cpu()
                )
        return torch.cat(out).numpy().astype(np.float64)
