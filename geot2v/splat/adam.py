"""Adam for the fit on the CPU, without torch's compiler.

``torch.optim`` wraps every optimizer method in a guard that imports ``torch._dynamo`` on first use:
about 1-2 s of a fresh process on one core, a tenth of a CPU profile, for an optimizer that is never
compiled. :class:`Adam` is the same update, element for element and in the same floating-point
order as ``torch.optim.Adam``'s per-tensor loop (no weight decay, no AMSGrad), over the same
``param_groups`` and ``state`` layout, so the fit's optimizer surgery (``train._swap``) works on
either; ``tests/geot2v/splat/test_adam.py`` holds it to torch's result bit for bit. On CUDA the fit
keeps torch's fused kernel (:func:`adam`).
"""

from __future__ import annotations

import torch


class Adam:
    """Adam (Kingma & Ba) over parameter groups: ``{"params": [...], "lr": ..., **extra}`` dicts;
    per parameter ``state[p]`` holds ``step`` (a float32 scalar tensor), ``exp_avg`` and
    ``exp_avg_sq``, created at its first step."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        groups = list(params)
        if not groups:
            raise ValueError("Adam got an empty parameter list")
        if not isinstance(groups[0], dict):
            groups = [{"params": groups}]
        self.defaults = {"lr": lr, "betas": tuple(betas), "eps": eps}
        self.param_groups = [self.defaults | dict(g, params=list(g["params"])) for g in groups]
        self.state: dict = {}

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter that has a gradient."""
        for g in self.param_groups:
            beta1, beta2 = g["betas"]
            for p in g["params"]:
                if p.grad is None:
                    continue
                grad = p.grad
                st = self.state.get(p)
                if not st:
                    st = self.state[p] = {
                        "step": torch.tensor(0.0, dtype=torch.float32),
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                    }
                st["step"] += 1
                st["exp_avg"].lerp_(grad, 1 - beta1)
                st["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                n = st["step"].item()
                step_size = g["lr"] / (1 - beta1**n)
                denom = (st["exp_avg_sq"].sqrt() / (1 - beta2**n) ** 0.5).add_(g["eps"])
                p.addcdiv_(st["exp_avg"], denom, value=-step_size)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop (or zero) every parameter's gradient."""
        for g in self.param_groups:
            for p in g["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.zero_()


def adam(params, lr: float, eps: float, device: torch.device | str):
    """The fit's optimizer on ``device``: torch's fused Adam on CUDA, :class:`Adam` elsewhere."""
    if torch.device(device).type == "cuda":
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    return Adam(params, lr=lr, eps=eps)
