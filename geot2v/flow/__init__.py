"""Optical-flow backends behind one small protocol.

A backend is callable ``(img0, img1) -> flow`` on uint8 RGB (H,W,3) frames, returning float32
(H,W,2) forward flow (dx, dy) in pixels, and exposes ``name``, ``version`` and ``config``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from geot2v.registry import build

BACKENDS = {
    "farneback": "geot2v.flow.opencv:Farneback",
    "dis": "geot2v.flow.opencv:DIS",
    "raft": "geot2v.flow.raft:RAFTLarge",
}


class FlowBackend(Protocol):
    """The protocol of a flow backend: called on two uint8 frames, returns (H,W,2) flow in
    pixels."""

    name: str
    version: str

    def __call__(self, img0: np.ndarray, img1: np.ndarray) -> np.ndarray: ...

    def config(self) -> dict:
        """The settings that enter the flow's cache key and provenance."""


def get_flow_backend(name: str, weights_dir=None, **kw) -> FlowBackend:
    """The flow backend registered as ``name`` (farneback, dis, raft), built with ``kw`` (and
    ``weights_dir`` where it loads weights)."""
    return build("flow", BACKENDS, name, weights_dir, **kw)


def flow_pairs(backend: FlowBackend, frames: np.ndarray, pairs=None) -> np.ndarray:
    """Flow for each (i, i+1) pair start in ``pairs`` (default: all adjacent pairs)."""
    pairs = range(len(frames) - 1) if pairs is None else pairs
    return np.stack([backend(frames[i], frames[i + 1]) for i in pairs])
