/* The forward and backward of raster_cpu.c for one real type T (see there); included once per
 * type, with T, EXP (T's exponential), LOG and NAME (the exported name) defined. */

/* A pixel while compositing: colour, alpha and depth, and its transmittance as a running product
 * in double; a pixel's five sums and its transmittance share a cache line. */
typedef struct {
    T c[5];
    double t;
} NAME(px_t);

/* Composites the visible Gaussians into img (hw, 5). With capacity > 0, stores each fragment for
 * the backward (-2 where the boxes' area passes capacity: room for every fragment a box may hold
 * is checked once a Gaussian). Returns the fragments' number, -1 when out of memory. */
CLONES
int64_t NAME(forward)(int64_t n, int64_t n_vis, const T *tab, const int64_t *order,
                      const int64_t *boxes, int64_t w, int64_t h, T alpha_min, T alpha_max,
                      T t_min, T *img, int64_t capacity, int32_t *pid, T *alpha_out,
                      T *trans_out, int64_t *off)
{
    const int64_t hw = w * h;
    NAME(px_t) *px = calloc((size_t)(hw > 0 ? hw : 1), sizeof(NAME(px_t)));
    T *restrict pw = malloc((size_t)(w > 0 ? 2 * w : 1) * sizeof(T)), *restrict ex = pw + w;
    if (!px || !pw) {
        free(px);
        free(pw);
        return -1;
    }
    for (int64_t p = 0; p < hw; p++) px[p].t = 1.0;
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
           over the rounding of both sides): the fragment is skipped without reading its
           exponential (which vexpf clamps far below) */
        const T p_min = LOG(alpha_min / o) - (T)1e-3;
        /* the reference's row spans (_span_cells): on row y, the x where q <= q_max, widened a
           little against rounding; the exact test is below */
        const T lo = (T)255 * o;
        const T q_max = (T)2 * LOG(lo > (T)1 ? lo : (T)1) * (T)(1 + 1e-4) + (T)1e-4;
        const T half_u = (T)0.5 - u;
        if (capacity && m + (x1 - x0) * (y1 - y0) > capacity) {
            free(px);
            free(pw);
            return -2;
        }
        for (int64_t y = y0; y < y1; y++) {
            const T dy = ((T)y + (T)0.5) - v;
            const T bdy = cb * dy, cdy2 = (cc * dy) * dy;
            const T disc = bdy * bdy - ca * (cdy2 - q_max);
            const T half = (disc > (T)0 ? (T)sqrt(disc) : (T)0) / ca;
            const T mid = (u - (T)0.5) - bdy / ca;
            const int64_t xs_ = (int64_t)ceil(mid - half), xe_ = (int64_t)floor(mid + half) + 1;
            const int64_t xs = xs_ > x0 ? xs_ : x0, xe = xe_ < x1 ? xe_ : x1;
            NAME(px_t) *row = px + y * w;
            /* the row's exponents and exponentials first, in a loop without branches (the
               compiler's vector unit takes it), then the pixels one by one */
            const int nx = (int)(xe - xs); /* int and float counters: SSE2 converts those */
            const T x_first = (T)xs;
            for (int j = 0; j < nx; j++) {
                const T dx = (x_first + (T)j) + half_u; /* (T)(xs + j) + half_u: exact sums */
                const T power = (T)(-0.5) * ((ca * dx) * dx + cdy2) - bdy * dx;
                pw[j] = power;
                ex[j] = VEXP(power);
            }
            for (int j = 0; j < nx; j++) {
                NAME(px_t) *q = row + xs + j;
                const T tk = (T)q->t;
                if (!(tk >= t_min)) continue; /* behind a saturated front */
                const T power = pw[j];
                if (!(power <= (T)0) || power < p_min) continue;
                T a = o * ex[j];
                if (a > alpha_max) a = alpha_max;
                if (!(a >= alpha_min)) continue;
                const T wk = a * tk;
                q->c[0] += wk * cr;
                q->c[1] += wk * cg;
                q->c[2] += wk * cbl;
                q->c[3] += wk;
                q->c[4] += wk * cz;
                q->t *= 1.0 - (double)a;
                if (capacity) {
                    pid[m] = (int32_t)(y * w + xs + j);
                    alpha_out[m] = a;
                    trans_out[m] = tk;
                }
                m++;
            }
        }
    }
    off[n_vis] = m;
    for (int64_t p = 0; p < hw; p++)
        for (int k = 0; k < 5; k++) img[5 * p + k] = px[p].c[k];
    free(px);
    free(pw);
    return m;
}

/* Adds the gradient of sum(g_img * img) on tab to grad (zeroed by the caller), from the image
 * and the fragments the forward stored (img and g_img (hw, 5)): the closed form of the
 * reference's _Composite.backward. Returns 0, -1 when out of memory. */
CLONES
int64_t NAME(backward)(int64_t n, int64_t n_vis, const T *tab, const int64_t *order, int64_t w,
                       int64_t h, T alpha_max, const int32_t *pid, const T *alpha,
                       const T *trans, const int64_t *off, const T *img, const T *g_img, T *grad)
{
    const int64_t hw = w * h;
    /* each pixel's sum of w_k <g, v_k> over its fragments is <g, img> (total), and S_k, the part
       behind fragment k, is the total less the running sum through k (run) */
    double(*sums)[2] = malloc((size_t)(hw > 0 ? hw : 1) * sizeof *sums);
    if (!sums) return -1;
    for (int64_t p = 0; p < hw; p++) {
        const T *gp = g_img + 5 * p, *ip = img + 5 * p;
        sums[p][0] = (double)gp[0] * ip[0] + (double)gp[1] * ip[1] + (double)gp[2] * ip[2] +
                     (double)gp[3] * ip[3] + (double)gp[4] * ip[4];
        sums[p][1] = 0.0;
    }
    for (int64_t i = 0; i < n_vis; i++) {
        const int64_t g = order[i];
        const T u = tab[g], v = tab[n + g], ca = tab[2 * n + g], cb = tab[3 * n + g],
                cc = tab[4 * n + g], o = tab[5 * n + g], cr = tab[6 * n + g],
                cg = tab[7 * n + g], cbl = tab[8 * n + g], cz = tab[9 * n + g];
        T acc[10] = {0};
        /* a Gaussian's fragments ascend in pixel: its row follows without a division */
        int64_t py = off[i] < off[i + 1] ? pid[off[i]] / w : 0, row_end = (py + 1) * w;
        for (int64_t k = off[i]; k < off[i + 1]; k++) {
            const int64_t p = pid[k];
            while (p >= row_end) {
                py++;
                row_end += w;
            }
            const T a = alpha[k], tk = trans[k], wk = a * tk;
            const T *gp = g_img + 5 * p;
            const T gv = gp[0] * cr + gp[1] * cg + gp[2] * cbl + gp[3] + gp[4] * cz;
            sums[p][1] += (double)(wk * gv);
            const T s = (T)(sums[p][0] - sums[p][1]);
            const T d_raw = a < alpha_max ? tk * gv - s / ((T)1 - a) : (T)0;
            const T dx = ((T)(p - (row_end - w)) + (T)0.5) - u, dy = ((T)py + (T)0.5) - v;
            const T d_p = d_raw * a;
            acc[0] += d_p * (ca * dx + cb * dy);
            acc[1] += d_p * (cc * dy + cb * dx);
            acc[2] += (((T)(-0.5) * d_p) * dx) * dx;
            acc[3] += ((-d_p) * dx) * dy;
            acc[4] += (((T)(-0.5) * d_p) * dy) * dy;
            acc[5] += (d_raw * a) / o;
            acc[6] += wk * gp[0];
            acc[7] += wk * gp[1];
            acc[8] += wk * gp[2];
            acc[9] += wk * gp[4];
        }
        for (int j = 0; j < 10; j++) grad[j * n + g] += acc[j];
    }
    free(sums);
    return 0;
}

/* One Gaussian's projection and the intermediates its backward reads: the camera-frame centre xc,
 * the depth zs the Jacobian is taken at (1 behind the near plane), x / z and y / z (rr) and their
 * clamps to 1.3 fields of view (cl), the Jacobian's four entries J, the rotation Rq of the unit
 * quaternion q (norm qn, clamped), M = Rq diag(scale), the covariance S = M M^T (upper triangle),
 * W = J R_view and the 2D covariance (a, b; b, c) with its determinant; vis: in front of the near
 * plane, ok: the determinant's clamp passes the gradient. */
typedef struct {
    T xc[3], zs, rr[2], cl[2], J[4], Rq[9], q[4], qn, M[9], S[6], W[6], a, b, c, det;
    int vis, ok;
} NAME(proj_t);

/* The reference's project_gaussians for the Gaussian (m, q, s), into p. */
static void NAME(project_one)(const T *m, const T *q, const T *s, const T *view, const T *K,
                              int64_t w, int64_t h, T near, T eps2d, NAME(proj_t) *p)
{
    const T *R = view; /* row-major 3x4: R | t */
    for (int k = 0; k < 3; k++)
        p->xc[k] = ((R[4 * k] * m[0] + R[4 * k + 1] * m[1]) + R[4 * k + 2] * m[2]) + R[4 * k + 3];
    const T z = p->xc[2];
    p->vis = z > near;
    const T zs = p->vis ? z : (T)1;
    p->zs = zs;
    const T fx = K[0], fy = K[4];
    const T lim[2] = {(T)1.3 * ((T)0.5 * (T)w) / fx, (T)1.3 * ((T)0.5 * (T)h) / fy};
    T tt[2];
    for (int k = 0; k < 2; k++) {
        const T r = p->xc[k] / zs;
        p->rr[k] = r;
        p->cl[k] = r < -lim[k] ? -lim[k] : (r > lim[k] ? lim[k] : r);
        tt[k] = p->cl[k] * zs;
    }
    const T zs2 = zs * zs;
    p->J[0] = fx / zs;
    p->J[1] = (-fx * tt[0]) / zs2;
    p->J[2] = fy / zs;
    p->J[3] = (-fy * tt[1]) / zs2;
    /* the rotation of the normalised quaternion (w, x, y, z) */
    const T qn_raw = (T)sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3]);
    p->qn = qn_raw > (T)1e-12 ? qn_raw : (T)1e-12;
    for (int k = 0; k < 4; k++) p->q[k] = q[k] / p->qn;
    const T qw = p->q[0], qx = p->q[1], qy = p->q[2], qz = p->q[3];
    T *G = p->Rq;
    G[0] = 1 - 2 * (qy * qy + qz * qz);
    G[1] = 2 * (qx * qy - qw * qz);
    G[2] = 2 * (qx * qz + qw * qy);
    G[3] = 2 * (qx * qy + qw * qz);
    G[4] = 1 - 2 * (qx * qx + qz * qz);
    G[5] = 2 * (qy * qz - qw * qx);
    G[6] = 2 * (qx * qz - qw * qy);
    G[7] = 2 * (qy * qz + qw * qx);
    G[8] = 1 - 2 * (qx * qx + qy * qy);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) p->M[3 * i + j] = G[3 * i + j] * s[j];
    /* the 3D covariance M M^T (upper triangle: 00 01 02 11 12 22) */
    const T *M = p->M;
    int e = 0;
    for (int i = 0; i < 3; i++)
        for (int j = i; j < 3; j++, e++)
            p->S[e] = (M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1]) + M[3 * i + 2] * M[3 * j + 2];
    /* W = J R_view (2x3): J's rows are (J0, 0, J1) and (0, J2, J3) */
    for (int k = 0; k < 3; k++) {
        p->W[k] = p->J[0] * R[k] + p->J[1] * R[8 + k];
        p->W[3 + k] = p->J[2] * R[4 + k] + p->J[3] * R[8 + k];
    }
    const T *S = p->S;
    const T Sf[9] = {S[0], S[1], S[2], S[1], S[3], S[4], S[2], S[4], S[5]};
    T WS[6];
    for (int r = 0; r < 2; r++)
        for (int k = 0; k < 3; k++)
            WS[3 * r + k] = (p->W[3 * r] * Sf[k] + p->W[3 * r + 1] * Sf[3 + k]) + p->W[3 * r + 2] * Sf[6 + k];
    const T c00 = (WS[0] * p->W[0] + WS[1] * p->W[1]) + WS[2] * p->W[2];
    const T c01 = (WS[0] * p->W[3] + WS[1] * p->W[4]) + WS[2] * p->W[5];
    const T c11 = (WS[3] * p->W[3] + WS[4] * p->W[4]) + WS[5] * p->W[5];
    p->a = c00 + eps2d;
    p->b = c01;
    p->c = c11 + eps2d;
    const T det_raw = p->a * p->c - p->b * p->b;
    p->ok = det_raw >= (T)1e-12; /* the clamp's gradient passes */
    p->det = det_raw > (T)1e-12 ? det_raw : (T)1e-12;
}

typedef struct {
    T z;
    int64_t i;
} NAME(key_t);

static int NAME(by_depth)(const void *pa, const void *pb)
{
    const NAME(key_t) *a = pa, *b = pb;
    if (a->z < b->z) return -1;
    if (a->z > b->z) return 1;
    return (a->i > b->i) - (a->i < b->i); /* ties by index: a stable order */
}

/* Projects n Gaussians (means, quats, scales: (n, 3|4|3); opac (n,): the boxes' opacity) with the
 * camera view (3x4, row-major) and K (3x3): writes uv (n, 2), conic (n, 3), z (n,), radii (n,),
 * vis (n,), and, for the visible Gaussians whose box holds a pixel, front to back (depth, ties by
 * index), their indices (order) and boxes x0, x1, y0, y1 (4 each); *total: the boxes' area.
 * Returns how many Gaussians order holds, -1 when out of memory. */
int64_t NAME(project)(int64_t n, const T *means, const T *quats, const T *scales, const T *opac,
                      const T *view, const T *K, int64_t w, int64_t h, T near, T eps2d, T *uv,
                      T *conic, T *z, T *radii, uint8_t *vis, int64_t *order, int64_t *boxes,
                      int64_t *total)
{
    NAME(key_t) *keys = malloc((size_t)(n > 0 ? n : 1) * sizeof(NAME(key_t)));
    int64_t *box = malloc((size_t)(n > 0 ? n : 1) * 4 * sizeof(int64_t));
    if (!keys || !box) {
        free(keys);
        free(box);
        return -1;
    }
    const T fx = K[0], fy = K[4], cx = K[2], cy = K[5];
    int64_t nv = 0, area = 0;
    for (int64_t g = 0; g < n; g++) {
        NAME(proj_t) p;
        NAME(project_one)(means + 3 * g, quats + 4 * g, scales + 3 * g, view, K, w, h, near,
                          eps2d, &p);
        const T det = p.det, A = p.c / det, B = -p.b / det, C = p.a / det;
        conic[3 * g] = A;
        conic[3 * g + 1] = B;
        conic[3 * g + 2] = C;
        const T mid = (T)0.5 * (p.a + p.c);
        const T d = mid * mid - det;
        const T lam = mid + (T)sqrt(d > (T)0.1 ? d : (T)0.1);
        const T radius = (T)ceil((T)3 * (T)sqrt(lam));
        const T u = (fx * p.xc[0]) / p.zs + cx, v = (fy * p.xc[1]) / p.zs + cy;
        uv[2 * g] = u;
        uv[2 * g + 1] = v;
        z[g] = p.xc[2];
        const int on = (u + radius > (T)0) && (u - radius < (T)w) && (v + radius > (T)0) &&
                       (v - radius < (T)h);
        const int visible = p.vis && on && det > (T)1e-12;
        vis[g] = (uint8_t)visible;
        radii[g] = visible ? radius : (T)0;
        if (!visible) continue;
        /* the box of the ellipse outside which alpha < 1/255, inside the 3-sigma square */
        const T lo = (T)255 * opac[g];
        const T q_max = (T)2 * LOG(lo > (T)1 ? lo : (T)1);
        const T dd_ = A * C - B * B, dd = dd_ > (T)1e-30 ? dd_ : (T)1e-30;
        const T ex = (T)sqrt(q_max * C / dd) + (T)1e-3, ey = (T)sqrt(q_max * A / dd) + (T)1e-3;
        const T rx = radius < ex ? radius : ex, ry = radius < ey ? radius : ey;
        int64_t x0 = (int64_t)floor(u - rx), x1 = (int64_t)ceil(u + rx);
        int64_t y0 = (int64_t)floor(v - ry), y1 = (int64_t)ceil(v + ry);
        x0 = x0 < 0 ? 0 : (x0 > w ? w : x0);
        x1 = x1 < 0 ? 0 : (x1 > w ? w : x1);
        y0 = y0 < 0 ? 0 : (y0 > h ? h : y0);
        y1 = y1 < 0 ? 0 : (y1 > h ? h : y1);
        if (!(x1 > x0 && y1 > y0)) continue;
        keys[nv].z = p.xc[2];
        keys[nv].i = g;
        box[4 * g] = x0;
        box[4 * g + 1] = x1;
        box[4 * g + 2] = y0;
        box[4 * g + 3] = y1;
        area += (x1 - x0) * (y1 - y0);
        nv++;
    }
    qsort(keys, (size_t)nv, sizeof(NAME(key_t)), NAME(by_depth));
    for (int64_t k = 0; k < nv; k++) {
        const int64_t g = keys[k].i;
        order[k] = g;
        for (int j = 0; j < 4; j++) boxes[4 * k + j] = box[4 * g + j];
    }
    *total = area;
    free(keys);
    free(box);
    return nv;
}

/* The gradient of sum(g_uv uv + g_conic conic + g_z z) on means, quats and scales (written, not
 * added): the closed form of autograd's through the reference's project_gaussians. A Gaussian
 * without an incoming gradient gets 0. */
void NAME(project_backward)(int64_t n, const T *means, const T *quats, const T *scales,
                            const T *view, const T *K, int64_t w, int64_t h, T near, T eps2d,
                            const T *g_uv, const T *g_conic, const T *g_z, T *d_means,
                            T *d_quats, T *d_scales)
{
    const T fx = K[0], fy = K[4];
    const T *R = view;
    for (int64_t g = 0; g < n; g++) {
        const T gu = g_uv[2 * g], gv = g_uv[2 * g + 1], gA = g_conic[3 * g],
                gB = g_conic[3 * g + 1], gC = g_conic[3 * g + 2], gz = g_z[g];
        T *dm = d_means + 3 * g, *dq = d_quats + 4 * g, *ds = d_scales + 3 * g;
        if (gu == 0 && gv == 0 && gA == 0 && gB == 0 && gC == 0 && gz == 0) {
            dm[0] = dm[1] = dm[2] = ds[0] = ds[1] = ds[2] = 0;
            dq[0] = dq[1] = dq[2] = dq[3] = 0;
            continue;
        }
        NAME(proj_t) p;
        NAME(project_one)(means + 3 * g, quats + 4 * g, scales + 3 * g, view, K, w, h, near,
                          eps2d, &p);
        const T det = p.det, det2 = det * det;
        /* conic = (c, -b, a) / det */
        const T g_det = p.ok ? ((-gA * p.c + gB * p.b) - gC * p.a) / det2 : (T)0;
        const T ga = gC / det + g_det * p.c, gc = gA / det + g_det * p.a;
        const T gb = -gB / det + g_det * ((T)-2 * p.b);
        /* cov2 = W S W^T, read at 00, 01 and 11: Gs = G + G^T = [[2ga, gb], [gb, 2gc]] */
        const T Gs[4] = {2 * ga, gb, gb, 2 * gc};
        const T *S = p.S, *Wm = p.W;
        const T Sf[9] = {S[0], S[1], S[2], S[1], S[3], S[4], S[2], S[4], S[5]};
        T GW[6]; /* Gs W */
        for (int r = 0; r < 2; r++)
            for (int k = 0; k < 3; k++) GW[3 * r + k] = Gs[2 * r] * Wm[k] + Gs[2 * r + 1] * Wm[3 + k];
        T dW[6]; /* Gs W S */
        for (int r = 0; r < 2; r++)
            for (int k = 0; k < 3; k++)
                dW[3 * r + k] = (GW[3 * r] * Sf[k] + GW[3 * r + 1] * Sf[3 + k]) + GW[3 * r + 2] * Sf[6 + k];
        T dSs[9]; /* dS + dS^T = W^T Gs W */
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) dSs[3 * i + j] = Wm[i] * GW[j] + Wm[3 + i] * GW[3 + j];
        const T *M = p.M, *G = p.Rq;
        T dR[9];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                const T dM = (dSs[3 * i] * M[j] + dSs[3 * i + 1] * M[3 + j]) + dSs[3 * i + 2] * M[6 + j];
                dR[3 * i + j] = dM * scales[3 * g + j];
                if (i == 0) ds[j] = 0;
                ds[j] += dM * G[3 * i + j];
            }
        const T qw = p.q[0], qx = p.q[1], qy = p.q[2], qz = p.q[3];
        T dqh[4];
        dqh[0] = 2 * (((((-qz * dR[1] + qy * dR[2]) + qz * dR[3]) - qx * dR[5]) - qy * dR[6]) + qx * dR[7]);
        dqh[1] = 2 * (((((((qy * dR[1] + qz * dR[2]) + qy * dR[3]) - 2 * qx * dR[4]) - qw * dR[5]) + qz * dR[6]) + qw * dR[7]) - 2 * qx * dR[8]);
        dqh[2] = 2 * (((((((-2 * qy * dR[0] + qx * dR[1]) + qw * dR[2]) + qx * dR[3]) + qz * dR[5]) - qw * dR[6]) + qz * dR[7]) - 2 * qy * dR[8]);
        dqh[3] = 2 * (((((((-2 * qz * dR[0] - qw * dR[1]) + qx * dR[2]) + qw * dR[3]) - 2 * qz * dR[4]) + qy * dR[5]) + qx * dR[6]) + qy * dR[7]);
        const T dot = ((p.q[0] * dqh[0] + p.q[1] * dqh[1]) + p.q[2] * dqh[2]) + p.q[3] * dqh[3];
        const int unit = p.qn > (T)1e-12;
        for (int k = 0; k < 4; k++) dq[k] = unit ? (dqh[k] - p.q[k] * dot) / p.qn : dqh[k] / p.qn;
        /* W = J R_view */
        const T dJ0 = (dW[0] * R[0] + dW[1] * R[1]) + dW[2] * R[2];
        const T dJ1 = (dW[0] * R[8] + dW[1] * R[9]) + dW[2] * R[10];
        const T dJ2 = (dW[3] * R[4] + dW[4] * R[5]) + dW[5] * R[6];
        const T dJ3 = (dW[3] * R[8] + dW[4] * R[9]) + dW[5] * R[10];
        const T zs = p.zs, zs2 = zs * zs, zs3 = zs2 * zs;
        const T tt0 = p.cl[0] * zs, tt1 = p.cl[1] * zs;
        T dzs = -dJ0 * fx / zs2 - dJ2 * fy / zs2;
        const T dtx = dJ1 * (-fx) / zs2, dty = dJ3 * (-fy) / zs2;
        dzs += dJ1 * ((T)2 * fx * tt0) / zs3 + dJ3 * ((T)2 * fy * tt1) / zs3;
        const T lim[2] = {(T)1.3 * ((T)0.5 * (T)w) / fx, (T)1.3 * ((T)0.5 * (T)h) / fy};
        T dxc[3] = {0, 0, 0};
        const T dt[2] = {dtx, dty};
        for (int k = 0; k < 2; k++) { /* t_k = clamp(xc_k / zs) zs */
            dzs += dt[k] * p.cl[k];
            const int inside = p.rr[k] >= -lim[k] && p.rr[k] <= lim[k]; /* clamp passes */
            const T dr = inside ? dt[k] * zs : (T)0;
            dxc[k] += dr / zs;
            dzs += -dr * p.xc[k] / zs2;
        }
        /* u = fx xc0 / zs + cx, v = fy xc1 / zs + cy */
        dxc[0] += gu * fx / zs;
        dxc[1] += gv * fy / zs;
        dzs += -(gu * (fx * p.xc[0]) + gv * (fy * p.xc[1])) / zs2;
        dxc[2] = gz + (p.vis ? dzs : (T)0);
        for (int k = 0; k < 3; k++)
            dm[k] = (R[k] * dxc[0] + R[4 + k] * dxc[1]) + R[8 + k] * dxc[2];
    }
}

/* The real SH basis of degree <= 3 (geot2v.splat.sh's, in its order, with its normalisations cs:
 * C0, C1, C2[5], C3[7]) at unit direction d, and its derivatives in d's components (db: 16 x 3).
 * Returns the basis' size. */
static int NAME(sh_basis)(int deg, const T *cs, const T *d, T *b, T *db)
{
    const T x = d[0], y = d[1], z = d[2];
    const T C0 = cs[0], C1 = cs[1], *C2 = cs + 2, *C3 = cs + 7;
    for (int k = 0; k < 48; k++) db[k] = 0;
    b[0] = C0;
    if (deg < 1) return 1;
    b[1] = -C1 * y, db[3 * 1 + 1] = -C1;
    b[2] = C1 * z, db[3 * 2 + 2] = C1;
    b[3] = -C1 * x, db[3 * 3 + 0] = -C1;
    if (deg < 2) return 4;
    const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
    b[4] = C2[0] * xy, db[12] = C2[0] * y, db[13] = C2[0] * x;
    b[5] = C2[1] * yz, db[16] = C2[1] * z, db[17] = C2[1] * y;
    b[6] = C2[2] * ((2 * zz - xx) - yy);
    db[18] = -2 * C2[2] * x, db[19] = -2 * C2[2] * y, db[20] = 4 * C2[2] * z;
    b[7] = C2[3] * xz, db[21] = C2[3] * z, db[23] = C2[3] * x;
    b[8] = C2[4] * (xx - yy), db[24] = 2 * C2[4] * x, db[25] = -2 * C2[4] * y;
    if (deg < 3) return 9;
    b[9] = C3[0] * y * (3 * xx - yy);
    db[27] = 6 * C3[0] * xy, db[28] = C3[0] * (3 * xx - 3 * yy);
    b[10] = C3[1] * xy * z;
    db[30] = C3[1] * yz, db[31] = C3[1] * xz, db[32] = C3[1] * xy;
    b[11] = C3[2] * y * ((4 * zz - xx) - yy);
    db[33] = -2 * C3[2] * xy, db[34] = C3[2] * ((4 * zz - xx) - 3 * yy), db[35] = 8 * C3[2] * yz;
    b[12] = C3[3] * z * ((2 * zz - 3 * xx) - 3 * yy);
    db[36] = -6 * C3[3] * xz, db[37] = -6 * C3[3] * yz, db[38] = C3[3] * ((6 * zz - 3 * xx) - 3 * yy);
    b[13] = C3[4] * x * ((4 * zz - xx) - yy);
    db[39] = C3[4] * ((4 * zz - 3 * xx) - yy), db[40] = -2 * C3[4] * xy, db[41] = 8 * C3[4] * xz;
    b[14] = C3[5] * z * (xx - yy);
    db[42] = 2 * C3[5] * xz, db[43] = -2 * C3[5] * yz, db[44] = C3[5] * (xx - yy);
    b[15] = C3[6] * x * (xx - 3 * yy);
    db[45] = C3[6] * (3 * xx - 3 * yy), db[46] = -6 * C3[6] * xy;
    return 16;
}

/* The unit direction from the camera centre of view (3x4: R | t; the centre -R^T t) to m, and the
 * distance before its clamp at 1e-12. */
static void NAME(view_dir)(const T *m, const T *view, T *d, T *norm)
{
    T dir[3];
    for (int k = 0; k < 3; k++) {
        const T c = -((view[k] * view[3] + view[4 + k] * view[7]) + view[8 + k] * view[11]);
        dir[k] = m[k] - c;
    }
    const T nr = (T)sqrt((dir[0] * dir[0] + dir[1] * dir[1]) + dir[2] * dir[2]);
    *norm = nr;
    const T n = nr > (T)1e-12 ? nr : (T)1e-12;
    for (int k = 0; k < 3; k++) d[k] = dir[k] / n;
}

/* geot2v.splat.render.view_colors: each Gaussian's colour seen from view, max(SH(d) + 0.5, 0),
 * from its k_sh >= (deg + 1)^2 coefficients (n, k_sh, 3); cs: see sh_basis. */
void NAME(view_colors)(int64_t n, const T *means, const T *sh, int64_t k_sh, int64_t deg,
                       const T *cs, const T *view, T *colors)
{
    for (int64_t g = 0; g < n; g++) {
        T d[3], nr, b[16], db[48];
        NAME(view_dir)(means + 3 * g, view, d, &nr);
        const int kb = NAME(sh_basis)((int)deg, cs, d, b, db);
        const T *s = sh + 3 * k_sh * g;
        for (int c = 0; c < 3; c++) {
            T v = 0;
            for (int k = 0; k < kb; k++) v += b[k] * s[3 * k + c];
            v += (T)0.5;
            colors[3 * g + c] = v > (T)0 ? v : (T)0;
        }
    }
}

/* The gradient of sum(g_col colors) on means and sh (written; sh's unused coefficients get 0). */
void NAME(view_colors_backward)(int64_t n, const T *means, const T *sh, int64_t k_sh, int64_t deg,
                                const T *cs, const T *view, const T *g_col, T *d_means,
                                T *d_sh)
{
    for (int64_t g = 0; g < n; g++) {
        T d[3], nr, b[16], db[48];
        NAME(view_dir)(means + 3 * g, view, d, &nr);
        const int kb = NAME(sh_basis)((int)deg, cs, d, b, db);
        const T *s = sh + 3 * k_sh * g;
        T *ds = d_sh + 3 * k_sh * g, gc[3], gd[3] = {0, 0, 0};
        for (int64_t k = 0; k < 3 * k_sh; k++) ds[k] = 0;
        for (int c = 0; c < 3; c++) { /* the clamp at 0 passes where SH + 0.5 >= 0 */
            T v = 0;
            for (int k = 0; k < kb; k++) v += b[k] * s[3 * k + c];
            gc[c] = v + (T)0.5 >= (T)0 ? g_col[3 * g + c] : (T)0;
        }
        for (int k = 0; k < kb; k++)
            for (int c = 0; c < 3; c++) {
                ds[3 * k + c] = gc[c] * b[k];
                for (int j = 0; j < 3; j++) gd[j] += gc[c] * s[3 * k + c] * db[3 * k + j];
            }
        /* d = dir / max(|dir|, 1e-12) */
        T *dm = d_means + 3 * g;
        if (nr > (T)1e-12) {
            const T dot = (d[0] * gd[0] + d[1] * gd[1]) + d[2] * gd[2];
            for (int j = 0; j < 3; j++) dm[j] = (gd[j] - d[j] * dot) / nr;
        } else {
            for (int j = 0; j < 3; j++) dm[j] = gd[j] / (T)1e-12;
        }
    }
}

/* ------------------------------------------------------------------ the fit's photometric loss */

/* y = the zero-padded "same" correlation of the (h, w, c) image x with the k taps along rows,
 * then along columns (geot2v.metrics.image.conv_blur's order, each output's taps in ascending
 * order); tmp holds the row pass. Each tap is one contiguous multiply-add over a row (or the
 * image), which vectorises. y may be x. */
CLONES
static void NAME(blur_hwc)(const T *x, T *tmp, T *y, int64_t h, int64_t w, int64_t c,
                           const T *taps, int64_t k)
{
    const int64_t r = k / 2, row = w * c;
    for (int64_t i = 0; i < h; i++) {
        const T *src = x + i * row;
        T *dst = tmp + i * row;
        for (int64_t q = 0; q < row; q++) dst[q] = 0;
        for (int64_t t = 0; t < k; t++) {
            const int64_t off = t - r, j0 = off < 0 ? -off : 0, j1 = off > 0 ? w - off : w;
            const T tap = taps[t], *s = src + off * c;
            for (int64_t q = j0 * c; q < j1 * c; q++) dst[q] += tap * s[q];
        }
    }
    for (int64_t i = 0; i < h; i++) {
        T *o = y + i * row;
        for (int64_t q = 0; q < row; q++) o[q] = 0;
        const int64_t t0 = r - i > 0 ? r - i : 0, t1 = h + r - i < k ? h + r - i : k;
        for (int64_t t = t0; t < t1; t++) {
            const T *s = tmp + (i + t - r) * row, tap = taps[t];
            for (int64_t q = 0; q < row; q++) o[q] += tap * s[q];
        }
    }
}

/* The fit's loss of n (h, w, 3) renders a against their targets b (geot2v.splat.train's
 * photometric_loss): loss[i] = (1 - lam) mean|a - b| + lam (1 - mean SSIM), l1[i] its mean |a - b|.
 * SSIM as geot2v.metrics.image._ssim_terms (the five local moments under the blur, C1 and C2 of
 * images in [0, 1]). coef (n, 3, h * w * 3) receives what the backward blurs: per value ds/dmu_a,
 * ds/dE[a^2] and ds/dE[ab] (geot2v.metrics.image._MeanSSIM), each times s over the image's value
 * count. work: 6 * h * w * 3 values (the five moments' planes and the blur's row pass). */
CLONES
void NAME(photometric_loss)(int64_t n, int64_t h, int64_t w, const T *a, const T *b,
                            const T *taps, int64_t k, T lam, T *loss, T *l1, T *coef, T *work)
{
    const int64_t m = h * w * 3;
    const T c1 = (T)(0.01 * 0.01), c2 = (T)(0.03 * 0.03), inv = (T)1 / (T)m;
    T *mu_a = work, *mu_b = work + m, *e_aa = work + 2 * m, *e_bb = work + 3 * m;
    T *e_ab = work + 4 * m, *tmp = work + 5 * m;
    for (int64_t i = 0; i < n; i++) {
        const T *ai = a + i * m, *bi = b + i * m;
        T *g_mu = coef + i * 3 * m, *g_aa = g_mu + m, *g_ab = g_mu + 2 * m;
        for (int64_t v = 0; v < m; v++) {
            const T x = ai[v], y = bi[v];
            mu_a[v] = x;
            mu_b[v] = y;
            e_aa[v] = x * x;
            e_bb[v] = y * y;
            e_ab[v] = x * y;
        }
        /* the image's sums in double (3 h w terms), in loops of their own: a double reduction in
         * a loop keeps the loop from vectorising */
        double sum_l1 = 0, sum_s = 0;
        for (int64_t v = 0; v < m; v++) sum_l1 += ai[v] > bi[v] ? ai[v] - bi[v] : bi[v] - ai[v];
        for (int p = 0; p < 5; p++)
            NAME(blur_hwc)(work + p * m, tmp, work + p * m, h, w, 3, taps, k);
        for (int64_t v = 0; v < m; v++) {
            const T mab = mu_a[v] * mu_b[v], maa = mu_a[v] * mu_a[v], mbb = mu_b[v] * mu_b[v];
            const T n1 = 2 * mab + c1, n2 = 2 * (e_ab[v] - mab) + c2;
            const T d1 = (maa + mbb) + c1, d2 = ((e_aa[v] - maa) + (e_bb[v] - mbb)) + c2;
            const T s = (n1 * n2) / (d1 * d2), q = s * inv;
            tmp[v] = s;
            g_mu[v] = 2 * q * (mu_b[v] * (1 / n1 - 1 / n2) + mu_a[v] * (1 / d2 - 1 / d1));
            g_aa[v] = -q / d2;
            g_ab[v] = 2 * q / n2;
        }
        for (int64_t v = 0; v < m; v++) sum_s += tmp[v];
        l1[i] = (T)(sum_l1 / (double)m);
        loss[i] = (1 - lam) * l1[i] + lam * (1 - (T)(sum_s / (double)m));
    }
}

/* d loss / d a of photometric_loss, given d(sum_i g[i] loss[i]): g[i] ((1 - lam) sign(a - b) / m
 * - lam (B(g_mu) + 2 a B(g_aa) + b B(g_ab))), B the blur with the taps reversed (the adjoint of
 * the zero-padded correlation). coef is blurred in place; work: h * w * 3 values. */
CLONES
void NAME(photometric_loss_backward)(int64_t n, int64_t h, int64_t w, const T *a, const T *b,
                                     const T *rtaps, int64_t k, T lam, const T *g, T *coef,
                                     T *grad, T *work)
{
    const int64_t m = h * w * 3;
    const T inv = (T)1 / (T)m;
    for (int64_t i = 0; i < n; i++) {
        const T *ai = a + i * m, *bi = b + i * m;
        T *g_mu = coef + i * 3 * m, *g_aa = g_mu + m, *g_ab = g_mu + 2 * m, *gi = grad + i * m;
        for (int p = 0; p < 3; p++)
            NAME(blur_hwc)(g_mu + p * m, work, g_mu + p * m, h, w, 3, rtaps, k);
        const T gl1 = g[i] * (1 - lam) * inv, gs = g[i] * lam;
        for (int64_t v = 0; v < m; v++) {
            const T x = ai[v], y = bi[v];
            const T sign = x > y ? (T)1 : x < y ? (T)-1 : (T)0;
            gi[v] = gl1 * sign - gs * ((g_mu[v] + 2 * x * g_aa[v]) + y * g_ab[v]);
        }
    }
}
