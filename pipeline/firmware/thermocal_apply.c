/* thermocal reference implementation of apply; see thermocal_apply.h. */
#include <math.h>
#include "thermocal_apply.h"

static TC_REAL clamp_temp(const tc_sensor_t *s, TC_REAL t, TC_REAL lo, TC_REAL hi, int *clamped)
{
    (void)s;
    *clamped = 0;
    if (!(t == t)) {          /* NaN: use the reference temperature */
        *clamped = 1;
        return (TC_REAL)s->t_ref;
    }
    if (t < lo) { *clamped = 1; return lo; }
    if (t > hi) { *clamped = 1; return hi; }
    return t;
}

static TC_REAL horner(const double *c, int n, TC_REAL x)
{
    TC_REAL y = 0;
    int k;
    for (k = n - 1; k >= 0; k--)
        y = y * x + (TC_REAL)c[k];
    return y;
}

int tc_bias_scale_poly(const tc_sensor_t *s, TC_REAL temp_c, TC_REAL bias[3], TC_REAL scale[3])
{
    int clamped, i;
    TC_REAL t = clamp_temp(s, temp_c, (TC_REAL)s->t_min, (TC_REAL)s->t_max, &clamped);
    TC_REAL dt = t - (TC_REAL)s->t_ref;
    for (i = 0; i < 3; i++) {
        bias[i] = horner(s->bias_coeffs[i], s->n_bias, dt);
        scale[i] = s->n_scale > 0 ? horner(s->scale_coeffs[i], s->n_scale, dt) : (TC_REAL)1;
    }
    return clamped;
}

int tc_bias_scale_table(const tc_sensor_t *s, TC_REAL temp_c, TC_REAL bias[3], TC_REAL scale[3])
{
    int clamped, i, j;
    TC_REAL hi = (TC_REAL)(s->table_t0 + s->table_step * (s->table_n - 1));
    TC_REAL t = clamp_temp(s, temp_c, (TC_REAL)s->table_t0, hi, &clamped);
    TC_REAL u = (t - (TC_REAL)s->table_t0) / (TC_REAL)s->table_step;
    TC_REAL f;
    j = (int)floor((double)u);
    if (j < 0) j = 0;
    if (j > s->table_n - 2) j = s->table_n - 2;
    f = u - (TC_REAL)j;
    for (i = 0; i < 3; i++) {
        TC_REAL b0 = (TC_REAL)s->bias_table[3 * j + i], b1 = (TC_REAL)s->bias_table[3 * (j + 1) + i];
        TC_REAL k0 = (TC_REAL)s->scale_table[3 * j + i], k1 = (TC_REAL)s->scale_table[3 * (j + 1) + i];
        bias[i] = b0 + f * (b1 - b0);
        scale[i] = k0 + f * (k1 - k0);
    }
    /* report clamping against the validity range, as tc_apply_poly does (the table's
       last grid point may differ from t_max by rounding) */
    (void)clamped;
    return !(temp_c >= (TC_REAL)s->t_min && temp_c <= (TC_REAL)s->t_max);
}

static void correct(const tc_sensor_t *s, const TC_REAL raw[3], const TC_REAL b[3],
                    const TC_REAL k[3], TC_REAL out[3])
{
    TC_REAL v[3], w[3];
    int i;
    for (i = 0; i < 3; i++)
        v[i] = raw[i] - b[i];
    for (i = 0; i < 3; i++)
        w[i] = ((TC_REAL)s->matrix[3 * i] * v[0] + (TC_REAL)s->matrix[3 * i + 1] * v[1] +
                (TC_REAL)s->matrix[3 * i + 2] * v[2]) / k[i];
    for (i = 0; i < 3; i++)
        out[i] = (TC_REAL)s->rotation[3 * i] * w[0] + (TC_REAL)s->rotation[3 * i + 1] * w[1] +
                 (TC_REAL)s->rotation[3 * i + 2] * w[2];
}

int tc_apply_poly(const tc_sensor_t *s, TC_REAL temp_c, const TC_REAL raw[3], TC_REAL out[3])
{
    TC_REAL b[3], k[3];
    int clamped = tc_bias_scale_poly(s, temp_c, b, k);
    correct(s, raw, b, k, out);
    return clamped;
}

int tc_apply_table(const tc_sensor_t *s, TC_REAL temp_c, const TC_REAL raw[3], TC_REAL out[3])
{
    TC_REAL b[3], k[3];
    int clamped = tc_bias_scale_table(s, temp_c, b, k);
    correct(s, raw, b, k, out);
    return clamped;
}
