/* thermocal reference implementation of apply (C99, no allocation, no libm needed
 * beyond floor()).  Part of thermocal; the per-unit header <unit>_cal.h written by
 * `thermocal export` defines one tc_sensor_t per sensor (TC_GYRO, TC_ACCEL, TC_MAG).
 *
 * Correction of one sample (x raw, y corrected, body frame):
 *
 *     y = R (M (x - b(T)) ./ k(T))     T clamped to [t_min, t_max]
 *
 * b(T): bias / hard-iron offsets per axis, k(T): scale divisor per axis (1 when
 * the sensor has no scale model); both either polynomials in dT = T - t_ref
 * (tc_apply_poly, exactly the fitted model) or linearly interpolated in the
 * uniform table (tc_apply_table, within the interpolation error stated in the
 * header).  R is the output rotation (identity unless a mounting is set).  Units as in the calibration: degC, rad/s, m/s^2, uT.
 *
 * Define TC_REAL=float before including to compute in single precision. */
#ifndef THERMOCAL_APPLY_H
#define THERMOCAL_APPLY_H

#ifndef TC_REAL
#define TC_REAL double
#endif
#define TC_MAX_COEFFS 8

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    double t_ref, t_min, t_max;          /* degC */
    double matrix[9];                    /* M, row major */
    double rotation[9];                  /* R, row major (output axes) */
    int n_bias;                          /* coefficients per axis, low order first */
    double bias_coeffs[3][TC_MAX_COEFFS];
    int n_scale;
    double scale_coeffs[3][TC_MAX_COEFFS];
    double table_t0, table_step;         /* degC */
    int table_n;
    const double *bias_table;            /* table_n x 3 */
    const double *scale_table;           /* table_n x 3 */
} tc_sensor_t;

/* Both return 1 when temp_c was outside [t_min, t_max] (clamped), else 0. */
int tc_apply_poly(const tc_sensor_t *s, TC_REAL temp_c, const TC_REAL raw[3], TC_REAL out[3]);
int tc_apply_table(const tc_sensor_t *s, TC_REAL temp_c, const TC_REAL raw[3], TC_REAL out[3]);

/* b(T) and k(T) alone (e.g. to feed another firmware's own correction). */
int tc_bias_scale_poly(const tc_sensor_t *s, TC_REAL temp_c, TC_REAL bias[3], TC_REAL scale[3]);
int tc_bias_scale_table(const tc_sensor_t *s, TC_REAL temp_c, TC_REAL bias[3], TC_REAL scale[3]);

#ifdef __cplusplus
}
#endif
#endif /* THERMOCAL_APPLY_H */
