/* thermocal on-board magnetometer fit (C99, no heap; libm: sqrt, fabs, and fma in float).
 * Part of thermocal; the Python twin is thermocal.models.linearised (same steps,
 * same iteration counts in double precision).  docs/embedded-fit.md describes it.
 *
 * Streaming use:
 *
 *     tc_fit_t fit;                                 (the whole state: fixed size)
 *     tc_fit_init(&fit, &start);                    start: factory calibration or NULL
 *     for each sample: tc_fit_add(&fit, mag_ut, accel_or_NULL);
 *     tc_fit_result_t r;
 *     int status = tc_fit_solve(&fit, TC_FIT_MODEL_12, &r);
 *
 * Corrected field (body frame, |b| = r.field_ut):  b = r.matrix (m - r.offset_ut).
 * accel is the calibrated specific force in the body frame (up when still), any
 * unit: only its direction is used; give it only for samples taken at rest.
 *
 * Models: TC_FIT_MODEL_3 (offsets + one gain), TC_FIT_MODEL_9 (offsets +
 * symmetric matrix), TC_FIT_MODEL_12 (offsets + full matrix with the constant
 * dot product between field direction and gravity; needs accel on every sample),
 * all by the linearised (Gauss-Newton) fit of offsets and matrix; TC_FIT_CLASSIC
 * (Marchent & Foster quadric + cyclic-Jacobi eigen step).
 *
 * Define TC_REAL=float before including to compute in single precision; compile
 * thermocal_fit.c with -DTC_FIT_NO_CLASSIC to leave TC_FIT_CLASSIC out (smaller code). */
#ifndef THERMOCAL_FIT_H
#define THERMOCAL_FIT_H

#include <stddef.h>
#include <stdint.h>

#ifndef TC_REAL
#define TC_REAL double
#endif
#ifndef TC_ACC
#define TC_ACC TC_REAL          /* type of the accumulated sums */
#endif

/* models */
#define TC_FIT_CLASSIC 1
#define TC_FIT_MODEL_3 3
#define TC_FIT_MODEL_9 9
#define TC_FIT_MODEL_12 12

/* status (the return value of tc_fit_solve) */
#define TC_FIT_OK 0             /* converged, every acceptance check passed */
#define TC_FIT_NOT_CONVERGED 1  /* no convergence in TC_FIT_MAX_ITER steps (result = last) */
#define TC_FIT_DEGENERATE 2     /* singular normal equations, hyperboloid / imaginary quadric */
#define TC_FIT_POOR_COVERAGE 3  /* < 10 samples, planar data, or too few direction cells */
#define TC_FIT_REJECTED 4       /* converged, but an acceptance check failed (failed_checks) */
#define TC_FIT_NO_ACCEL 5       /* model 12 without an accelerometer reading on every sample */
#define TC_FIT_BAD_MODEL 6

/* failed_checks bits */
#define TC_CHECK_FIELD 1u       /* field_ut outside [field_min_ut, field_max_ut] */
#define TC_CHECK_OFFSET 2u      /* an offset beyond offset_max_ut */
#define TC_CHECK_CONDITION 4u   /* cond(matrix) > condition_max */
#define TC_CHECK_RESIDUAL 8u    /* residual RMS / field > residual_max_frac */
#define TC_CHECK_COVERAGE 16u   /* direction cells seen / 32 < coverage_min */
#define TC_CHECK_DIP_STD 32u    /* model 12: dip spread > dip_std_max_deg */
#define TC_CHECK_THICKNESS 64u  /* data nearly planar (no solution attempted) */

typedef struct {
    TC_REAL field_min_ut, field_max_ut, offset_max_ut, condition_max;
    TC_REAL residual_max_frac, coverage_min, dip_std_max_deg;
} tc_fit_limits_t;

/* The unit's starting point, e.g. the factory calibration (thermocal export
 * writes it as <unit>_fit_start.h).  Its offset and field set the normalisation,
 * the field-direction cells are centred on its offset, model 12 starts from its
 * matrix, and its limits are the acceptance limits. */
typedef struct {
    TC_REAL offset_ut[3];
    TC_REAL matrix[9];          /* row major, |det| = 1 */
    TC_REAL field_ut;
    tc_fit_limits_t limits;
} tc_fit_start_t;

/* The accumulator state: sums of the normalised reading m' = (m - ref)/scale, in sum[]:
 * [0, 35) S: monomials of degree <= 4, [35, 95) T: g_i g_k phi(m') for the 6 pairs (i, k),
 * [95, 155) V: g_i x monomials of degree <= 3 (g the unit accelerometer vector), plus two
 * direction-cell masks.  Every sum is compensated: comp[k] holds its low part (sum k =
 * sum[k] + low part) as the upper 16 bits of a binary32, and each addition takes the exact
 * rounding errors of the sum and of the products into it (do not build with -ffast-math).
 * 984 bytes in single precision. */
#define TC_FIT_NSUMS 155
typedef struct {
    TC_ACC sum[TC_FIT_NSUMS];
    int16_t comp[TC_FIT_NSUMS];
    TC_REAL ref[3], centre[3];
    TC_REAL scale, inv_scale;
    uint32_t n, n_acc;
    uint32_t cells_g, cells_m;
    const tc_fit_start_t *start;
} tc_fit_t;

typedef struct {
    int status;
    unsigned failed_checks;
    int model;
    int iterations;             /* Gauss-Newton steps of all stages; classic: Jacobi sweeps */
    TC_REAL offset_ut[3];
    TC_REAL matrix[9];          /* row major, |det| = 1 */
    TC_REAL field_ut;
    TC_REAL dip_deg;            /* when accel was given (else 0, has_dip = 0) */
    int has_dip;
    TC_REAL dip_std_deg;
    TC_REAL residual_rms_ut;
    TC_REAL condition;
    TC_REAL coverage;           /* fraction of the 32 direction cells seen */
    TC_REAL thickness;
    uint32_t n, n_accel;
} tc_fit_result_t;

#ifdef __cplusplus
extern "C" {
#endif

/* start may be NULL (limits: thermocal's defaults); it must outlive the fit. */
void tc_fit_init(tc_fit_t *f, const tc_fit_start_t *start);
/* returns 1 when the sample was used, 0 when skipped (non-finite mag, or |mag| beyond
 * 2^16 times the scale: a glitch that would overflow single-precision sums). accel
 * NULL, zero or non-finite: no accelerometer reading for this sample. */
int tc_fit_add(tc_fit_t *f, const TC_REAL mag[3], const TC_REAL accel[3]);
/* never modifies f: solve as often as wanted while adding samples */
int tc_fit_solve(const tc_fit_t *f, int model, tc_fit_result_t *out);
/* the defaults (thermocal.models.magnetic.DEFAULT_LIMITS) */
void tc_fit_default_limits(tc_fit_limits_t *lim);

/* thermocal_fit_record.c (link it when used): the result as the 132-byte little-endian
 * record `thermocal apply CAL SAMPLES --onboard RECORD` reads back (unit id and the factory
 * run id from <unit>_fit_start.h, <= 16 characters each); returns TC_FIT_RECORD_BYTES. */
#define TC_FIT_RECORD_BYTES 132
size_t tc_fit_record(const tc_fit_result_t *r, const char *unit_id, const char *base_run,
                     unsigned char out[TC_FIT_RECORD_BYTES]);

#ifdef __cplusplus
}
#endif
#endif /* THERMOCAL_FIT_H */
