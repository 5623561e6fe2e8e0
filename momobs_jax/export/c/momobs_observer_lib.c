/*
 * momobs_observer_lib.c -- the shared library momobs-jax builds from momobs_observer.h for
 * Python (ctypes): the header's functions, plus whole-trajectory rollouts (the tests' and the
 * benchmark's driver) and the sizes Python checks its struct mirrors against.
 *
 *   cc -std=c99 -O2 -ffp-contract=off -fPIC -shared momobs_observer_lib.c -o libmomobs.so -lm
 */
#define MOMOBS_IMPLEMENTATION
#include "momobs_observer.h"

#include <stddef.h>

int momobs_abi_version(void) { return MOMOBS_ABI_VERSION; }
int momobs_max_joints(void) { return MOMOBS_MAX_JOINTS; }
size_t momobs_sizeof_config_d(void) { return sizeof(momobs_config_d); }
size_t momobs_sizeof_observer_d(void) { return sizeof(momobs_d); }
size_t momobs_sizeof_config_f(void) { return sizeof(momobs_config_f); }
size_t momobs_sizeof_observer_f(void) { return sizeof(momobs_f); }
/* The joint of an observer's last init or step error, -1 if none (Python's error messages). */
int momobs_error_joint_d(const momobs_d *obs) { return obs->error_joint; }
int momobs_error_joint_f(const momobs_f *obs) { return obs->error_joint; }

/* T samples of row-major (T, n) inputs through a fresh observer (the checked momobs_step):
 * tau_ext (T, n) and, where flags is not NULL, flags (T, n). qd may be NULL without friction.
 * Returns MOMOBS_OK or the first error code (a refused sample stops the rollout). */
#define MOMOBS__ROLLOUT(real, sfx)                                                            \
    int momobs_rollout##sfx(const momobs_config##sfx *cfg, long T, const real *tau,           \
                            const real *beta, const real *p, const real *qd, real *tau_ext,   \
                            int *flags)                                                       \
    {                                                                                         \
        momobs##sfx obs;                                                                      \
        long k;                                                                               \
        int n, status = momobs_init##sfx(&obs, cfg);                                          \
        if (status != MOMOBS_OK) return status;                                               \
        n = cfg->n;                                                                           \
        for (k = 0; k < T; ++k) {                                                             \
            long o = k * n;                                                                   \
            status = momobs_step##sfx(&obs, tau + o, beta + o, p + o, qd ? qd + o : NULL,     \
                                      tau_ext + o, flags ? flags + o : NULL);                 \
            if (status < 0) return status;                                                    \
        }                                                                                     \
        return MOMOBS_OK;                                                                     \
    }

MOMOBS__ROLLOUT(double, _d)
MOMOBS__ROLLOUT(float, _f)

/* Python's per-sample path: the buffers are bound once, so that one step is a ctypes call
 * of one argument -- argument conversion dominates a call from Python --, at the configured
 * dt (momobs_step_bound_cfg) or at the dt Python wrote into a bound one-element buffer
 * (momobs_step_bound_at, after momobs_bind_dt), and the flags come out as bytes (0/1) that
 * numpy reads as booleans without a conversion. The step is the header's checked one: a
 * sample with a NaN or infinite input (MOMOBS_ERR_INPUT), or one that would make the state
 * or the estimate non-finite (MOMOBS_ERR_OVERFLOW), is refused and leaves the state, the
 * outputs and the flags as they were; momobs_error_joint says at which joint. */
#define MOMOBS__BOUND(real, sfx)                                                              \
    typedef struct {                                                                          \
        momobs##sfx *obs;                                                                     \
        const real *tau, *beta, *p, *qd;                                                      \
        real *tau_ext;                                                                        \
        unsigned char *flags;                                                                 \
        const real *dt;                                                                       \
        int scratch[MOMOBS_MAX_JOINTS];                                                       \
    } momobs_bound##sfx;                                                                      \
    size_t momobs_sizeof_bound##sfx(void) { return sizeof(momobs_bound##sfx); }               \
    void momobs_bind##sfx(momobs_bound##sfx *b, momobs##sfx *obs, const real *tau,            \
                          const real *beta, const real *p, const real *qd, real *tau_ext,     \
                          unsigned char *flags)                                               \
    {                                                                                         \
        b->obs = obs;                                                                         \
        b->tau = tau;                                                                         \
        b->beta = beta;                                                                       \
        b->p = p;                                                                             \
        b->qd = qd;                                                                           \
        b->tau_ext = tau_ext;                                                                 \
        b->flags = flags;                                                                     \
        b->dt = NULL;                                                                         \
    }                                                                                         \
    void momobs_bind_dt##sfx(momobs_bound##sfx *b, const real *dt) { b->dt = dt; }            \
    int momobs_step_bound##sfx(momobs_bound##sfx *b, real dt)                                 \
    {                                                                                         \
        const momobs_config##sfx *c = &b->obs->cfg;                                           \
        int j, status = momobs_step_dt##sfx(b->obs, dt, b->tau, b->beta, b->p,                \
                                            c->use_friction || c->use_state_thresholds ? b->qd \
                                                                                       : NULL, \
                                            b->tau_ext, b->scratch);                          \
        if (status >= 0)                                                                      \
            for (j = 0; j < b->obs->cfg.n; ++j) b->flags[j] = (unsigned char)b->scratch[j];   \
        return status;                                                                        \
    }                                                                                         \
    int momobs_step_bound_cfg##sfx(momobs_bound##sfx *b)                                      \
    {                                                                                         \
        return momobs_step_bound##sfx(b, b->obs->cfg.dt);                                     \
    }                                                                                         \
    int momobs_step_bound_at##sfx(momobs_bound##sfx *b)                                       \
    {                                                                                         \
        if (!b->dt) return MOMOBS_ERR_NULL;                                                   \
        return momobs_step_bound##sfx(b, *b->dt);                                             \
    }

MOMOBS__BOUND(double, _d)
MOMOBS__BOUND(float, _f)
