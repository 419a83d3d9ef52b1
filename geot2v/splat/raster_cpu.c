/* The CPU rasterizer, forward and backward, as plain loops (geot2v.splat.raster_cpu): view colours,
 * projection and compositing.
 *
 * The expressions of the PyTorch reference (geot2v/splat/render.py: view_colors;
 * geot2v/splat/raster_torch.py: project_gaussians, rasterize's screen boxes, _span_cells,
 * _counting, _Composite), so that the two agree to float rounding; what differs is how the
 * fragments are found, the transmittance kept, the exponential taken (vexpf below) and the sum
 * behind a fragment read in the backward (from the image). The reference builds every fragment as
 * a tensor row, sorts them by (pixel, depth) and composites with segmented scans; here the visible
 * Gaussians come front to back (project's order: depth, ties by index) and each one visits the
 * pixels of its screen box row by row, so every pixel sees its fragments front to back without a
 * sort, keeps its transmittance as a running product in double (the reference: the exponential of
 * a float64 sum of logarithms, equal to rounding) and takes no more fragments once it falls under
 * t_min.
 *
 * Layouts: tab is (10, n) row-major, one column a Gaussian: u, v, conic a, b, c, opacity, r, g, b,
 * depth. img and g_img are (h * w, 5): r, g, b, alpha, depth of a pixel side by side. A stored
 * fragment is its pixel, its alpha and the transmittance in front of it, Gaussian after Gaussian
 * in depth order and pixel-ascending inside each (off[i] .. off[i + 1] are visible Gaussian i's).
 *
 * raster_cpu_body.h holds the functions, written once for a real type T; here they are made for
 * float (the fits) and double (the gradient checks). Compiled with -ffp-contract=off (no fused
 * multiply-adds: the reference rounds every product) and -fno-trapping-math (which lets the
 * compiler vectorise vexpf's clamps; no value changes).
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* The loops that vectorise (the compositing's, the loss's) are built twice on x86-64, for AVX2 and
 * for the baseline, and the loader picks one by the CPU it runs on. Both compute the same bits:
 * without fused multiply-adds (-ffp-contract=off) and without reassociated sums, a wider vector
 * only does more of the same element-wise operations at once (tests/geot2v/splat/test_raster_cpu.py
 * holds a build without the AVX2 copies to the same bits). GEOT2V_NO_CLONES builds the baseline
 * alone. */
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__has_attribute) && \
    !defined(GEOT2V_NO_CLONES) /* the loader's choice is an ifunc: glibc's */
#if __has_attribute(target_clones)
#define CLONES __attribute__((target_clones("avx2", "default")))
#endif
#endif
#ifndef CLONES
#define CLONES
#endif

/* exp(x) in float for x in [-87, 0] (clamped there: the compositing reads no exponential below
 * log(1/255)): x = k ln 2 + r with |r| <= ln 2 / 2 (Cody and Waite's two-part ln 2), exp(r) by
 * Cephes' degree-7 polynomial, 2^k through the exponent bits; within 1 ulp of glibc's expf over
 * the range (tests/geot2v/splat/test_raster_cpu.py), and written without branches or calls so that
 * a loop of it vectorises. */
static inline float vexpf(float x)
{
    x = x < -87.0f ? -87.0f : x;
    x = x > 0.0f ? 0.0f : x;
    const float kf = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f; /* round(x / ln 2) */
    const float r = (x - kf * 0.693359375f) - kf * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = (p * (r * r) + r) + 1.0f;
    const uint32_t bits = (uint32_t)((int32_t)kf + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

#define T float
#define EXP expf
#define VEXP vexpf
#define LOG logf
#define NAME(f) f##_f32
#include "raster_cpu_body.h"
#undef T
#undef EXP
#undef VEXP
#undef LOG
#undef NAME

#define T double
#define EXP exp
#define VEXP exp
#define LOG log
#define NAME(f) f##_f64
#include "raster_cpu_body.h"

/* vexpf over n values (the tests' handle on it) */
void exp_f32(int64_t n, const float *x, float *out)
{
    for (int64_t i = 0; i < n; i++) out[i] = vexpf(x[i]);
}
