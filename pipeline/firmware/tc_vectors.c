/* Test-vector runner for thermocal_apply.c.
 * Build: cc -O2 -DTC_CAL_HEADER='"UNIT_cal.h"' -I. -I<unit dir> tc_vectors.c thermocal_apply.c -lm
 * stdin, one vector a line:  <sensor g|a|m> <mode p|t> <temp_c> <x> <y> <z>
 * stdout, one line each:     <x> <y> <z> <clamped>   (%.17g) */
#include <stdio.h>
#include <string.h>
#include "thermocal_apply.h"
#ifndef TC_CAL_HEADER
#error "define TC_CAL_HEADER as the per-unit header, e.g. -DTC_CAL_HEADER='\"SIM0001_cal.h\"'"
#endif
#include TC_CAL_HEADER

static const tc_sensor_t *pick(char c)
{
#if TC_HAS_GYRO
    if (c == 'g') return &TC_GYRO;
#endif
#if TC_HAS_ACCEL
    if (c == 'a') return &TC_ACCEL;
#endif
#if TC_HAS_MAG
    if (c == 'm') return &TC_MAG;
#endif
    (void)c;
    return 0;
}

int main(void)
{
    char sensor[8], mode[8];
    double t, in[3];
    TC_REAL x[3], y[3];
    int line = 0;
    while (scanf("%7s %7s %lf %lf %lf %lf", sensor, mode, &t, &in[0], &in[1], &in[2]) == 6) {
        const tc_sensor_t *s = pick(sensor[0]);
        int clamped, i;
        line++;
        if (!s) {
            fprintf(stderr, "line %d: sensor '%s' not in this calibration\n", line, sensor);
            return 2;
        }
        for (i = 0; i < 3; i++)
            x[i] = (TC_REAL)in[i];
        clamped = mode[0] == 't' ? tc_apply_table(s, (TC_REAL)t, x, y)
                                 : tc_apply_poly(s, (TC_REAL)t, x, y);
        printf("%.17g %.17g %.17g %d\n", (double)y[0], (double)y[1], (double)y[2], clamped);
    }
    return 0;
}
