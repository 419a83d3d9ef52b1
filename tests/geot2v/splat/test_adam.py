"""The fit's CPU Adam: torch's update bit for bit, without torch's compiler."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]


def _run(opt_cls, seed: int = 0):
    """Two groups (a 2-D and a 1-D parameter), 30 steps under the same protocol for either
    optimizer: a learning rate changed mid-way, a step where one parameter has no gradient, and at
    step 15 the fit's surgery (``train._swap``: rows kept, their moments carried)."""
    from geot2v.splat.train import _swap

    g = torch.Generator().manual_seed(seed)
    a = torch.nn.Parameter(torch.randn(6, 3, generator=g))
    b = torch.nn.Parameter(torch.randn(4, generator=g))
    opt = opt_cls(
        [{"params": [a], "lr": 1e-2, "name": "a"}, {"params": [b], "lr": 3e-3, "name": "b"}],
        lr=0.0,
        eps=1e-15,
    )
    for step in range(30):
        (a * torch.randn(a.shape, generator=g)).sum().backward()
        if step != 7:
            (b**2 * torch.randn(b.shape, generator=g)).sum().backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if step == 10:
            opt.param_groups[0]["lr"] = 4e-3
        if step == 15:
            keep = torch.tensor([0, 2, 3, 5])
            a = _swap(opt, opt.param_groups[0], 0, a.detach()[keep], lambda _j, v: v[keep])
    return a.detach(), b.detach(), opt.state[a]["exp_avg_sq"], opt.state[a]["step"]


def test_the_cpu_adam_is_torchs_bit_for_bit():
    from geot2v.splat.adam import Adam

    ours, theirs = _run(Adam), _run(torch.optim.Adam)
    for x, y in zip(ours, theirs):
        assert torch.equal(x, y)
    assert ours[3].item() == 30  # the swapped parameter kept its step count


def test_the_optimizer_follows_the_device():
    from geot2v.splat.adam import Adam, adam

    p = torch.nn.Parameter(torch.zeros(2))
    assert isinstance(adam([p], lr=1e-3, eps=1e-15, device="cpu"), Adam)
    with pytest.raises(ValueError, match="empty"):
        Adam([], lr=1e-3)


def test_a_cpu_fit_never_imports_torchs_compiler():
    """A fit in a fresh process (what one ``geot2v profile`` is) leaves ``torch._dynamo`` unloaded:
    its import is 1-2 s of a one-core profile."""
    code = textwrap.dedent(
        """
        import sys
        import numpy as np
        from geot2v.splat.train import TrainConfig, Trainer

        rng = np.random.default_rng(0)
        frames = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
        K = np.repeat(np.array([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])[None], 3, 0)
        T = np.repeat(np.eye(4)[None, :3], 3, 0)
        pts = rng.normal(0, 0.3, (200, 3)).astype(np.float32) + [0, 0, 3]
        cols = rng.integers(0, 255, (200, 3), dtype=np.uint8)
        cfg = TrainConfig(iterations=12, warmup=6, densify_from=100, sh_degree=0,
                          deform_width=16, deform_depth=4)
        fit = Trainer(cfg).fit(frames, K, T, pts, cols)
        assert fit.deform_active, "the deformation field's optimizer stepped too"
        print("dynamo" if "torch._dynamo" in sys.modules else "clean")
        """
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "clean"
