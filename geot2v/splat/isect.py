"""Tile intersection into buffers of a fixed capacity, without a host synchronisation.

A tile rasterizer draws each 16x16 tile from the Gaussians whose screen box covers it, front to
back. gsplat builds these lists (``isect_tiles``) by counting the (Gaussian, tile) pairs, reading
the count back to the host to size its buffers, writing the pairs and sorting them by (image, tile,
depth); ``isect_offset_encode`` then finds where each tile's run starts. The read-back stops the
host every iteration until the GPU catches up, and it makes the rasterizer impossible to capture as
a CUDA graph. :func:`isect_tiles_fixed` builds the same lists into buffers of a size the caller
chose beforehand, with device operations only:

- each Gaussian's tile box and pair count as in gsplat's kernel (float32 ``floor``/``ceil`` of
  (centre -/+ radius) / tile size, clamped to the image's tiles; no pairs where a radius is 0);
- slot ``j`` of the buffer belongs to the Gaussian whose cumulative count first exceeds ``j`` (one
  ``searchsorted``) and to that Gaussian's ``j``-th tile, row by row, so the slots hold the pairs in
  the order gsplat writes them;
- a slot beyond the pair count gets the key -1, and one stable sort of the keys (gsplat's
  image | tile | depth bits) puts the padding first and the pairs in gsplat's order after it;
- tile ``t``'s run starts at the first key whose (image, tile) part is >= ``t`` (``searchsorted``).

gsplat's ``rasterize_to_pixels`` reads tile ``t`` from ``offsets[t]`` to ``offsets[t + 1]`` and the
last tile to the buffer's end, so the padding in front is never read and the images are gsplat's.
The pair count stays on the device (``needed``). Pairs beyond the capacity are dropped (those of the
last Gaussians in the order above) and ``needed > capacity`` tells that it happened: the trainer
reads the count after each render (:class:`Capacity`) and draws a render that was short again with a
larger capacity, so a fit never uses a render with pairs missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TileLists:
    """Where each tile's Gaussians are: ``offsets`` (I, tile_height, tile_width) int32 run starts
    into ``flatten_ids`` (capacity,) int32 indices into the flattened (I * N) Gaussians of the I
    images; ``needed`` is the number of (Gaussian, tile) pairs (0-d int64, on the device)."""

    offsets: torch.Tensor
    flatten_ids: torch.Tensor
    needed: torch.Tensor

    def runs(self) -> list[list[list[int]]]:
        """Per image, per tile (row-major), its Gaussians' flattened indices front to back, as the
        rasterizer reads them (tile ``t`` up to the next tile's start, the last one to the buffer's
        end)."""
        I = self.offsets.shape[0]
        starts = self.offsets.reshape(-1).tolist() + [len(self.flatten_ids)]
        ids = self.flatten_ids.tolist()
        n = len(starts) - 1
        flat = [ids[starts[k] : starts[k + 1]] for k in range(n)]
        return [flat[i * (n // I) : (i + 1) * (n // I)] for i in range(I)]


def _bits(n: int) -> int:
    """floor(log2(n)) + 1, the bit width of gsplat's image and tile fields."""
    return int(n).bit_length()


def tile_boxes(
    means2d: torch.Tensor, radii: torch.Tensor, tile_size: int, tile_width: int, tile_height: int
):
    """Each Gaussian's tiles [x0, x1) x [y0, y1) (int64, (..., N) each), empty where a radius is 0.
    (Scalar bounds only: a tensor made from host values is a copy, which a CUDA graph capture
    refuses.)"""
    drawn = (radii > 0).all(-1)
    box = []
    for axis, limit in ((0, tile_width), (1, tile_height)):
        c, r = means2d[..., axis].float() / tile_size, radii[..., axis].float() / tile_size
        lo = torch.floor(c - r).clamp(0, limit).long()
        hi = torch.ceil(c + r).clamp(0, limit).long()
        box += [lo, torch.where(drawn, hi, lo)]
    return tuple(box)


@torch.no_grad()
def isect_tiles_fixed(
    means2d: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    tile_size: int,
    tile_width: int,
    tile_height: int,
    capacity: int,
) -> TileLists:
    """The tile lists of I images' projected Gaussians, ``means2d`` (I, N, 2), ``radii`` (I, N, 2)
    (pixels; 0 = not drawn), ``depths`` (I, N) (> 0), in buffers of ``capacity`` pairs."""
    if means2d.ndim != 3 or radii.shape != means2d.shape or depths.shape != means2d.shape[:2]:
        raise ValueError(
            f"isect_tiles_fixed needs means2d and radii (I, N, 2) and depths (I, N), got "
            f"{tuple(means2d.shape)}, {tuple(radii.shape)}, {tuple(depths.shape)}"
        )
    if capacity < 1:
        raise ValueError(f"the capacity must be at least 1, got {capacity}")
    I, N = depths.shape
    dev = means2d.device
    n_tiles = tile_width * tile_height
    tile_bits, image_bits = _bits(n_tiles), _bits(I)
    if tile_bits + image_bits > 31:
        raise ValueError(
            f"{I} images of {n_tiles} tiles do not fit the 31 bits of a key's image and tile fields"
        )
    if I * N == 0:  # nothing to draw: every run is empty, at the buffer's end
        return TileLists(
            torch.full((I, tile_height, tile_width), capacity, dtype=torch.int32, device=dev),
            torch.zeros(capacity, dtype=torch.int32, device=dev),
            torch.zeros((), dtype=torch.long, device=dev),
        )
    x0, x1, y0, y1 = (
        v.reshape(-1) for v in tile_boxes(means2d, radii, tile_size, tile_width, tile_height)
    )
    w = x1 - x0
    count = w * (y1 - y0)
    end = torch.cumsum(count, 0)  # pairs of Gaussians 0..g
    needed = end[-1]
    slot = torch.arange(capacity, device=dev)
    g = torch.searchsorted(end, slot, right=True).clamp_max(I * N - 1)  # the slot's Gaussian
    used = slot < needed
    local = slot - (end[g] - count[g])  # the slot's rank among its Gaussian's tiles
    wg = w[g].clamp_min(1)
    tile = (y0[g] + local // wg) * tile_width + x0[g] + local % wg
    depth_bits = depths.reshape(-1).float().view(torch.int32).long() & 0xFFFFFFFF
    key = ((g // N) << (32 + tile_bits)) | (tile << 32) | depth_bits[g]
    key = torch.where(used, key, torch.full_like(key, -1))
    key, order = torch.sort(key, stable=True)
    flatten_ids = g[order].int()
    starts = (torch.arange(I, device=dev)[:, None] << tile_bits) | torch.arange(n_tiles, device=dev)
    offsets = (
        torch.searchsorted(key >> 32, starts.reshape(-1)).int().reshape(I, tile_height, tile_width)
    )
    return TileLists(offsets, flatten_ids, needed)


class Capacity:
    """A fit's tile-list capacity: the buffers' size, fixed between the points where it changes.

    It starts at ``per_gaussian`` pairs per Gaussian. After each render the fit asks :meth:`fits`,
    which reads that render's pair count (one scalar read: the host waits for the render, not for
    anything queued after it) and, where the count exceeds the capacity, grows it to ``headroom`` x
    the count, rounded up to a multiple of ``quantum``, and answers False: the render dropped pairs,
    and the fit draws it again before anything uses it. So no dropped pair ever reaches a loss.
    :meth:`settle`, at the fit's periodic read-back, shrinks the capacity where ``headroom`` x the
    largest count since the last settle is under half of it; growth and shrinking are both rare, so
    a CUDA graph captured around a capacity is rarely captured again."""

    def __init__(
        self,
        n_gaussians: int,
        per_gaussian: int = 16,
        headroom: float = 1.5,
        quantum: int = 1 << 15,
    ):
        self.headroom, self.quantum = headroom, quantum
        self.value = self._rounded(per_gaussian * max(n_gaussians, 1))
        self.regrowths = 0  # renders drawn again with a larger capacity
        self.peak_seen = 0  # the largest pair count of the fit
        self._window_peak = 0

    def _rounded(self, n: float) -> int:
        return max(1, -(-int(n) // self.quantum)) * self.quantum

    def fits(self, needed: torch.Tensor) -> bool:
        """Whether a render's ``needed`` pairs (0-d) fitted; if not, the capacity has grown for its
        redraw."""
        n = int(needed)
        self.peak_seen = max(self.peak_seen, n)
        self._window_peak = max(self._window_peak, n)
        if n <= self.value:
            return True
        self.value = self._rounded(self.headroom * n)
        self.regrowths += 1
        return False

    def settle(self) -> None:
        """Shrink where the counts since the last settle leave more than half of the capacity
        unused."""
        target = self._rounded(self.headroom * self._window_peak)
        if self._window_peak and 2 * target < self.value:
            self.value = target
        self._window_peak = 0
