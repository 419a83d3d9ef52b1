"""Fixed-capacity tile lists against their definition, overflow and capacity."""

import math

import pytest
import torch

from tests.helpers import NoHostSync


def _tile_lists_brute_force(means2d, radii, depths, tile_size, tile_width, tile_height):
    """The definition: per image, per tile (row-major), the flattened indices of the Gaussians whose
    tile box (gsplat's: floor/ceil of (centre -/+ radius) / tile size, clamped) covers it, nearest
    first, ties by index."""
    I, N = depths.shape
    lists = []
    for i in range(I):
        per_tile = [[] for _ in range(tile_width * tile_height)]
        for n in sorted(range(N), key=lambda n: (float(depths[i, n]), n)):
            if (radii[i, n] <= 0).any():
                continue
            (cx, cy), (rx, ry) = (
                (means2d[i, n] / tile_size).tolist(),
                (radii[i, n].float() / tile_size).tolist(),
            )
            xs = range(max(0, math.floor(cx - rx)), min(tile_width, math.ceil(cx + rx)))
            for ty in range(max(0, math.floor(cy - ry)), min(tile_height, math.ceil(cy + ry))):
                for tx in xs:
                    per_tile[ty * tile_width + tx].append(i * N + n)
        lists.append(per_tile)
    return lists


def _projected(I=3, N=150, W=100, H=70, seed=0):
    """Projected Gaussians as gsplat's projection gives them: centres partly off screen, integer
    per-axis radii (some 0: culled), positive depths with ties."""
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(I, N, 2, generator=g) * torch.tensor([W + 60.0, H + 60.0]) - 30
    r = (torch.rand(I, N, 2, generator=g) * 40).int()
    r[torch.rand(I, N, generator=g) < 0.2] = 0
    d = torch.rand(I, N, generator=g) * 5 + 0.1
    d[:, : N // 5] = 1.5
    return m, r, d, -(-W // 16), -(-H // 16)


@pytest.mark.parametrize("seed", [0, 1])
def test_fixed_capacity_tile_lists_are_the_definition(seed):
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected(seed=seed)
    ref = _tile_lists_brute_force(m, r, d, 16, tw, th)
    need = sum(len(t) for img in ref for t in img)
    for cap in (need, need + 1, 2 * need):  # no padding, one slot of it, half the buffer
        lists = isect_tiles_fixed(m, r, d, 16, tw, th, cap)
        assert int(lists.needed) == need
        assert lists.runs() == ref
        assert lists.offsets.dtype == lists.flatten_ids.dtype == torch.int32


def test_fixed_capacity_tile_lists_report_an_overflow_and_keep_the_first_pairs():
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected()
    ref = _tile_lists_brute_force(m, r, d, 16, tw, th)
    need = sum(len(t) for img in ref for t in img)
    lists = isect_tiles_fixed(m, r, d, 16, tw, th, need // 2)
    assert int(lists.needed) == need > len(lists.flatten_ids)
    N = m.shape[1]
    # the pairs kept are those of the Gaussians up to some flat index
    last = int(lists.flatten_ids.max())
    for img, ref_img in zip(lists.runs(), ref):
        for run, ref_run in zip(img, ref_img):
            assert run == [k for k in ref_run if k < last] or run == [
                k for k in ref_run if k <= last
            ]
    assert 0 < last < m.shape[0] * N - 1
    empty = isect_tiles_fixed(m[:, :0], r[:, :0], d[:, :0], 16, tw, th, 8)
    assert int(empty.needed) == 0 and all(t == [] for img in empty.runs() for t in img)


def test_the_tile_capacity_grows_past_a_shortfall_and_shrinks_when_idle():
    """isect.Capacity: per-Gaussian start; a count over it grows it to headroom x the count (rounded
    up to the quantum) and asks for a redraw; settle() shrinks only where headroom x the window's
    peak is under half."""
    from geot2v.splat.isect import Capacity

    cap = Capacity(1000, per_gaussian=10, headroom=1.5, quantum=100)
    assert cap.value == 10_000
    assert cap.fits(torch.tensor(9000)) and cap.fits(torch.tensor(10_000)) and cap.regrowths == 0
    assert not cap.fits(torch.tensor(10_001)) and cap.value == 15_100 and cap.regrowths == 1
    cap.settle()
    assert cap.value == 15_100  # 1.5 x 10,001 is not under half
    assert cap.fits(torch.tensor(5000))
    cap.settle()
    assert cap.value == 7500 and cap.peak_seen == 10_001  # 1.5 x 5000 < 15,100 / 2
    cap.settle()
    assert cap.value == 7500  # nothing counted since: nothing to go by


def test_the_tile_lists_need_no_host_sync():
    """isect_tiles_fixed (and its boxes) under the check a CUDA graph capture makes; the check
    itself fails on what gsplat's own intersection does (reading the pair count back to size its
    buffers)."""
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected()
    with NoHostSync():
        lists = isect_tiles_fixed(m, r, d, 16, tw, th, 4096)
    assert int(lists.needed) > 0
    with pytest.raises(AssertionError, match="_local_scalar_dense"), NoHostSync():
        torch.empty(int(lists.needed))
    with pytest.raises(AssertionError, match="index"), NoHostSync():
        m[r[..., 0] > 0]
