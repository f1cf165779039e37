/* thermocal on-board magnetometer fit; see thermocal_fit.h and thermocal.models.linearised
 * (every step here has its twin there, in the same order). */
#include <tgmath.h>      /* sqrt, fabs in the precision of TC_REAL (single instructions on an M4F) */
#include <string.h>      /* memcpy: the bit pattern of a sum for its ulp */
#include "thermocal_fit.h"

typedef TC_REAL real;
#ifdef __GNUC__
#define NOINLINE __attribute__((noinline))  /* called from several places: one copy */
#else
#define NOINLINE
#endif
#define IS_FLOAT (sizeof(real) == sizeof(float))

/* tolerances: double = the Python twin's; float = what single precision can resolve */
#ifndef TC_FIT_XTOL
#define TC_FIT_XTOL (IS_FLOAT ? (real)1e-6 : (real)1e-10)
#endif
#ifndef TC_FIT_COST_EPS
#define TC_FIT_COST_EPS (IS_FLOAT ? (real)1e-4 : (real)1e-12)
#endif
#ifndef TC_FIT_CHOL_EPS
#define TC_FIT_CHOL_EPS (IS_FLOAT ? (real)1e-6 : (real)1e-12)
#endif
#define TC_JACOBI_TOL (IS_FLOAT ? (real)1e-13 : (real)1e-30)
#ifndef TC_VC_TOL
#define TC_VC_TOL ((real)1e-3)
#endif
#define TC_FIT_MAX_ITER 30
#define TC_FIT_MAX_HALVINGS 10
#define TC_JACOBI_SWEEPS 30
#define TC_MIN_SAMPLES 10
#define TC_MAX_NORM2 4294967296.0      /* |m|^2 / scale^2 beyond 2^32: a glitch, skipped */
#define TC_THICKNESS_MIN ((real)0.08)
#define TC_VC_ROUNDS 8
#define TC_PI 3.14159265358979323846
#define NPHI 10
#define NPSI 13
#define NCHI 23
#define MAXP 13

/* monomials x^a y^b z^c of degree <= 4 ("EXPS" order): monomial k = parent[k] * axis[k] */
static const unsigned char mono_parent[35] = {0, 0, 0, 0, 1, 2, 3, 2, 3, 3, 4, 5, 6, 7, 8, 9, 7, 8,
                                              9, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 16,
                                              17, 18, 19, 19};
static const unsigned char mono_axis[35] = {0, 0, 1, 2, 0, 0, 0, 1, 1, 2, 0, 0, 0, 0, 0, 0, 1, 1,
                                            1, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2};
/* phi = 1, x, y, z, xx, yy, zz, xy, xz, yz (exponents) */
static const unsigned char phi_exp[NPHI][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1},
                                               {2, 0, 0}, {0, 2, 0}, {0, 0, 2}, {1, 1, 0},
                                               {1, 0, 1}, {0, 1, 1}};
/* quadratic phi 4..9, the g pairs and the symmetric-matrix parameters: (0,0) (1,1) (2,2) (0,1) (0,2) (1,2) */
static const unsigned char qi[6] = {0, 1, 2, 0, 0, 1}, qj[6] = {0, 1, 2, 1, 2, 2};
#ifndef TC_FIT_NO_CLASSIC
static const unsigned char pair3[3][3] = {{0, 3, 4}, {3, 1, 5}, {4, 5, 2}};   /* pair of (i, k) */
#endif
/* chi = [psi (13): 1, g_i, g_i w_j ; phi (10)]: element = (group, phi index); group 3 = the
 * samples with accel (constant), 0..2 = g_i, 4 = all samples (phi) */
static const unsigned char chi_g[NCHI] = {3, 0, 1, 2, 0, 0, 0, 1, 1, 1, 2, 2, 2,
                                          4, 4, 4, 4, 4, 4, 4, 4, 4, 4};
static const unsigned char chi_k[NCHI] = {0, 0, 0, 0, 1, 2, 3, 1, 2, 3, 1, 2, 3,
                                          0, 1, 2, 3, 4, 5, 6, 7, 8, 9};

static int eidx(int a, int b, int c)
{
    int d = a + b + c;
    return d * (d + 1) * (d + 2) / 6 + (d - a) * (d - a + 1) / 2 + (d - a - b);
}

static real dot3(const real *a, const real *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

NOINLINE static real clamp(real x, real lo, real hi) { return x < lo ? lo : x > hi ? hi : x; }

static const real zero3[3];

/* out = (a - b) s */
NOINLINE static void diff3(const real *a, const real *b, real s, real *out)
{
    int i;
    for (i = 0; i < 3; i++) out[i] = (a[i] - b[i]) * s;
}

/* sqrt(max(x, 0) / d) */
NOINLINE static real sqrt_pos(real x, real d) { return sqrt(x > 0 ? x / d : 0); }

/* s + a b, its rounding errors added to *e: Knuth's two-sum, and in single precision the
 * product's error by one fused multiply-add (vfma.f32 on the M4F).  Every sum is carried as
 * a value and a low part this way ("double-float"), so what cancels in the solve is known
 * to about 2^-32 instead of 2^-24.  Do not build with -ffast-math. */
NOINLINE static real acc2(real s, real a, real b, real *e)
{
    real t = a * b, r = s + t, z = r - s;
    *e += (s - (r - z)) + (t - z) + (IS_FLOAT ? fma(a, b, -t) : 0);
    return r;
}

/* the low part of a sum in 16 bits: the upper half of its binary32 pattern, rounded to
 * nearest (sign, exponent, 7 bits; relative 2^-8 of a part below half an ulp of the sum) */
static int16_t pack_lo(real x)
{
    float v = (float)x;
    uint32_t w;
    memcpy(&w, &v, sizeof w);
    return (int16_t)((w + 0x8000u) >> 16);
}

static real unpack_lo(int16_t c)
{
    uint32_t w = (uint32_t)(uint16_t)c << 16;
    float v;
    memcpy(&v, &w, sizeof v);
    return (real)v;
}

/* the power of two within sqrt(2) of x: 2^floor(log2(x sqrt 2)), the exponent bits of
 * x sqrt 2 in binary32 (1 unless 2^-126 <= x sqrt 2 < 2^128) */
static real pow2_near(real x)
{
    float v = (float)(x * (real)1.4142135623730951);
    uint32_t w;
    memcpy(&w, &v, sizeof w);
    w &= 0x7F800000u;
    memcpy(&v, &w, sizeof v);
    return x > 0 && w && w < 0x7F800000u ? (real)v : 1;
}

/* direction cell 0..31: 4 equal-z bands (z/|v| from -1 at -1/2, 0, 1/2) x 8 azimuth sectors
 * of 45 degrees, sector k holding atan2(y, x) + pi in [k pi/4, (k+1) pi/4); by comparisons */
NOINLINE static unsigned cell_of(const real *v)
{
    real nrm = sqrt(dot3(v, v)), X = -v[0], Y = -v[1], t;
    int zi = (2 * v[2] >= -nrm) + (v[2] >= 0) + (2 * v[2] >= nrm), k = 0;
    if (Y < 0 || (Y == 0 && X < 0)) { X = -X; Y = -Y; k = 4; }   /* now in [0, pi) */
    if (X <= 0 && Y > 0) { t = X; X = Y; Y = -t; k += 2; }       /* now in [0, pi/2) */
    if (Y >= X && Y > 0) k++;
    return (unsigned)(zi * 8 + k);
}

/* thermocal.models.magnetic.DEFAULT_LIMITS */
static const tc_fit_limits_t default_limits = {15, 80, 1000, 2, (real)0.02, (real)0.25, 1};

void tc_fit_default_limits(tc_fit_limits_t *lim) { *lim = default_limits; }

void tc_fit_init(tc_fit_t *f, const tc_fit_start_t *start)
{
    int i;
    memset(f, 0, sizeof(*f));
    f->scale = f->inv_scale = 1;
    f->start = start;
    if (start) {
        for (i = 0; i < 3; i++) f->ref[i] = f->centre[i] = start->offset_ut[i];
        f->scale = pow2_near(start->field_ut);
        f->inv_scale = 1 / f->scale;
    }
}

/* ------------------------------------------------------------------ solver scratch */
typedef struct {
    real Cm[NCHI * MAXP];       /* column k = coefficients (over chi) of d r_m / d theta_k */
    real Cc[NCHI * MAXP];       /* the same for the dot residual */
    real JTJ[MAXP * MAXP], JTr[MAXP];
    real rm[NCHI], rc[NCHI], v[NCHI], v2[NCHI];
} work_t;

static real g_H[NCHI * NCHI];   /* sum chi chi^T about the centroid; phi block = G */
static real g_L[NCHI * NCHI];   /* the low parts of g_H's entries (compensated sums) */
static real g_n, g_nacc;
static TC_ACC g_sums[TC_FIT_NSUMS]; /* the sums moved to the centroid */
static real g_lo[TC_FIT_NSUMS]; /* their low parts: sum k = g_sums[k] + g_lo[k] */
static work_t g_work;
#define GG(k, l) (g_H[(13 + (k)) * NCHI + 13 + (l)])

/* where H's entry for chi groups (ga, gb) starts in the sums: T (g_i g_k), V (g_i), S;
 * 255: the number of samples with accel (model 12 has the accelerometer on every sample,
 * so the constant x phi entries are S) */
static const unsigned char gram_base[5][5] = {{35, 65, 75, 95, 95}, {65, 45, 85, 115, 115},
                                              {75, 85, 55, 135, 135}, {95, 115, 135, 255, 0},
                                              {95, 115, 135, 0, 0}};

/* H and its low parts from the centred sums g_sums, g_lo */
static void fill_gram(void)
{
    const TC_ACC *S = g_sums;
    int a, b, e[3], i;
    for (a = 0; a < NCHI; a++)
        for (b = 0; b < NCHI; b++) {
            int base = gram_base[chi_g[a]][chi_g[b]];
            for (i = 0; i < 3; i++) e[i] = phi_exp[chi_k[a]][i] + phi_exp[chi_k[b]][i];
            i = base + eidx(e[0], e[1], e[2]);
            g_H[a * NCHI + b] = base == 255 ? g_nacc : (real)S[i];
            g_L[a * NCHI + b] = base == 255 ? 0 : g_lo[i];
        }
}

/* ------------------------------------------------------------------ small dense algebra */
/* solve N x = b (N symmetric n x n, destroyed); 0 when a pivot is not > eps * max diag */
static int chol_solve(real *N, int n, const real *b, real *x)
{
    int i, j, k;
    real dmax = 0;
    for (i = 0; i < n; i++)
        if (N[i * n + i] > dmax) dmax = N[i * n + i];
    for (j = 0; j < n; j++) {
        real s = N[j * n + j];
        for (k = 0; k < j; k++) s -= N[j * n + k] * N[j * n + k];
        if (!(s > TC_FIT_CHOL_EPS * dmax)) return 0;
        N[j * n + j] = sqrt(s);
        for (i = j + 1; i < n; i++) {
            real t = N[i * n + j];
            for (k = 0; k < j; k++) t -= N[i * n + k] * N[j * n + k];
            N[i * n + j] = t / N[j * n + j];
        }
    }
    for (i = 0; i < n; i++) {
        real t = b[i];
        for (k = 0; k < i; k++) t -= N[i * n + k] * x[k];
        x[i] = t / N[i * n + i];
    }
    for (i = n - 1; i >= 0; i--) {
        real t = x[i];
        for (k = i + 1; k < n; k++) t -= N[k * n + i] * x[k];
        x[i] = t / N[i * n + i];
    }
    return 1;
}

/* c = op(a) b with op(a) = a (ta = 0) or a^T (ta = 1), 3 x 3, c may alias */
static void mat3_mul(const real *a, int ta, const real *b, real *c)
{
    real t[9];
    int i, j, k;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            real s = 0;
            for (k = 0; k < 3; k++) s += (ta ? a[3 * k + i] : a[3 * i + k]) * b[3 * k + j];
            t[3 * i + j] = s;
        }
    for (i = 0; i < 9; i++) c[i] = t[i];
}

NOINLINE static void eye3(real *E, real d)
{
    int i;
    for (i = 0; i < 9; i++) E[i] = (i % 4 == 0) ? d : 0;
}

NOINLINE static real det3(const real *A)
{
    return A[0] * (A[4] * A[8] - A[5] * A[7]) - A[1] * (A[3] * A[8] - A[5] * A[6]) +
           A[2] * (A[3] * A[7] - A[4] * A[6]);
}

/* out = M x (3 x 3), out may not alias x */
static void mat3_vec(const real *M, const real *x, real *out)
{
    int i;
    for (i = 0; i < 3; i++) out[i] = dot3(M + 3 * i, x);
}

/* x <- c x - s y, y <- s x + c y for the 3 elements x[k step], y[k step] */
static void rot3(real *x, real *y, int step, real c, real s)
{
    int k;
    for (k = 0; k < 3 * step; k += step) {
        real a = x[k], b = y[k];
        x[k] = c * a - s * b;
        y[k] = s * a + c * b;
    }
}

/* cyclic Jacobi, symmetric 3x3: eigenvalues ev, eigenvectors as columns of V; sweeps.
 * Each rotation is a <- J^T a J, V <- V J (J: c at pp and qq, s at pq, -s at qp), in place. */
static int jacobi3(const real *m, real ev[3], real V[9])
{
    real a[9];
    int i, r, sweeps = 0, sw;
    for (i = 0; i < 9; i++) a[i] = m[i];   /* the callers' matrices are exactly symmetric */
    eye3(V, 1);
    for (sw = 0; sw < TC_JACOBI_SWEEPS; sw++) {
        real off = a[1] * a[1] + a[2] * a[2] + a[5] * a[5];
        if (off <= TC_JACOBI_TOL * (a[0] * a[0] + a[4] * a[4] + a[8] * a[8]) || off == 0) break;
        sweeps++;
        for (r = 0; r < 3; r++) {
            int p = r == 2, q = r ? 2 : 1;
            real apq = a[3 * p + q], theta, tt, c;
            if (apq == 0) continue;
            theta = (a[4 * q] - a[4 * p]) / (2 * apq);
            tt = 1 / (fabs(theta) + sqrt(theta * theta + 1));
            if (theta < 0) tt = -tt;
            c = 1 / sqrt(tt * tt + 1);
            rot3(a + 3 * p, a + 3 * q, 1, c, tt * c);
            rot3(a + p, a + q, 3, c, tt * c);
            a[3 * p + q] = a[3 * q + p] = 0;
            rot3(V + p, V + q, 3, c, tt * c);
        }
    }
    for (i = 0; i < 3; i++) ev[i] = a[4 * i];
    return sweeps;
}

#ifndef TC_FIT_NO_CLASSIC
/* out = V diag(d) V^T */
NOINLINE static void vdv(const real *V, const real *d, real *out)
{
    int i, j;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            out[3 * i + j] = V[3 * i] * d[0] * V[3 * j] + V[3 * i + 1] * d[1] * V[3 * j + 1] +
                             V[3 * i + 2] * d[2] * V[3 * j + 2];
}
#endif

/* sqrt(smallest / largest eigenvalue) of a symmetric 3x3 (0 when not positive) */
static real eig_ratio(const real *M)
{
    real ev[3], V[9], mn, mx;
    int i;
    jacobi3(M, ev, V);
    mn = mx = ev[0];
    for (i = 1; i < 3; i++) {
        mn = ev[i] < mn ? ev[i] : mn;
        mx = ev[i] > mx ? ev[i] : mx;
    }
    return (mx > 0 && mn > 0) ? sqrt(mn / mx) : 0;
}

/* atan2(y, x) for x >= 0, (x, y) != 0: three half-angle steps (|t| <= tan(pi/16)), then 20
 * terms of the series; to rounding in float and double, without libm's atan2 (760 B) */
static real atan2_pos(real y, real x)
{
    real t = y / (x + sqrt(x * x + y * y)), s = 0, p;
    int k;
    for (k = 0; k < 2; k++) t /= 1 + sqrt(1 + t * t);
    for (p = t, k = 1; k < 40; k += 2, p *= -t * t) s += p / (real)k;
    return 8 * s;
}

static real cbrt_pos(real d)
{
    real x = 1;
    int i;
    for (i = 0; i < 200; i++) {
        real nx = x - (x * x * x - d) / (3 * x * x);
        if (nx == x) break;
        x = nx;
    }
    return x;
}

/* ------------------------------------------------------------------ residual coefficients */
/* (w-h)^T Q (w-h) over phi (out[0..9]) */
static void quad_coeffs(const real *Q, const real *h, real *out)
{
    real Qh[3];
    int i;
    mat3_vec(Q, h, Qh);
    out[0] = dot3(h, Qh);
    for (i = 0; i < 3; i++) out[1 + i] = -2 * Qh[i];
    for (i = 0; i < 6; i++) out[4 + i] = (i < 3 ? 1 : 2) * Q[3 * qi[i] + qj[i]];
}

/* g^T B (w-h) - c over psi (out[0..12]) */
static void dot_coeffs(const real *B, const real *h, real c, real *out)
{
    int i;
    out[0] = -c;
    mat3_vec(B, h, out + 1);
    for (i = 0; i < 3; i++) out[1 + i] = -out[1 + i];
    for (i = 0; i < 9; i++) out[4 + i] = B[i];
}

/* over chi: rm = |A(w-h)|^2 - 1 (phi part), psi part zero */
static void mag_coeffs(const real *A, const real *h, real *rm)
{
    real Q[9];
    int i;
    mat3_mul(A, 1, A, Q);
    for (i = 0; i < NPSI; i++) rm[i] = 0;
    quad_coeffs(Q, h, rm + NPSI);
    rm[NPSI] -= 1;
}

/* over chi: W (g^T u - c - (c/2)(|u|^2 - 1)), u = A (w-h): the direction's dot to first order */
static void dir_coeffs(const real *A, const real *h, real c, real W, real *out)
{
    int i;
    mag_coeffs(A, h, out);
    dot_coeffs(A, h, c, out);
    for (i = 0; i < NCHI; i++) out[i] *= (i < NPSI ? W : -(real)0.5 * c * W);
}

/* x^T H x over chi entries [lo, hi), compensated: with the entries' low parts, the
 * result carries the rounding of the sums (and of x), not the cancellation of its terms */
static real quad(const real *x, int lo, int hi)
{
    real s = 0, e = 0;
    int i, j;
    for (i = lo; i < hi; i++) {
        real t = 0, te = 0;
        for (j = lo; j < hi; j++) {
            t = acc2(t, g_H[i * NCHI + j], x[j], &te);
            te += g_L[i * NCHI + j] * x[j];
        }
        s = acc2(s, x[i], t, &e);
        e += x[i] * te;
    }
    return s + e;
}

/* mean and variance over the accel samples of the chi polynomial x (entries below hi) */
static real moments(const real *x, int hi, real *mean)
{
    real s = 0, q;
    int i;
    for (i = 0; i < hi; i++) s += g_H[i] * x[i];
    *mean = s / g_nacc;
    q = quad(x, 0, hi) / g_nacc - *mean * *mean;
    return q > 0 ? q : 0;
}

/* the residual coefficients at (A, h, c): rm, and for kind 12 rc (weighted W); with cd,
 * returns the magnitude cost and *cd the weighted dot cost (0 unless kind 12) */
static real resid(int kind, const real *A, const real *h, real c, real W, real *rm, real *rc,
                  real *cd)
{
    mag_coeffs(A, h, rm);
    if (kind == 12) dir_coeffs(A, h, c, W, rc);
    if (!cd) return 0;
    *cd = kind == 12 ? quad(rc, 0, NCHI) : 0;
    return quad(rm, NPSI, NCHI);
}

static int n_mat(int kind) { return kind < 9 ? 1 : kind - 3; }   /* 3, 9, 12 -> 1, 6, 9 */

static void apply_step(int kind, const real *A, const real *h, real c, const real *x,
                       real *An, real *hn, real *cn)
{
    int i, k = n_mat(kind);
    for (i = 0; i < 9; i++) An[i] = A[i] + (kind == 12 ? x[i] : kind == 3 && i % 4 == 0 ? x[0] : 0);
    if (kind == 9)                      /* parameter i: the symmetric pair (qi, qj) */
        for (i = 0; i < 6; i++) {
            An[3 * qi[i] + qj[i]] += x[i];
            if (i > 2) An[3 * qj[i] + qi[i]] += x[i];
        }
    for (i = 0; i < 3; i++) hn[i] = h[i] + x[k + i];
    *cn = kind == 12 ? c + x[k + 3] : c;
}

/* JTJ += C^T H C, JTr += C^T H r over chi entries [lo, NCHI) */
static void accum_normal(const real *C, int P, const real *r, int lo, work_t *w)
{
    int i, j, k;
    for (j = 0; j <= P; j++) {          /* j = P: the residual */
        real *v = w->v;
        for (i = lo; i < NCHI; i++) v[i] = 0;
        for (k = lo; k < NCHI; k++) {   /* v = H column j of C; skips the columns' zeros */
            real ck = j < P ? C[k * P + j] : r[k];
            if (ck != 0)
                for (i = lo; i < NCHI; i++) v[i] += g_H[i * NCHI + k] * ck;
        }
        for (k = j < P ? j : 0; k < P; k++) {   /* JTJ: the lower triangle (chol_solve's) */
            real s = 0;
            for (i = lo; i < NCHI; i++) s += C[i * P + k] * v[i];
            if (j < P) w->JTJ[k * P + j] += s;
            else w->JTr[k] += s;
        }
    }
}

/* the normal equations at (A, h, c); returns the cost.  Jacobian columns by central
 * differences with step 1: the residual coefficients are quadratic along every single
 * parameter, so the difference is the exact derivative. */
static real build_system(int kind, const real *A, const real *h, real c, real W, int P)
{
    work_t *w = &g_work;
    real x[MAXP], An[9], hn[3], cn, cd, cost;
    int k, i, sg;
    for (i = 0; i < NCHI * P; i++) w->Cm[i] = w->Cc[i] = 0;
    for (i = 0; i < P; i++) x[i] = 0;
    for (k = 0; k < P; k++)
        for (sg = 1; sg >= -1; sg -= 2) {
            x[k] = (real)sg;
            apply_step(kind, A, h, c, x, An, hn, &cn);
            resid(kind, An, hn, cn, W, w->v, w->v2, 0);
            for (i = 0; i < NCHI; i++) {
                w->Cm[i * P + k] += (real)0.5 * sg * w->v[i];
                w->Cc[i * P + k] += (real)0.5 * sg * w->v2[i];
            }
            x[k] = 0;
        }
    for (i = 0; i < P * P; i++) w->JTJ[i] = 0;
    for (i = 0; i < P; i++) w->JTr[i] = 0;
    cost = resid(kind, A, h, c, W, w->rm, w->rc, &cd);
    accum_normal(w->Cm, P, w->rm, NPSI, w);
    if (kind == 12) accum_normal(w->Cc, P, w->rc, 0, w);
    return cost + cd;
}

/* one Gauss-Newton stage; returns TC_FIT_OK / NOT_CONVERGED / DEGENERATE, *iters += steps */
static int gauss_newton(int kind, real *A, real *h, real *c, real W, real n_res, int *iters)
{
    work_t *w = &g_work;
    int P = n_mat(kind) + 3 + (kind == 12), it, i, hv;
    real x[MAXP], An[9], hn[3], cn = 0, prev = 0, cd;
    for (it = 1; it <= TC_FIT_MAX_ITER; it++) {
        real cost = build_system(kind, A, h, *c, W, P), mx = 0;
        *iters += 1;
        for (i = 0; i < P; i++) w->JTr[i] = -w->JTr[i];
        if (!chol_solve(w->JTJ, P, w->JTr, x)) return TC_FIT_DEGENERATE;
        for (i = 0; i < P; i++)
            if (fabs(x[i]) > mx) mx = fabs(x[i]);
        /* single precision: also stop at the rounding floor (steps no longer shrinking) */
        if (mx < TC_FIT_XTOL || (IS_FLOAT && it > 1 && mx < (real)1e-4 && mx > (real)0.5 * prev)) {
            apply_step(kind, A, h, *c, x, A, h, c);
            return TC_FIT_OK;
        }
        prev = mx;
        for (hv = 0; hv <= TC_FIT_MAX_HALVINGS; hv++) {
            apply_step(kind, A, h, *c, x, An, hn, &cn);
            if (resid(kind, An, hn, cn, W, w->v, w->v2, &cd) + cd <= cost + TC_FIT_COST_EPS * n_res)
                break;
            for (i = 0; i < P; i++) x[i] *= (real)0.5;
        }
        if (hv > TC_FIT_MAX_HALVINGS) return TC_FIT_NOT_CONVERGED;
        for (i = 0; i < 9; i++) A[i] = An[i];
        for (i = 0; i < 3; i++) h[i] = hn[i];
        *c = cn;
    }
    return TC_FIT_NOT_CONVERGED;
}

/* sigma of the magnitude residuals / sigma of the dot residuals weighted W0, in [0.1, 10] */
static real balance(const real *A, const real *h, real c, real W0)
{
    real sc, sm = resid(12, A, h, c, 1, g_work.v, g_work.v2, &sc), lam;
    sm = sqrt_pos(sm, g_n);
    sc = W0 * sqrt_pos(sc, g_nacc);
    lam = sm / (sc > (real)1e-30 ? sc : (real)1e-30);
    return clamp(lam, (real)0.1, 10);
}

/* least squares from G: G[idx][idx] x = G[idx] r (r over phi) */
static int g_lsq(const unsigned char *idx, int n, const real *r, real *x)
{
    real N[81], b[9];
    int i, j;
    for (i = 0; i < n; i++) {
        b[i] = 0;
        for (j = 0; j < n; j++) N[n * i + j] = GG(idx[i], idx[j]);
        for (j = 0; j < NPHI; j++) b[i] += GG(idx[i], j) * r[j];
    }
    return chol_solve(N, n, b, x);
}

/* linear sphere fit |w|^2 = 2 c^T w + d: centre h, radius R */
static int sphere_start(real *h, real *R)
{
    static const unsigned char idx[4] = {1, 2, 3, 0};
    static const real r[NPHI] = {0, 0, 0, 0, 1, 1, 1, 0, 0, 0};
    real x[4], r2;
    if (!g_lsq(idx, 4, r, x)) return 0;
    diff3(x, zero3, (real)0.5, h);
    r2 = x[3] + dot3(h, h);
    if (!(r2 > 0)) return 0;
    *R = sqrt(r2);
    return 1;
}

#ifndef TC_FIT_NO_CLASSIC      /* define it to leave the classic method out (smaller code) */
/* Marchent & Foster quadric Ax^2 + ... + Iz = 1; returns 1 and (h, A) or 0 (degenerate);
 * *sweeps = Jacobi sweeps */
static int classic(real *h, real *A, int *sweeps)
{
    static const unsigned char idx[9] = {4, 5, 6, 7, 8, 9, 1, 2, 3};
    static const real r[NPHI] = {1};
    real p[9], M[9], ev[3], V[9], d[3], Mi[9], b[3], k = 1;
    int i;
    if (!g_lsq(idx, 9, r, p)) return 0;
    for (i = 0; i < 9; i++) M[i] = p[pair3[i / 3][i % 3]] * (i % 4 ? (real)0.5 : 1);
    *sweeps = jacobi3(M, ev, V);
    if (!(ev[0] * ev[1] > 0 && ev[0] * ev[2] > 0)) return 0;   /* hyperboloid */
    for (i = 0; i < 3; i++) d[i] = 1 / ev[i];
    vdv(V, d, Mi);                      /* centre h = -1/2 M^-1 g */
    mat3_vec(Mi, p + 6, h);
    diff3(h, zero3, -(real)0.5, h);
    mat3_vec(M, h, b);
    k += dot3(h, b);
    for (i = 0; i < 3; i++) {
        d[i] = ev[i] / k;
        if (!(d[i] > 0)) return 0;
        d[i] = sqrt(d[i]);
    }
    vdv(V, d, A);
    return 1;
}
#endif

/* B = P A for the signed permutation P: row i = sign_i x row perm[i] of A (sign_i = -1 when
 * bit 2 - i of sg is set) */
static const unsigned char perms[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2},
                                          {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
static void signed_perm(const real *A, int pi, int sg, real *B)
{
    int i;
    for (i = 0; i < 9; i++) B[i] = ((sg & (4 >> (i / 3))) ? -1 : 1) * A[3 * perms[pi][i / 3] + i % 3];
}

/* the proper signed axis permutation P making g.(P u) most constant: A <- P A */
static void scan_axes(real *A, const real *h)
{
    real best = 0, B[9], *dc = g_work.v, mean, var;
    int have = 0, pi, sg, bpi = 0, bsg = 0;
    for (pi = 0; pi < 6; pi++)
        for (sg = 0; sg < 8; sg++) {    /* proper: odd permutation (1, 2, 5) xor odd minus count */
            if (((0x26 >> pi) ^ sg ^ (sg >> 1) ^ (sg >> 2)) & 1) continue;
            signed_perm(A, pi, sg, B);
            dot_coeffs(B, h, 0, dc);
            var = moments(dc, NPSI, &mean);
            if (!have || var < best) {
                best = var;
                bpi = pi;
                bsg = sg;
                have = 1;
            }
        }
    signed_perm(A, bpi, bsg, B);
    for (pi = 0; pi < 9; pi++) A[pi] = B[pi];
}

/* sums of monomials (EXPS order, the first nk; low parts lo) about a point moved by d (6
 * significant bits: the powers and their binomial multiples are exact): one axis at a time,
 * sum (x - d)^e ... = sum_t C(e, t) (-d)^(e - t) sum x^t ..., compensated */
static void shift_sums(TC_ACC *sums, real *lo, int nk, const real *d)
{
    static const unsigned char binom[5][5] = {{1}, {1, 1}, {1, 2, 1}, {1, 3, 3, 1}, {1, 4, 6, 4, 1}};
    unsigned char ex[35][3];
    int k, ax, t, e[3];
    for (k = 0; k < nk; k++)            /* exponents of monomial k from its parent */
        for (ax = 0; ax < 3; ax++) ex[k][ax] = k ? ex[mono_parent[k]][ax] + (mono_axis[k] == ax) : 0;
    for (ax = 0; ax < 3; ax++)
        for (k = nk - 1; k >= 0; k--) { /* higher exponents first: they read the lower ones */
            real s = 0, p = 1, er = 0, q;
            for (t = ex[k][ax]; t >= 0; t--) {
                int j;
                e[0] = ex[k][0];
                e[1] = ex[k][1];
                e[2] = ex[k][2];
                e[ax] = t;
                j = eidx(e[0], e[1], e[2]);
                q = (real)binom[ex[k][ax]][t] * p;
                s = acc2(s, q, (real)sums[j], &er);
                er += q * lo[j];
                p *= -d[ax];
            }
            sums[k] = (TC_ACC)(s + er);
            lo[k] = er - ((real)sums[k] - s);
        }
}

/* the value of x with its significand cut to 6 bits (toward zero) */
static real trunc6(real x)
{
    uint32_t w;
    uint64_t u;
    if (IS_FLOAT) {
        memcpy(&w, &x, sizeof w < sizeof x ? sizeof w : sizeof x);
        w &= 0xFFFC0000u;
        memcpy(&x, &w, sizeof w < sizeof x ? sizeof w : sizeof x);
    } else {
        memcpy(&u, &x, sizeof u < sizeof x ? sizeof u : sizeof x);
        u &= 0xFFFF800000000000ull;
        memcpy(&x, &u, sizeof u < sizeof x ? sizeof u : sizeof x);
    }
    return x;
}

/* all 155 sums (S: 35, T: 6 x 10, V: 3 x 20; low parts g_lo) moved by d, which is first cut
 * to 6 significant bits (in place: the caller uses the point the sums are about) */
static void shift_all(TC_ACC *s, real *d)
{
    int b;
    for (b = 0; b < 3; b++) d[b] = trunc6(d[b]);
    for (b = 0; b < 10; b++) {
        int o = b == 0 ? 0 : b < 7 ? 25 + 10 * b : 95 + 20 * (b - 7);
        shift_sums(s + o, g_lo + o, b == 0 ? 35 : b < 7 ? 10 : 20, d);
    }
}

/* the sums into s and their low parts into g_lo */
static void load_sums(const tc_fit_t *f, TC_ACC *s)
{
    int k;
    for (k = 0; k < TC_FIT_NSUMS; k++) {
        s[k] = f->sum[k];
        g_lo[k] = unpack_lo(f->comp[k]);
    }
}

int tc_fit_add(tc_fit_t *f, const TC_REAL mag[3], const TC_REAL accel[3])
{
    real mono[35], mlo[35], g[3], gg[6], gn = dot3(mag, mag);
    int i, j, k, b, nk;
    if (gn - gn != 0) return 0;         /* NaN or infinite */
    if (f->n == 0 && !f->start) {
        for (i = 0; i < 3; i++) f->ref[i] = mag[i];
        f->scale = pow2_near(sqrt(gn));
        f->inv_scale = 1 / f->scale;
    }
    if (!(gn * f->inv_scale * f->inv_scale < (real)TC_MAX_NORM2)) return 0;   /* a glitch */
    mono[0] = 1;
    mlo[0] = 0;
    diff3(mag, f->ref, f->inv_scale, g);
    for (k = 1; k < 35; k++) {          /* monomial k = parent x axis, with its low part */
        real a = mono[mono_parent[k]], x = g[mono_axis[k]];
        mlo[k] = mlo[mono_parent[k]] * x;
        mono[k] = acc2(0, a, x, mlo + k);
    }
    f->n++;
    diff3(mag, f->centre, 1, g);
    f->cells_m |= 1u << cell_of(g);
    gn = accel ? sqrt(dot3(accel, accel)) : 0;
    nk = 1;
    if (gn > 0 && gn - gn == 0) {
        for (i = 0; i < 3; i++) g[i] = accel[i] / gn;
        for (i = 0; i < 6; i++) gg[i] = g[qi[i]] * g[qj[i]];
        f->n_acc++;
        f->cells_g |= 1u << cell_of(g);
        nk = 10;
    }
    /* S: monomials, T: g_i g_k x monomials < 10, V: g_i x monomials < 20.  Each sum and its
     * low part (16 bits in comp) take the exact sum and product errors of the addition and
     * the monomial's low part; the value is renormalised (|low part| <= half an ulp) */
    for (k = b = 0; b < nk; b++) {      /* block b: S, the 6 T pairs, the 3 V axes */
        real m = b == 0 ? 1 : b < 7 ? gg[b - 1] : g[b - 7];
        for (j = 0; j < (b == 0 ? 35 : b < 7 ? 10 : 20); j++, k++) {
            real S = (real)f->sum[k], t;
            real e = mlo[j] * m + unpack_lo(f->comp[k]);
            t = acc2(S, mono[j], m, &e);
            S = t + e;
            f->comp[k] = pack_lo(e - (S - t));
            f->sum[k] = (TC_ACC)S;
        }
    }
    return 1;
}

/* ------------------------------------------------------------------ solve */
int tc_fit_solve(const tc_fit_t *f, int model, tc_fit_result_t *out)
{
    const tc_fit_limits_t *lim = f->start ? &f->start->limits : &default_limits;
    real A[9], h[3], c = 0, M3[9], cen[3], R, k, F, rms_rel, cond, cov, *v = g_work.v;
    int status = TC_FIT_OK, iters = 0, i, j;
    unsigned failed = 0;
    uint32_t m;
    memset(out, 0, sizeof(*out));
    out->model = model;
    out->n = f->n;
    out->n_accel = f->n_acc;
    if (model != TC_FIT_MODEL_3 && model != TC_FIT_MODEL_9 && model != TC_FIT_MODEL_12
#ifndef TC_FIT_NO_CLASSIC
        && model != TC_FIT_CLASSIC
#endif
    )
        return out->status = TC_FIT_BAD_MODEL;
    if (f->n < TC_MIN_SAMPLES) {
        out->failed_checks = TC_CHECK_COVERAGE;
        return out->status = TC_FIT_POOR_COVERAGE;
    }
    if (model == TC_FIT_MODEL_12 && (f->n_acc < TC_MIN_SAMPLES || f->n_acc != f->n))
        return out->status = TC_FIT_NO_ACCEL;
    g_n = (real)f->n;
    g_nacc = (real)f->n_acc;
    load_sums(f, g_sums);
    for (i = 0; i < 3; i++) cen[i] = (real)g_sums[1 + i] / g_n;
    shift_all(g_sums, cen);
    fill_gram();
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) M3[3 * i + j] = GG(1 + i, 1 + j);   /* a ratio: no 1/n */
    out->thickness = eig_ratio(M3);
    m = f->n_acc > 0 ? f->cells_g : f->cells_m;
    for (cov = 0; m; m >>= 1) cov += (real)(m & 1u);
    out->coverage = cov /= 32;
    if (out->thickness < TC_THICKNESS_MIN) {
        out->failed_checks = TC_CHECK_THICKNESS;
        return out->status = TC_FIT_POOR_COVERAGE;
    }
#ifndef TC_FIT_NO_CLASSIC
    if (model == TC_FIT_CLASSIC) {
        if (!classic(h, A, &iters)) status = TC_FIT_DEGENERATE;
    } else
#endif
    if (!sphere_start(h, &R)) {
        status = TC_FIT_DEGENERATE;
    } else {
        eye3(A, 1 / R);
        if (model != TC_FIT_MODEL_12 || !f->start)
            status = gauss_newton(model == TC_FIT_MODEL_3 ? 3 : 9, A, h, &c, 0, g_n, &iters);
        if (model == TC_FIT_MODEL_12 && status == TC_FIT_OK) {
            real W, W0, W_prev = 0, g_prev = 0, gW, Wn;
            int r;
            if (f->start) {
                for (i = 0; i < 9; i++) A[i] = f->start->matrix[i] * (f->scale / f->start->field_ut);
                diff3(zero3, cen, 1, h);
            } else {
                scan_axes(A, h);
            }
            dot_coeffs(A, h, 0, v);
            moments(v, NPSI, &c);
            W = sqrt_pos(1 - c * c, 1);
            W0 = W = 2 / (W > (real)0.2 ? W : (real)0.2);
            /* variance components: the weight making the weighted dot residuals as large as
               the magnitude residuals; fixed point W = W0 lambda(W) by secant steps */
            for (r = 0; r < TC_VC_ROUNDS; r++) {
                status = gauss_newton(12, A, h, &c, W, g_n + g_nacc, &iters);
                if (status != TC_FIT_OK) break;
                gW = W0 * balance(A, h, c, W0) - W;
                if (fabs(gW) < TC_VC_TOL * W) break;
                Wn = (r == 0 || gW == g_prev) ? W + gW : W - gW * (W - W_prev) / (gW - g_prev);
                W_prev = W;
                g_prev = gW;
                W = clamp(Wn, (real)0.1 * W0, 10 * W0);
            }
        }
    }
    out->iterations = iters;
    k = det3(A);
    if (status == TC_FIT_DEGENERATE || !(fabs(k) > (real)1e-30))
        return out->status = TC_FIT_DEGENERATE;
    /* physical units: |det| = 1, field = scale / |det A|^(1/3) */
    k = cbrt_pos(fabs(k));
    F = f->scale / k;
    for (i = 0; i < 9; i++) out->matrix[i] = A[i] / k;
    for (i = 0; i < 3; i++) out->offset_ut[i] = f->ref[i] + f->scale * (cen[i] + h[i]);
    mag_coeffs(A, h, v);
    rms_rel = quad(v, NPSI, NCHI);
    rms_rel = sqrt_pos(rms_rel, g_n) / 2;
    mat3_mul(out->matrix, 1, out->matrix, M3);
    cond = eig_ratio(M3);
    cond = cond > 0 ? 1 / cond : (real)1e30;
    out->field_ut = F;
    out->residual_rms_ut = F * rms_rel;
    out->condition = cond;
    if (f->n_acc > 0) {
        real md, var, cosI;
        dot_coeffs(A, h, 0, v);
        var = moments(v, NPSI, &md);
        if (f->n_acc == f->n) {         /* spread of the direction's dot (first order) */
            dir_coeffs(A, h, md, 1, v);
            var = moments(v, NCHI, &cosI);
        }
        md = clamp(md, -1, 1);
        cosI = sqrt_pos(1 - md * md, 1);
        out->has_dip = 1;
        out->dip_deg = atan2_pos(-md, cosI) * (real)(180.0 / TC_PI);
        out->dip_std_deg = sqrt(var) / (cosI > (real)0.05 ? cosI : (real)0.05) * (real)(180.0 / TC_PI);
    }
    if (!(F >= lim->field_min_ut && F <= lim->field_max_ut)) failed |= TC_CHECK_FIELD;
    for (i = 0; i < 3; i++)
        if (fabs(out->offset_ut[i]) > lim->offset_max_ut) failed |= TC_CHECK_OFFSET;
    if (!(cond <= lim->condition_max)) failed |= TC_CHECK_CONDITION;
    if (!(rms_rel <= lim->residual_max_frac)) failed |= TC_CHECK_RESIDUAL;
    if (cov < lim->coverage_min) failed |= TC_CHECK_COVERAGE;
    if (model == TC_FIT_MODEL_12 && !(out->dip_std_deg <= lim->dip_std_max_deg)) failed |= TC_CHECK_DIP_STD;
    out->failed_checks = failed;
    if (status != TC_FIT_OK) return out->status = status;
    return out->status = (failed & TC_CHECK_COVERAGE) ? TC_FIT_POOR_COVERAGE
                         : failed ? TC_FIT_REJECTED : TC_FIT_OK;
}
