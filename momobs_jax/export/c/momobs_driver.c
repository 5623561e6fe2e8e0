/*
 * momobs_driver.c -- a stand-alone program running the runtime on a recorded trajectory,
 * with the constants of a header written by `momobs export GAINS --to c` (momobs_gains.h).
 *
 *   cc -std=c99 -O2 -ffp-contract=off -I <dir of momobs_gains.h> -I <dir of momobs_observer.h>
 *      momobs_driver.c -o momobs_driver -lm
 *   ./momobs_driver INPUT OUTPUT
 *
 * INPUT: T rows of 4n doubles (native byte order): tau[n], beta[n], p[n], qd[n].
 * OUTPUT: T rows of n doubles (tau_ext), then T rows of n bytes (flags, 0 or 1).
 * Exit status 0, or 1 with a message on stderr (bad file, init rejected, a sample refused:
 * NaN/inf, or one that would make the state non-finite -- momobs_step_d is checked).
 */
#define MOMOBS_IMPLEMENTATION
#include "momobs_gains.h"

#include <stdio.h>
#include <stdlib.h>

int main(int argc, char **argv)
{
    momobs_config_d cfg;
    momobs_d obs;
    FILE *in, *out;
    double row[4 * MOMOBS_GAINS_N], est[MOMOBS_GAINS_N];
    int flags[MOMOBS_GAINS_N];
    unsigned char *flag_rows = NULL;
    long T = 0, cap = 0, k;
    int status, j;
    const int n = MOMOBS_GAINS_N;

    if (argc != 3) {
        fprintf(stderr, "usage: %s INPUT OUTPUT\n", argv[0]);
        return 1;
    }
    momobs_gains_config_d(&cfg);
    status = momobs_init_d(&obs, &cfg);
    if (status != MOMOBS_OK) {
        fprintf(stderr, "momobs_init_d: %s (joint %d)\n", momobs_status_string(status),
                obs.error_joint);
        return 1;
    }
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (!in || !out) {
        fprintf(stderr, "cannot open %s or %s\n", argv[1], argv[2]);
        return 1;
    }
    while (fread(row, sizeof(double), (size_t)(4 * n), in) == (size_t)(4 * n)) {
        status = momobs_step_d(&obs, row, row + n, row + 2 * n, row + 3 * n, est, flags);
        if (status < 0) {
            fprintf(stderr, "momobs_step_d at sample %ld: %s (joint %d)\n", T,
                    momobs_status_string(status), obs.error_joint);
            return 1;
        }
        if (T == cap) {
            unsigned char *grown;
            cap = cap ? 2 * cap : 1024;
            grown = (unsigned char *)realloc(flag_rows, (size_t)(cap * n));
            if (!grown) {
                fprintf(stderr, "out of memory\n");
                return 1;
            }
            flag_rows = grown;
        }
        for (j = 0; j < n; ++j) flag_rows[T * n + j] = (unsigned char)flags[j];
        fwrite(est, sizeof(double), (size_t)n, out);
        ++T;
    }
    for (k = 0; k < T; ++k) fwrite(flag_rows + k * n, 1, (size_t)n, out);
    free(flag_rows);
    fclose(in);
    fclose(out);
    return 0;
}
