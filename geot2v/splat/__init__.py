"""Gaussian splatting: parameters, rasterizers (pure-PyTorch reference, gsplat CUDA fast path),
the DeformableGS deformation field and trainer (A6), and the static proxies (MedianGS, mean)."""
