/*
 * momobs_mujoco_lib.c -- the shared library momobs-jax builds for OnlineObserver.step(q, qd,
 * tau): the runtime's own library (momobs_observer_lib.c, the same functions, so Python wraps
 * it as the runtime) plus momobs_mujoco.h's terms and step, linked against MuJoCo, and a
 * bound step of one argument for Python's per-sample call.
 *
 *   cc -std=c99 -O2 -ffp-contract=off -fPIC -shared momobs_mujoco_lib.c -I<mujoco>/include
 *      -I. -I<momobs_jax/sim/c> -lmujoco -lm -o libmomobs_mujoco.so
 */
#include "momobs_observer_lib.c"

#include "momobs_mujoco.h"

int momobs_mujoco_abi_version(void) { return MOMOBS_MUJOCO_ABI_VERSION; }
size_t momobs_sizeof_dynamics(void) { return sizeof(momobs_dynamics); }
/* The last sample's terms (for Python's error messages). */
void momobs_dynamics_last(const momobs_dynamics *dyn, double *tau, double *beta, double *p)
{
    memcpy(tau, dyn->tau, sizeof(double) * (size_t)dyn->nv);
    memcpy(beta, dyn->beta, sizeof(double) * (size_t)dyn->nv);
    memcpy(p, dyn->p, sizeof(double) * (size_t)dyn->nv);
}

/* Python's per-sample path from (q, qd, tau): the buffers bound once, one argument per call
 * (as momobs_bound_d), at the configured dt or at the dt Python wrote into a bound cell. */
typedef struct {
    momobs_d *obs;
    momobs_dynamics *dyn;
    const double *q, *qd, *tau;
    double *tau_ext;
    unsigned char *flags;
    const double *dt;
    int scratch[MOMOBS_MAX_JOINTS];
} momobs_bound_mujoco;

size_t momobs_sizeof_bound_mujoco(void) { return sizeof(momobs_bound_mujoco); }

void momobs_bind_mujoco(momobs_bound_mujoco *b, momobs_d *obs, momobs_dynamics *dyn,
                        const double *q, const double *qd, const double *tau, double *tau_ext,
                        unsigned char *flags, const double *dt)
{
    b->obs = obs;
    b->dyn = dyn;
    b->q = q;
    b->qd = qd;
    b->tau = tau;
    b->tau_ext = tau_ext;
    b->flags = flags;
    b->dt = dt;
}

static int momobs__bound_mujoco(momobs_bound_mujoco *b, double dt)
{
    int j, status = momobs_step_mujoco_dt_d(b->obs, b->dyn, dt, b->q, b->qd, b->tau,
                                            b->tau_ext, b->scratch);
    if (status >= 0)
        for (j = 0; j < b->obs->cfg.n; ++j) b->flags[j] = (unsigned char)b->scratch[j];
    return status;
}

int momobs_step_bound_mujoco(momobs_bound_mujoco *b)
{
    return momobs__bound_mujoco(b, b->obs->cfg.dt);
}

int momobs_step_bound_mujoco_at(momobs_bound_mujoco *b)
{
    if (!b->dt) return MOMOBS_ERR_NULL;
    return momobs__bound_mujoco(b, *b->dt);
}

/* T samples of row-major (T, n) q, qd, tau through a fresh observer on dyn's model: tau_ext
 * (T, n) (the benchmark's C-in-C path and the tests' whole-run check). The first error
 * stops it and is returned. */
int momobs_rollout_mujoco_d(const momobs_config_d *cfg, momobs_dynamics *dyn, long T,
                            const double *q, const double *qd, const double *tau,
                            double *tau_ext)
{
    momobs_d obs;
    long k;
    int status = momobs_init_d(&obs, cfg);
    if (status != MOMOBS_OK) return status;
    for (k = 0; k < T; ++k) {
        long o = k * cfg->n;
        status = momobs_step_mujoco_d(&obs, dyn, q + o, qd + o, tau + o, tau_ext + o, NULL);
        if (status < 0) return status;
    }
    return MOMOBS_OK;
}

/* The terms alone over T samples (the benchmark's share of the dynamics in a step). */
int momobs_terms_rollout(momobs_dynamics *dyn, long T, const double *q, const double *qd,
                         const double *tau, double *tau_known, double *beta, double *p)
{
    long k;
    for (k = 0; k < T; ++k) {
        long o = k * dyn->nv;
        int status = momobs_terms(dyn, q + o, qd + o, tau + o, tau_known + o, beta + o, p + o);
        if (status != MOMOBS_OK) return status;
    }
    return MOMOBS_OK;
}
