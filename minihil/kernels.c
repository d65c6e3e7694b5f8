/* The learner's elementwise hot spots in C: LayerNorm forward/backward and the Adam step.

   Why C: in NumPy a LayerNorm over (E, B, D) = (10, 256, 256) is some seven full passes over
   2.6 MB arrays forward and a dozen backward, each a separate loop through memory; here each
   row of D values is read into L1 once and worked on there (two short passes per row). Adam is
   eleven NumPy vector operations over every weight; here one pass. The NumPy references are
   autodiff._layer_norm_rows_numpy / _layer_norm_grad_rows_numpy and optim.adam_step_numpy, and
   tests/test_kernels.py holds each of these functions against them.

   Buffers: every pointer is a flat, C-contiguous float32 array owned by the caller (NumPy);
   nothing here allocates or keeps a pointer after returning. Shapes are written (E, R, D):
   E members (1 when every row shares gamma/beta), R rows per member, D features per row; element
   (e, r, i) sits at offset (e * R + r) * D + i, and gamma/beta (E, D) at e * D + i.
   Units: none (network activations and weights). cffi releases the GIL around every call, so
   Python threads may run calls on disjoint members at the same time.
*/
#include <math.h>
#include <stddef.h>

#include "kernels.h"

/* Each loop is compiled three times, for AVX-512 (16 floats per instruction), AVX2 (8) and the
   baseline x86-64 (4), and the loader picks the version the processor runs (GCC's function
   multiversioning).
   All do the same operations in the same order: no fused multiply-add in ISO C mode. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define MH_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define MH_CLONES
#endif
#if defined(__GNUC__)
#define MH_INLINE static inline __attribute__((always_inline))  /* so that the simd loops vectorise */
#else
#define MH_INLINE static inline
#endif

/* tanh(x) within 4e-7 (7 float ulps) of NumPy's, as x P(x^2) / Q(x^2): a rational function with
   positive coefficients (so no cancellation in either polynomial), fitted on [0, 9] to tanh's
   relative error (benchmarks/fit_tanh.py: 2e-8 in exact arithmetic; the float32 roundings of
   the two Horner chains and the division make the rest). Beyond |x| = 9, tanh rounds to +-1 in
   float32 (1 - tanh(9) = 3e-8, half a float step below 1): |x| is clamped to 9 and the result
   to 1, and the rational function at 9 rounds above 1, so every |x| >= 9 gives +-1 exactly.
   The function is odd, so it is computed on a = |x| and x's sign is put back (the same bits as
   computing on x itself, where every step is odd too: negation is exact), which makes each clamp
   one-sided: one compare instead of two (the loop measured 25 % faster than the two-sided form).
   No branch, no library call, one division: the loops calling it are vectorised.
   tanh(-0) = -0; NaN stays NaN (every comparison with it is false). */
MH_INLINE float mh_tanh(float x) {
    float a = fabsf(x);
    a = a > 9.0f ? 9.0f : a;  /* so that s stays finite for huge |x| */
    float s = a * a;
    float p = 1.3354442e-08f;
    p = p * s + 2.0609032e-05f;
    p = p * s + 0.003495591f;
    p = p * s + 0.1338103f;
    p = p * s + 1.0f;
    float q = 7.776498e-07f;
    q = q * s + 0.0003285635f;
    q = q * s + 0.025876999f;
    q = q * s + 0.46714345f;
    q = q * s + 1.0f;
    float y = a * p / q;  /* slightly above 1 in places near 9 (1.0000001 at 9 itself): clamp */
    y = y > 1.0f ? 1.0f : y;
    return copysignf(y, x);
}

/* y[i] = mh_tanh(x[i]) for i in lo..hi-1 (x, y: float32 (n,), y may be x): the LayerNorm loop's
   tanh on its own, so that tests/test_kernels.py can hold it against np.tanh everywhere. */
MH_CLONES
void mh_tanh_array(long lo, long hi, const float* x, float* y) {
#pragma omp simd
    for (long i = lo; i < hi; i++) y[i] = mh_tanh(x[i]);
}

/* The mean and 1 / sqrt(var + eps) of two rows x0, x1 of D values, after adding bias (D,) to
   each when it is not NULL (in place). Two rows at once so that their sums are two independent
   chains of additions: one row's chain waits on each addition's latency, two keep the adder
   busy. Each row's sums are the same additions in the same order as one row alone (x1 may be x0,
   for a last odd row: it is then summed twice, and the bias must be NULL or added beforehand). */
MH_INLINE void mh_row_stats2(int D, float* x0, float* x1, const float* bias, float eps, float* mu0, float* mu1,
                             float* rs0, float* rs1) {
    float s0 = 0.0f, s1 = 0.0f;
    if (bias) {
#pragma omp simd reduction(+:s0, s1)
        for (int i = 0; i < D; i++) {
            x0[i] += bias[i];
            x1[i] += bias[i];
            s0 += x0[i];
            s1 += x1[i];
        }
    } else {
#pragma omp simd reduction(+:s0, s1)
        for (int i = 0; i < D; i++) {
            s0 += x0[i];
            s1 += x1[i];
        }
    }
    float m0 = s0 / (float)D, m1 = s1 / (float)D;
    float q0 = 0.0f, q1 = 0.0f;
#pragma omp simd reduction(+:q0, q1)
    for (int i = 0; i < D; i++) {
        float c0 = x0[i] - m0, c1 = x1[i] - m1;
        q0 += c0 * c0;
        q1 += c1 * c1;
    }
    *mu0 = m0;
    *mu1 = m1;
    *rs0 = 1.0f / sqrtf(q0 / (float)D + eps);
    *rs1 = 1.0f / sqrtf(q1 / (float)D + eps);
}

/* z = act(gamma * (x - mu) * rs + beta) of one row x of D values, xhat = (x - mu) * rs when
   xhat is not NULL (it may be x), and head_out = z . head_w when head_w is not NULL. */
MH_INLINE void mh_row_normalise(int D, const float* x, float mu, float rs, const float* gamma, const float* beta,
                                int act, float* xhat, float* z, const float* head_w, float* head_out) {
    if (xhat) {
#pragma omp simd
        for (int i = 0; i < D; i++) {
            float h = (x[i] - mu) * rs;
            xhat[i] = h;
            z[i] = gamma[i] * h + beta[i];
        }
    } else {
#pragma omp simd
        for (int i = 0; i < D; i++) z[i] = gamma[i] * ((x[i] - mu) * rs) + beta[i];
    }
    if (act == 1) {
#pragma omp simd
        for (int i = 0; i < D; i++) z[i] = mh_tanh(z[i]);
    } else if (act == 2) {
#pragma omp simd
        for (int i = 0; i < D; i++) z[i] = z[i] > 0.0f ? z[i] : 0.0f;
    }
    if (head_w) {
        float q = 0.0f;
#pragma omp simd reduction(+:q)
        for (int i = 0; i < D; i++) q += z[i] * head_w[i];
        *head_out = q;
    }
}

/* z = gamma * (x - mean) / sqrt(var + eps) + beta for the flat rows lo..hi-1 of (E * R) rows;
   flat row k belongs to member e = k / R.
   x, z: (E, R, D); gamma, beta: (E, D); xhat: (E, R, D) or NULL (not stored: no backward), and
   it may be x itself (each x[i] is read before xhat[i] is written); rstd: (E, R) or NULL,
   1 / sqrt(var + eps). z may not alias x.
   bias: (E, D) or NULL: when given, x += bias first, in place (a linear layer's bias, so that
   x @ W + b and the LayerNorm after it are one pass over the rows).
   act: then z = act(z): 0 none, 1 tanh (mh_tanh), 2 relu.
   head_w: (E, D) or NULL: then also head_out[k] = sum_i z[k, i] * head_w[e, i], (E, R): a
   1-unit linear layer on top (the critics' output layer, without its bias), computed while the
   row is in cache instead of as E matrix-vector products.
   Rows go in pairs of the same member (mh_row_stats2); each row's numbers do not depend on the
   pairing (tests/test_kernels.py computes rows one call each and all in one call). */
MH_CLONES
void mh_layer_norm_forward(int R, int D, long lo, long hi, float* x, const float* bias,
                           const float* gamma, const float* beta, float eps, int act, float* xhat,
                           float* rstd, float* z, const float* head_w, float* head_out) {
    long k = lo;
    while (k < hi) {
        const size_t e = (size_t)(k / R);
        const int pair = k + 1 < hi && (k + 1) / R == (long)e;  /* the next row too (same member) */
        const float* bias_e = bias ? bias + e * D : NULL;
        float* x0 = x + (size_t)k * D;
        float* x1 = pair ? x0 + D : x0;
        if (!pair && bias_e) {  /* a row alone: add its bias once, then sum it as its own pair */
#pragma omp simd
            for (int i = 0; i < D; i++) x0[i] += bias_e[i];
            bias_e = NULL;
        }
        float mu[2], rs[2];
        mh_row_stats2(D, x0, x1, bias_e, eps, &mu[0], &mu[1], &rs[0], &rs[1]);
        for (int j = 0; j <= pair; j++) {
            const size_t row = (size_t)(k + j) * D;
            if (rstd) rstd[k + j] = rs[j];
            mh_row_normalise(D, x + row, mu[j], rs[j], gamma + e * D, beta + e * D, act, xhat ? xhat + row : NULL,
                             z + row, head_w ? head_w + e * D : NULL, head_out ? head_out + k + j : NULL);
        }
        k += 1 + pair;
    }
}

/* The backward of LayerNorm followed by an activation y = act(z), for members e_lo..e_hi-1.
   act: 0 none, 1 tanh (y' = 1 - y^2), 2 relu (y' = [y > 0]).
   g, y, xhat: (E, R, D); rstd: (E, R); gamma: (E, D).
   g may be NULL when head_g and head_w are given (and dx is): the gradient then comes from the
   1-unit layer of mh_layer_norm_forward's head, g[e, r, i] = head_g[e, r] * head_w[e, i]
   (head_g: (E, R), head_w: (E, D)), first written into dx's row; and dhead_w (E, D) or NULL
   is accumulated: dhead_w[e, i] += sum_r head_g[e, r] * y[e, r, i], the head's weight gradient,
   and so is dhead_b (E,) or NULL: dhead_b[e] += sum_r head_g[e, r] (row by row), its bias's.
   dx: (E, R, D) or NULL; written (not accumulated); it may be g itself (each g[i] is read before
   dx[i] is written, as with the head above), and may alias nothing else.
   dgamma, dbeta: (E, D) or NULL; accumulated (+=), so start them at 0.
   dbias: (E, D) or NULL (only with dx); accumulated: the sum over rows of dx, the gradient of the
   bias that mh_layer_norm_forward added.
   Per row, with gz = g * act'(z) and gh = gz * gamma:
     dgamma += gz * xhat,  dbeta += gz,  dx = (gh - mean(gh) - xhat * mean(gh * xhat)) * rstd. */
MH_CLONES
void mh_layer_norm_backward(int R, int D, int e_lo, int e_hi, int act, const float* g,
                            const float* head_g, const float* head_w, float* dhead_w,
                            float* dhead_b, const float* y, const float* xhat, const float* rstd,
                            const float* gamma, float* dx, float* dgamma, float* dbeta,
                            float* dbias) {
    for (int e = e_lo; e < e_hi; e++) {
        const float* ge = gamma + (size_t)e * D;
        const float* hw = head_w ? head_w + (size_t)e * D : NULL;
        float* dge = dgamma ? dgamma + (size_t)e * D : NULL;
        float* dbe = dbeta ? dbeta + (size_t)e * D : NULL;
        float* dhw = dhead_w ? dhead_w + (size_t)e * D : NULL;
        for (int r = 0; r < R; r++) {
            size_t row = ((size_t)e * R + r) * D;
            const float* yr = y + row;
            const float* hr = xhat + row;
            float* dr = dx ? dx + row : NULL;
            const float* gr = g ? g + row : dr;
            float a = 0.0f, b = 0.0f;  /* sums of gh and of gh * xhat */
            if (!g) {  /* the head's outer product, written into dx's row (read back below) */
                const float hg = head_g[(size_t)e * R + r];
#pragma omp simd
                for (int i = 0; i < D; i++) dr[i] = hg * hw[i];
                if (dhw) {
#pragma omp simd
                    for (int i = 0; i < D; i++) dhw[i] += hg * yr[i];
                }
                if (dhead_b) dhead_b[e] += hg;
            }
            if (!dx) {  /* dgamma and dbeta only */
                if (dge) {
#pragma omp simd
                    for (int i = 0; i < D; i++) {
                        float gz = act == 1 ? gr[i] * (1.0f - yr[i] * yr[i])
                                 : act == 2 ? (yr[i] > 0.0f ? gr[i] : 0.0f) : gr[i];
                        dge[i] += gz * hr[i];
                        dbe[i] += gz;
                    }
                }
                continue;
            }
            if (dge) {  /* the first pass: dgamma, dbeta, gh and its two sums */
#pragma omp simd reduction(+:a, b)
                for (int i = 0; i < D; i++) {
                    float gz = act == 1 ? gr[i] * (1.0f - yr[i] * yr[i])
                             : act == 2 ? (yr[i] > 0.0f ? gr[i] : 0.0f) : gr[i];
                    dge[i] += gz * hr[i];
                    dbe[i] += gz;
                    float gh = gz * ge[i];
                    dr[i] = gh;  /* kept for the second pass (gr may be dr: read first) */
                    a += gh;
                    b += gh * hr[i];
                }
            } else {
#pragma omp simd reduction(+:a, b)
                for (int i = 0; i < D; i++) {
                    float gz = act == 1 ? gr[i] * (1.0f - yr[i] * yr[i])
                             : act == 2 ? (yr[i] > 0.0f ? gr[i] : 0.0f) : gr[i];
                    float gh = gz * ge[i];
                    dr[i] = gh;
                    a += gh;
                    b += gh * hr[i];
                }
            }
            a /= (float)D;
            b /= (float)D;
            float rs = rstd[(size_t)e * R + r];
            if (dbias) {  /* the second pass: dx, and the bias gradient */
                float* dbe_bias = dbias + (size_t)e * D;
#pragma omp simd
                for (int i = 0; i < D; i++) {
                    float d = (dr[i] - a - hr[i] * b) * rs;
                    dr[i] = d;
                    dbe_bias[i] += d;
                }
            } else {
#pragma omp simd
                for (int i = 0; i < D; i++) dr[i] = (dr[i] - a - hr[i] * b) * rs;
            }
        }
    }
}

/* One Adam step over elements lo..hi-1 of flat buffers w, g, m, v (in place):
     m += k1 (g - m);  v += k2 (g^2 - v);  w += (m / (sqrt(v) * c2 + eps)) * neg_lr1,
   with k1 = 1 - b1, k2 = 1 - b2 and the bias corrections folded in by the caller:
   c2 = 1 / sqrt(1 - b2^t) (a double, as NumPy multiplies by it), neg_lr1 = -lr / (1 - b1^t).
   The operations, their order and precision are those of optim.adam_step_numpy (no fused
   multiply-add under -std=c99), so both give the same bits.
   target: NULL, or a flat buffer (n_target,) moved toward the new weights in the same pass,
   target[i] = target[i] * keep + w[i] * tau for i < n_target (mh_polyak's arithmetic on the
   weights just written, so the same bits as mh_polyak after this step; RLPD's target critics,
   whose weights are the first n_target of the critics' optimiser buffer). */
MH_CLONES
void mh_adam_step(long lo, long hi, float* w, const float* g, float* m, float* v, float k1,
                  float k2, double c2, float eps, float neg_lr1, float* target, long n_target,
                  float keep, float tau) {
    const long split = target ? (n_target < lo ? lo : (n_target > hi ? hi : n_target)) : lo;
#pragma omp simd
    for (long i = lo; i < split; i++) {  /* the weights with a target */
        float gi = g[i];
        float mi = m[i] + (gi - m[i]) * k1;
        float vi = v[i] + (gi * gi - v[i]) * k2;
        m[i] = mi;
        v[i] = vi;
        float wi = w[i] + (mi / ((float)((double)sqrtf(vi) * c2) + eps)) * neg_lr1;
        w[i] = wi;
        target[i] = target[i] * keep + wi * tau;
    }
#pragma omp simd
    for (long i = split; i < hi; i++) {
        float gi = g[i];
        float mi = m[i] + (gi - m[i]) * k1;
        float vi = v[i] + (gi * gi - v[i]) * k2;
        m[i] = mi;
        v[i] = vi;
        w[i] += (mi / ((float)((double)sqrtf(vi) * c2) + eps)) * neg_lr1;
    }
}

/* The Polyak (soft) target update over elements lo..hi-1, in place:
     target = target * keep + source * tau,  keep = 1 - tau,
   the operations of optim.polyak_update's NumPy lines, in float32, in that order. */
MH_CLONES
void mh_polyak(long lo, long hi, float* target, const float* source, float keep, float tau) {
#pragma omp simd
    for (long i = lo; i < hi; i++) target[i] = target[i] * keep + source[i] * tau;
}

/* The code-map crop and decode of the pixel encoder (vision.random_crop_codes with a scale), for
   samples lo..hi-1: out[c, b, y, x] = scale[c] * codes[b, c, clamp(y + dy[b]), clamp(x + dx[b])],
   clamp to [0, h) or [0, w) (the same as reading an edge-padded map).
   codes: uint8 (B, C, h, w), sample b starting sb bytes after sample b - 1 (a strided batch
   view), each sample contiguous. dy, dx: (B,) int64 offsets. scale: (C,) float32.
   out: float32 (C, B, h, w), contiguous. The NumPy reference gathers with np.take and then
   multiplies uint8 by float32 in float32: the same single rounding per element, the same bits. */
MH_CLONES
void mh_crop_decode(int B, int C, int h, int w, long lo, long hi, const unsigned char* codes,
                    long sb, const long long* dy, const long long* dx, const float* scale,
                    float* out) {
    for (long b = lo; b < hi; b++) {
        const unsigned char* sample = codes + b * sb;
        const long ox = (long)dx[b], oy = (long)dy[b];
        /* columns x in [x0, x1) read x + ox inside the map; the others read the clamped edge */
        const long x0 = ox < 0 ? (-ox < w ? -ox : w) : 0;
        const long x1 = ox > 0 ? (w - ox > x0 ? w - ox : x0) : w;
        for (int c = 0; c < C; c++) {
            const unsigned char* map = sample + (size_t)c * h * w;
            const float s = scale[c];
            float* o = out + ((size_t)c * B + b) * h * w;
            for (long y = 0; y < h; y++, o += w) {
                long yy = y + oy;
                yy = yy < 0 ? 0 : (yy >= h ? h - 1 : yy);
                const unsigned char* row = map + yy * w;
                for (long x = 0; x < x0; x++) o[x] = s * (float)row[0];
#pragma omp simd
                for (long x = x0; x < x1; x++) o[x] = s * (float)row[x + ox];
                for (long x = x1; x < w; x++) o[x] = s * (float)row[w - 1];
            }
        }
    }
}
