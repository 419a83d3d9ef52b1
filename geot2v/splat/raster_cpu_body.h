/* The forward and backward of raster_cpu.c for one real type T (see there); included once per
 * type, with T, EXP (T's exponential), LOG and NAME (the exported name) defined. */

/* Composites the visible Gaussians into img (zeroed by the caller). With capacity > 0, stores each
 * fragment for the backward (at most capacity: -2 beyond). Returns the fragments' number, -1 when
 * out of memory. */
int64_t NAME(forward)(int64_t n, int64_t n_vis, const T *tab, const int64_t *order,
                      const int64_t *boxes, int64_t w, int64_t h, T alpha_min, T alpha_max,
                      T t_min, T *img, int64_t capacity, int32_t *pid, T *alpha_out,
                      T *trans_out, int64_t *off)
{
    const int64_t hw = w * h;
    double *trans = malloc((size_t)hw * sizeof(double)); /* each pixel's, as a running product */
    if (!trans) return -1;
    for (int64_t p = 0; p < hw; p++) trans[p] = 1.0;
    T *out_r = img, *out_g = img + hw, *out_b = img + 2 * hw, *out_a = img + 3 * hw,
      *out_z = img + 4 * hw;
    int64_t m = 0;
    for (int64_t i = 0; i < n_vis; i++) {
        off[i] = m;
        const int64_t g = order[i];
        const T u = tab[g], v = tab[n + g], ca = tab[2 * n + g], cb = tab[3 * n + g],
                cc = tab[4 * n + g], o = tab[5 * n + g], cr = tab[6 * n + g],
                cg = tab[7 * n + g], cbl = tab[8 * n + g], cz = tab[9 * n + g];
        const int64_t x0 = boxes[4 * i], x1 = boxes[4 * i + 1], y0 = boxes[4 * i + 2],
                      y1 = boxes[4 * i + 3];
        /* below this exponent alpha = o exp(power) is surely under alpha_min (a margin of 1e-3
           over the rounding of both sides): no exponential is taken there */
        const T p_min = LOG(alpha_min / o) - (T)1e-3;
        /* the reference's row spans (_span_cells): on row y, the x where q <= q_max, widened a
           little against rounding; the exact test is below */
        const T lo = (T)255 * o;
        const T q_max = (T)2 * LOG(lo > (T)1 ? lo : (T)1) * (T)(1 + 1e-4) + (T)1e-4;
        const T half_u = (T)0.5 - u;
        for (int64_t y = y0; y < y1; y++) {
            const T dy = ((T)y + (T)0.5) - v;
            const T bdy = cb * dy, cdy2 = (cc * dy) * dy;
            const T disc = bdy * bdy - ca * (cdy2 - q_max);
            const T half = (disc > (T)0 ? (T)sqrt(disc) : (T)0) / ca;
            const T mid = (u - (T)0.5) - bdy / ca;
            const int64_t xs_ = (int64_t)ceil(mid - half), xe_ = (int64_t)floor(mid + half) + 1;
            const int64_t xs = xs_ > x0 ? xs_ : x0, xe = xe_ < x1 ? xe_ : x1;
            for (int64_t x = xs; x < xe; x++) {
                const int64_t p = y * w + x;
                const T tk = (T)trans[p];
                if (!(tk >= t_min)) continue; /* behind a saturated front */
                const T dx = (T)x + half_u;
                const T power = (T)(-0.5) * ((ca * dx) * dx + cdy2) - bdy * dx;
                if (!(power <= (T)0) || power < p_min) continue;
                T a = o * EXP(power);
                if (a > alpha_max) a = alpha_max;
                if (!(a >= alpha_min)) continue;
                const T wk = a * tk;
                out_r[p] += wk * cr;
                out_g[p] += wk * cg;
                out_b[p] += wk * cbl;
                out_a[p] += wk;
                out_z[p] += wk * cz;
                trans[p] *= 1.0 - (double)a;
                if (capacity) {
                    if (m >= capacity) {
                        free(trans);
                        return -2;
                    }
                    pid[m] = (int32_t)p;
                    alpha_out[m] = a;
                    trans_out[m] = tk;
                }
                m++;
            }
        }
    }
    off[n_vis] = m;
    free(trans);
    return m;
}

/* Adds the gradient of sum(g_img * img) on tab to grad (zeroed by the caller), from the fragments
 * the forward stored: the closed form of the reference's _Composite.backward. Returns 0, -1 when
 * out of memory. */
int64_t NAME(backward)(int64_t n, int64_t n_vis, const T *tab, const int64_t *order, int64_t w,
                       int64_t h, T alpha_max, const int32_t *pid, const T *alpha,
                       const T *trans, const int64_t *off, const T *g_img, T *grad)
{
    const int64_t hw = w * h;
    const T *g_r = g_img, *g_g = g_img + hw, *g_b = g_img + 2 * hw, *g_a = g_img + 3 * hw,
            *g_z = g_img + 4 * hw;
    double *total = calloc((size_t)hw, sizeof(double));
    double *run = calloc((size_t)hw, sizeof(double));
    if (!total || !run) {
        free(total);
        free(run);
        return -1;
    }
    /* each pixel's sum of w_k <g, v_k>: S_k is the part of it behind fragment k */
    for (int64_t i = 0; i < n_vis; i++) {
        const int64_t g = order[i];
        const T cr = tab[6 * n + g], cg = tab[7 * n + g], cbl = tab[8 * n + g],
                cz = tab[9 * n + g];
        for (int64_t k = off[i]; k < off[i + 1]; k++) {
            const int64_t p = pid[k];
            const T gv = g_r[p] * cr + g_g[p] * cg + g_b[p] * cbl + g_a[p] + g_z[p] * cz;
            total[p] += (double)((alpha[k] * trans[k]) * gv);
        }
    }
    for (int64_t i = 0; i < n_vis; i++) {
        const int64_t g = order[i];
        const T u = tab[g], v = tab[n + g], ca = tab[2 * n + g], cb = tab[3 * n + g],
                cc = tab[4 * n + g], o = tab[5 * n + g], cr = tab[6 * n + g],
                cg = tab[7 * n + g], cbl = tab[8 * n + g], cz = tab[9 * n + g];
        T acc[10] = {0};
        for (int64_t k = off[i]; k < off[i + 1]; k++) {
            const int64_t p = pid[k];
            const T a = alpha[k], tk = trans[k], wk = a * tk;
            const T gv = g_r[p] * cr + g_g[p] * cg + g_b[p] * cbl + g_a[p] + g_z[p] * cz;
            run[p] += (double)(wk * gv);
            const T s = (T)(total[p] - run[p]);
            const T d_raw = a < alpha_max ? tk * gv - s / ((T)1 - a) : (T)0;
            const int64_t py = p / w;
            const T dx = ((T)(p - py * w) + (T)0.5) - u, dy = ((T)py + (T)0.5) - v;
            const T d_p = d_raw * a;
            acc[0] += d_p * (ca * dx + cb * dy);
            acc[1] += d_p * (cc * dy + cb * dx);
            acc[2] += (((T)(-0.5) * d_p) * dx) * dx;
            acc[3] += ((-d_p) * dx) * dy;
            acc[4] += (((T)(-0.5) * d_p) * dy) * dy;
            acc[5] += (d_raw * a) / o;
            acc[6] += wk * g_r[p];
            acc[7] += wk * g_g[p];
            acc[8] += wk * g_b[p];
            acc[9] += wk * g_z[p];
        }
        for (int j = 0; j < 10; j++) grad[j * n + g] += acc[j];
    }
    free(total);
    free(run);
    return 0;
}
