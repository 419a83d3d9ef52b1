"""The capture bookkeeping of the graphed step on the CPU, the CUDA calls stubbed: what is captured
again when, and that no earlier capture is destroyed while another one is being made."""

import gc

import torch

from geot2v.splat import graphs


class _Capture:
    """A stand-in for ``make_graphed_callables``: it records each capture, and its graphs, like
    CUDA's, refuse to be destroyed while a capture is in progress. Each capture's graph sits in a
    reference cycle (as the autograd graph of the iterations that replayed it does), so only the
    cyclic collector frees it."""

    capturing = False
    bad_destructions = 0
    made = 0

    class Graph:
        def __init__(self):
            self.cycle = self  # freed by the cyclic collector only

        def __del__(self):
            if _Capture.capturing:
                _Capture.bad_destructions += (
                    1  # "operation not permitted when stream is capturing (function reset)"
                )

    def __call__(self, fn, sample, num_warmup_iters=2, allow_unused_input=False):
        _Capture.capturing = True
        try:
            gc.collect()  # the collector may run at any allocation of a capture: make it run here
            graph = _Capture.Graph()
            _Capture.made += 1
        finally:
            _Capture.capturing = False

        def replay(*args, _graph=graph):
            return fn(*args)

        return replay


def test_no_earlier_capture_is_destroyed_during_a_capture(monkeypatch):
    monkeypatch.setattr(torch.cuda, "make_graphed_callables", _Capture())
    _Capture.bad_destructions = _Capture.made = 0
    cache = graphs.GraphCache()
    w = torch.ones(3, requires_grad=True)

    def step(x, w):
        return (x * w).sum()

    # a new shape is a new capture (a densification), the same one a replay
    for n in (
        4,
        4,
        5,
        5,
        6,
        4,
    ):
        x = torch.ones(n, 3)
        out = cache.run(step, (x, w), key=())
        out.backward()
    assert cache.captures == _Capture.made == 4  # 4, 5, 6, then 4 again
    assert _Capture.bad_destructions == 0
    assert gc.isenabled()  # the collector is back on after each capture


def test_without_the_guard_a_capture_destroys_an_earlier_one(monkeypatch):
    """The stand-in does detect the failure the guard prevents (the test above cannot pass by
    accident)."""
    import contextlib

    monkeypatch.setattr(torch.cuda, "make_graphed_callables", _Capture())
    monkeypatch.setattr(graphs, "no_collection_during_capture", contextlib.nullcontext)
    _Capture.bad_destructions = 0
    cache = graphs.GraphCache()
    w = torch.ones(3, requires_grad=True)
    for n in (4, 5, 6):
        cache.run(lambda x, w: (x * w).sum(), (torch.ones(n, 3), w), key=()).backward()
    assert _Capture.bad_destructions > 0
