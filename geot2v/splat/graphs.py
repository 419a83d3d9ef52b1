"""CUDA graphs for the fit's step (``TrainConfig.cuda_graphs``): its forward and backward replayed.

One clip fitted alone is bound by the host, not the GPU: each iteration dispatches a few hundred
small operations, and the host's cost per operation sets the pace (benchmarks/RESULTS.md, 2026-12-14
to 2026-12-17). ``torch.cuda.make_graphed_callables`` captures a callable's forward and its backward
as two CUDA graphs behind one autograd node, so the step (deformed Gaussians, render with the
fixed-capacity tile lists of :mod:`geot2v.splat.isect`, loss) then costs two graph launches and a
few copies. Measured on an H200 (2026-12-17), the anchor clip's fit: 71.8 s eager, 38.8 s graphed.
(An earlier version captured two pieces, the deformation and the loss, around the eager rasterizer;
on the GPU the deformation piece's backward capture failed, "operation would make the legacy stream
depend on a capturing blocking stream", while the whole step captured and ran: one piece it is.)

No garbage is collected during a capture (:func:`no_collection_during_capture`): a collection there
destroyed an earlier capture's graphs mid-capture and invalidated it, between iterations 2,000 and
3,000 of a graphed single-clip fit on an H100.

A capture holds for the shapes, dtypes, autocast state and parameter tensors it was made with:
:class:`GraphCache` keeps the last capture and captures again when any of those changes (after a
densification, an opacity reset, a new SH band, the deformation's start, a new tile capacity: ~100
times in an A6 fit). A capture runs ``warmup`` forward and backward passes on a side stream, which
compute and discard gradients (they touch no ``.grad`` and no optimizer state). Replays run the
captured kernels on the same data, so a graphed fit follows the eager one
(``tests/geot2v/splat/test_gpu.py``).
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Callable, Hashable, Sequence

import torch


@contextlib.contextmanager
def no_collection_during_capture():
    """Collect the garbage before a capture and none during it. An earlier capture's graphs die with
    the autograd graph of the iterations that replayed them, which reference cycles keep alive until
    the cyclic collector runs; a collection that runs inside a capture destroys them there, and a
    CUDA graph's ``reset`` is not permitted while a stream captures: the destructor only warns
    ("operation not permitted when stream is capturing (function reset)"), but the capture is
    invalidated and fails later ("operation failed due to a previous error during capture")."""
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


class GraphCache:
    """The last CUDA-graph capture of one callable (CUDA tensors), replayed while its inputs keep
    their signature.

    ``run(fn, args, key)`` returns ``fn(*args)``'s outputs, differentiable in ``args`` as eager
    autograd would be. ``args`` are tensors: leaf tensors that require grad (parameters) are the
    graph's own inputs as they are, every other argument is copied into a placeholder of the capture
    before each replay. ``fn`` is captured when ``key`` or the arguments' signature (shapes, dtypes,
    ``requires_grad``, the identity of the parameters) or the autocast state differ from the last
    capture's; otherwise the last capture replays and ``fn`` is not called. ``captures`` counts them
    and ``capture_s`` sums their wall time (warm-up passes included; a capture ends synchronised).
    """

    def __init__(self, warmup: int = 2):
        self.warmup = warmup
        self.captures = 0
        self.capture_s = 0.0
        self._sig: tuple | None = None
        self._graphed: Callable | None = None

    @staticmethod
    def _is_param(t: torch.Tensor) -> bool:
        return t.is_leaf and t.requires_grad

    def _signature(self, args: Sequence[torch.Tensor], key: Hashable) -> tuple:
        dev = args[0].device.type
        autocast = (torch.is_autocast_enabled(dev), torch.get_autocast_dtype(dev))
        shapes = tuple(
            (tuple(a.shape), a.dtype, a.requires_grad, id(a) if self._is_param(a) else None)
            for a in args
        )
        return key, autocast, torch.backends.cuda.matmul.allow_tf32, shapes

    def run(self, fn: Callable, args: Sequence[torch.Tensor], key: Hashable = ()):
        """``fn(*args)`` through its captured graphs, captured again when the signature (shapes,
        ``key``) changes."""
        sig = self._signature(args, key)
        if sig != self._sig:
            self._graphed = self._sig = None  # the old capture's graphs and memory pool go first
            t0 = time.perf_counter()
            sample = tuple(
                a if self._is_param(a) else a.detach().clone().requires_grad_(a.requires_grad)
                for a in args
            )
            dev = args[0].device.type
            with (
                torch.autocast(
                    dev,
                    enabled=torch.is_autocast_enabled(dev),
                    dtype=torch.get_autocast_dtype(dev),
                    cache_enabled=False,
                ),
                no_collection_during_capture(),
            ):
                # (make_graphed_callables refuses autocast's weight cache)
                self._graphed = torch.cuda.make_graphed_callables(
                    fn, sample, num_warmup_iters=self.warmup, allow_unused_input=True
                )
            self._sig = sig
            self.captures += 1
            self.capture_s += time.perf_counter() - t0
        return self._graphed(*args)
