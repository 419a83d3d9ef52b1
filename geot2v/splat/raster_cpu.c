/* The CPU rasterizer's compositing, forward and backward, as plain loops (geot2v.splat.raster_cpu).
 *
 * The arithmetic of the PyTorch reference (geot2v/splat/raster_torch.py: _span_cells, _counting,
 * _Composite), expression by expression and in the same order, so that the two agree to float
 * rounding; what differs is how the fragments are found and the transmittance kept. The reference
 * builds every fragment as a tensor row, sorts them by (pixel, depth) and composites with segmented
 * scans; here the visible Gaussians come front to back (the caller's stable depth order) and each
 * one visits the pixels of its screen box row by row, so every pixel sees its fragments front to
 * back without a sort, keeps its transmittance as a running product in double (the reference: the
 * exponential of a float64 sum of logarithms, equal to rounding) and takes no more fragments once
 * it falls under t_min.
 *
 * Layouts: tab is (10, n) row-major, one column a Gaussian: u, v, conic a, b, c, opacity, r, g, b,
 * depth. img and g_img are (5, h * w): r, g, b, alpha, depth. A stored fragment is its pixel, its
 * alpha and the transmittance in front of it, Gaussian after Gaussian in depth order and
 * pixel-ascending inside each (off[i] .. off[i + 1] are visible Gaussian i's).
 *
 * raster_cpu_body.h holds the two functions, written once for a real type T; here they are made
 * for float (the fits) and double (the gradient checks). Compiled with -ffp-contract=off: no fused
 * multiply-adds, since the reference rounds every product.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define T float
#define EXP expf
#define LOG logf
#define NAME(f) f##_f32
#include "raster_cpu_body.h"
#undef T
#undef EXP
#undef LOG
#undef NAME

#define T double
#define EXP exp
#define LOG log
#define NAME(f) f##_f64
#include "raster_cpu_body.h"
