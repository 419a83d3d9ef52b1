"""RAFT-Large through torchvision (the paper preset's flow, A6: "Torchvision RAFT-Large at
256x256").

The network comes from ``torchvision.models.optical_flow.raft_large(weights=None)``; its weights
are loaded from a verified local file (``raft_large_C_T_SKHT_V2-ff5fadd5.pth``) with
``torch.load(..., weights_only=True)``. ``random_init=True`` builds it with random weights, for
plumbing tests only, and says so in its version string.
"""

from __future__ import annotations

import numpy as np
import torch
import torchvision

from geot2v.errors import BackendUnavailable
from geot2v.weights import RAFT_LARGE, find_weights


class RAFTLarge:
    """RAFT-Large (torchvision) with weights found locally; ``random_init`` for plumbing tests
    only."""

    name = "raft"

    def __init__(
        self,
        weights_dir=None,
        device: str | None = None,
        num_flow_updates: int = 12,
        random_init: bool = False,
    ):
        try:
            from torchvision.models.optical_flow import raft_large  # optional
        except ImportError as e:
            raise BackendUnavailable(
                f"RAFT-Large needs torchvision (pip install '.[paper]'): {e}"
            ) from None
        self.model = raft_large(weights=None, progress=False)
        if random_init:
            self.weights_sha256 = "random-init"
        else:
            path, self.weights_sha256 = find_weights(RAFT_LARGE, weights_dir)
            state = torch.load(path, map_location="cpu", weights_only=True)
            self.model.load_state_dict(state)
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model.eval().to(self.device)
        self.num_flow_updates = num_flow_updates
        self.random_init = random_init

    @property
    def version(self) -> str:
        """torchvision's version, and whether the weights are random."""
        return f"torchvision-{torchvision.__version__}" + (
            "+random-init" if self.random_init else ""
        )

    def config(self) -> dict:
        """The backend's settings as a dict (cache key, provenance)."""
        return {"num_flow_updates": self.num_flow_updates, "weights_sha256": self.weights_sha256}

    def __call__(self, img0, img1):
        def prep(im):
            t = torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float()[None] / 255.0
            return (t * 2 - 1).to(self.device)  # torchvision RAFT expects [-1, 1]

        h, w = img0.shape[:2]
        # multiples of 8, and at least 128 px: RAFT's correlation pyramid needs 16x16 features
        ph, pw = max((-h) % 8, 128 - h), max((-w) % 8, 128 - w)
        a, b = prep(img0), prep(img1)
        if ph or pw:
            a = torch.nn.functional.pad(a, (0, pw, 0, ph), mode="replicate")
            b = torch.nn.functional.pad(b, (0, pw, 0, ph), mode="replicate")
        with torch.inference_mode():
            flow = self.model(a, b, num_flow_updates=self.num_flow_updates)[-1]
        return flow[0, :, :h, :w].permute(1, 2, 0).cpu().numpy().astype(np.float32)
