/*
 * momobs_mujoco.h -- the observer's inputs from measured (q, qd, tau) with MuJoCo's C library,
 * and the checked observer step on them (momobs-jax): what a C or C++ control loop calls
 * with its robot's mjModel, no Python and no JAX per sample.
 *
 * Per sample, on the MEASURED state (docs/dynamics.md, momobs_jax.Robot.observer_input):
 *   tau_known = tau + qfrc_passive(q, qd)                        [N m or N]
 *   beta      = C(q, qd)^T qd - g(q) = Mdot(q, qd) qd - qfrc_bias [N m or N]
 *   p         = M(q) qd                                          [N m s or N s]
 * with Mdot qd summed over the bodies from their com Jacobians and the Jacobians' time
 * derivatives (mj_jac, mj_jacDot): Mdot qd = sum_b m_b (Jp'^T v + Jp^T Jp' qd) + Jr'^T I w
 * + Jr^T (w x I w + I Jr' qd). (C qd + g is MuJoCo's qfrc_bias, so C^T qd - g = Mdot qd -
 * (C qd + g), the identity Mdot = C + C^T.) The model is copied with constraints and
 * contacts disabled: the terms need neither, and a contact in the model is not the
 * observer's business (it estimates it).
 *
 *   In ONE .c file:      #define MOMOBS_IMPLEMENTATION
 *                        #include "momobs_mujoco.h"    (also defines momobs_observer.h's)
 *   Everywhere else:     #include "momobs_mujoco.h"
 *   Compile with -I<mujoco>/include -I<this folder> -I<momobs_jax/sim/c> (momobs_terms.h,
 *   the terms the simulator computes too), link libmujoco and -lm; -ffp-contract=off for
 *   the library's rounding.
 *
 *   momobs_dynamics dyn;
 *   if (momobs_dynamics_init(&dyn, model) != MOMOBS_OK) ...   (allocates: once, at start)
 *   momobs_d obs; ... momobs_init_d(&obs, &cfg) as in momobs_observer.h ...
 *   each sample:  rc = momobs_step_mujoco_d(&obs, &dyn, q, qd, tau, tau_ext, flags);
 *                 rc < 0: refused, nothing written, the observer's state as it was
 *   at the end:   momobs_dynamics_free(&dyn);
 *
 * The step is checked as momobs_step_d is: a NaN or infinite q, qd or tau is refused
 * (MOMOBS_ERR_INPUT) before MuJoCo sees it, terms that come out non-finite (MOMOBS_ERR_INPUT
 * too) and an update that would overflow (MOMOBS_ERR_OVERFLOW) are refused by the observer's
 * checked step: no NaN or overflow ever goes out as an estimate. No allocation per sample.
 * Not thread-safe on one momobs_dynamics (it holds an mjData); use one per thread.
 */
#ifndef MOMOBS_MUJOCO_H
#define MOMOBS_MUJOCO_H

#include <mujoco/mujoco.h>

#include "momobs_observer.h"
#include "momobs_terms.h" /* momobs_observer_terms: momobs_jax/sim/c, the simulator's too */

#define MOMOBS_MUJOCO_ABI_VERSION 1

#ifdef __cplusplus
extern "C" {
#endif

/* Return codes beside momobs_observer.h's. */
enum momobs_mujoco_status {
    MOMOBS_ERR_MODEL = -20,  /* NULL model, nq != nv (free or ball joints) or nv > MAX_JOINTS */
    MOMOBS_ERR_MEMORY = -21, /* the model's copy, its mjData or the workspace: out of memory */
    MOMOBS_ERR_SIZE = -22    /* the observer's n is not the model's nv */
};

typedef struct {
    mjModel *m;          /* the robot's model, copied, constraints and contacts disabled */
    mjData *d;           /* its data (the last sample's kinematics) */
    double *work;        /* 14 nv doubles: Jacobians, their derivatives, Mdot qd */
    int nv;
    /* the last sample's inputs (what the observer stepped on) */
    double tau[MOMOBS_MAX_JOINTS];
    double beta[MOMOBS_MAX_JOINTS];
    double p[MOMOBS_MAX_JOINTS];
} momobs_dynamics;

/* Copy the model (constraints and contacts off) and allocate its data and workspace. */
int momobs_dynamics_init(momobs_dynamics *dyn, const mjModel *model);
/* Free what init allocated (safe on a zeroed or freed one). */
void momobs_dynamics_free(momobs_dynamics *dyn);
/* (tau + qfrc_passive, C^T qd - g, M qd) at one sample; MOMOBS_ERR_INPUT (nothing written)
 * for a NaN or infinite q, qd or tau or a non-finite result. Outputs may alias dyn's. */
int momobs_terms(momobs_dynamics *dyn, const double *q, const double *qd, const double *tau,
                 double *tau_known, double *beta, double *p);
/* The terms, then momobs_step_d on them; returns its result (flagged joints >= 0 or an
 * error code, nothing written on error). qd is passed on for friction compensation. */
int momobs_step_mujoco_d(momobs_d *obs, momobs_dynamics *dyn, const double *q,
                         const double *qd, const double *tau, double *tau_ext, int *flags);
/* The wrench [f; m] (N, N m) that explains tau_ext at one point at configuration q (dyn's
 * data is overwritten with q's kinematics; nothing else depends on it): damped least squares
 * w = (J J^T + damping^2 I)^-1 J tau_ext on the 6 x nv Jacobian of site's origin (site >= 0)
 * or body's centre of mass (site < 0), then in that site's or body's axes, the torque about
 * its origin (momobs_jax.sim.estimation.wrench, moved to the frame). MOMOBS_ERR_MODEL for an
 * id out of range, MOMOBS_ERR_INPUT for a non-finite result (nothing written). */
int momobs_wrench_d(momobs_dynamics *dyn, const double *q, int body, int site,
                    const double *tau_ext, double damping, double *w);
/* The same with a dt of its own (a measured period, > 0). */
int momobs_step_mujoco_dt_d(momobs_d *obs, momobs_dynamics *dyn, double dt, const double *q,
                            const double *qd, const double *tau, double *tau_ext, int *flags);

#ifdef __cplusplus
}
#endif

#endif /* MOMOBS_MUJOCO_H */

/* ------------------------------------------------------------------------------------------ */
#ifdef MOMOBS_IMPLEMENTATION
#ifndef MOMOBS_MUJOCO_IMPLEMENTATION_DONE
#define MOMOBS_MUJOCO_IMPLEMENTATION_DONE

#include <math.h>
#include <stdlib.h>
#include <string.h>

int momobs_dynamics_init(momobs_dynamics *dyn, const mjModel *model)
{
    if (!dyn) return MOMOBS_ERR_NULL;
    memset(dyn, 0, sizeof(*dyn));
    if (!model || model->nq != model->nv || model->nv < 1 || model->nv > MOMOBS_MAX_JOINTS)
        return MOMOBS_ERR_MODEL;
    dyn->m = mj_copyModel(NULL, model);
    if (!dyn->m) return MOMOBS_ERR_MEMORY;
    dyn->m->opt.disableflags |= mjDSBL_CONSTRAINT | mjDSBL_CONTACT;
    dyn->d = mj_makeData(dyn->m);
    dyn->work = (double *)malloc(sizeof(double) * 14 * (size_t)model->nv);
    if (!dyn->d || !dyn->work) {
        momobs_dynamics_free(dyn);
        return MOMOBS_ERR_MEMORY;
    }
    dyn->nv = model->nv;
    return MOMOBS_OK;
}

void momobs_dynamics_free(momobs_dynamics *dyn)
{
    if (!dyn) return;
    if (dyn->d) mj_deleteData(dyn->d);
    if (dyn->m) mj_deleteModel(dyn->m);
    free(dyn->work);
    dyn->d = NULL;
    dyn->m = NULL;
    dyn->work = NULL;
    dyn->nv = 0;
}

static int momobs__all_finite(const double *x, int n)
{
    int i;
    for (i = 0; i < n; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

int momobs_terms(momobs_dynamics *dyn, const double *q, const double *qd, const double *tau,
                 double *tau_known, double *beta, double *p)
{
    double t[MOMOBS_MAX_JOINTS], bt[MOMOBS_MAX_JOINTS], pp[MOMOBS_MAX_JOINTS];
    int nv;
    if (!dyn || !dyn->m || !q || !qd || !tau || !tau_known || !beta || !p)
        return MOMOBS_ERR_NULL;
    nv = dyn->nv;
    if (!momobs__all_finite(q, nv) || !momobs__all_finite(qd, nv) || !momobs__all_finite(tau, nv))
        return MOMOBS_ERR_INPUT;
    momobs_observer_terms(dyn->m, dyn->d, q, qd, tau, t, bt, pp, dyn->work);
    if (!momobs__all_finite(t, nv) || !momobs__all_finite(bt, nv) || !momobs__all_finite(pp, nv))
        return MOMOBS_ERR_INPUT;
    memcpy(tau_known, t, sizeof(double) * (size_t)nv);
    memcpy(beta, bt, sizeof(double) * (size_t)nv);
    memcpy(p, pp, sizeof(double) * (size_t)nv);
    return MOMOBS_OK;
}

int momobs_step_mujoco_dt_d(momobs_d *obs, momobs_dynamics *dyn, double dt, const double *q,
                            const double *qd, const double *tau, double *tau_ext, int *flags)
{
    int status;
    if (!obs || !dyn) return MOMOBS_ERR_NULL;
    if (obs->cfg.n != dyn->nv) return MOMOBS_ERR_SIZE;
    status = momobs_terms(dyn, q, qd, tau, dyn->tau, dyn->beta, dyn->p);
    if (status != MOMOBS_OK) return status;
    return momobs_step_dt_d(obs, dt, dyn->tau, dyn->beta, dyn->p, qd, tau_ext, flags);
}

int momobs_step_mujoco_d(momobs_d *obs, momobs_dynamics *dyn, const double *q,
                         const double *qd, const double *tau, double *tau_ext, int *flags)
{
    if (!obs) return MOMOBS_ERR_NULL;
    return momobs_step_mujoco_dt_d(obs, dyn, obs->cfg.dt, q, qd, tau, tau_ext, flags);
}

int momobs_wrench_d(momobs_dynamics *dyn, const double *q, int body, int site,
                    const double *tau_ext, double damping, double *w)
{
    const mjModel *m;
    mjData *d;
    double A[36], rhs[6], x[6], point[3], R[9], r[3], t[3], *jac;
    int nv, i, j, k;
    if (!dyn || !dyn->m || !q || !tau_ext || !w) return MOMOBS_ERR_NULL;
    m = dyn->m;
    d = dyn->d;
    nv = dyn->nv;
    if (!momobs__all_finite(q, nv) || !momobs__all_finite(tau_ext, nv)) return MOMOBS_ERR_INPUT;
    mju_copy(d->qpos, q, m->nq);
    mj_kinematics(m, d);
    mj_comPos(m, d);
    jac = dyn->work; /* 6 nv: the translational rows, then the rotational (scratch) */
    if (site >= 0) {
        if (site >= m->nsite) return MOMOBS_ERR_MODEL;
        body = m->site_bodyid[site];
        mju_copy3(point, d->site_xpos + 3 * site);
        mju_copy(R, d->site_xmat + 9 * site, 9);
    } else {
        if (body < 1 || body >= m->nbody) return MOMOBS_ERR_MODEL;
        mju_copy3(point, d->xipos + 3 * body);
        mju_copy(R, d->xmat + 9 * body, 9);
    }
    mj_jac(m, d, jac, jac + 3 * nv, point, body);
    for (i = 0; i < 6; i++) {
        rhs[i] = 0;
        for (k = 0; k < nv; k++) rhs[i] += jac[i * nv + k] * tau_ext[k];
        for (j = 0; j < 6; j++) {
            A[6 * i + j] = i == j ? damping * damping : 0;
            for (k = 0; k < nv; k++) A[6 * i + j] += jac[i * nv + k] * jac[j * nv + k];
        }
    }
    if (mju_cholFactor(A, 6, 0) < 6) return MOMOBS_ERR_INPUT;
    mju_cholSolve(x, A, rhs, 6);
    if (site < 0) { /* the torque about the body's origin: + (com - origin) x f */
        mju_sub3(r, point, d->xpos + 3 * body);
        mju_cross(t, r, x);
        mju_addTo3(x + 3, t);
    }
    mju_mulMatTVec3(t, R, x);
    mju_mulMatTVec3(r, R, x + 3);
    for (i = 0; i < 3; i++)
        if (!isfinite(t[i]) || !isfinite(r[i])) return MOMOBS_ERR_INPUT;
    mju_copy3(w, t);
    mju_copy3(w + 3, r);
    return MOMOBS_OK;
}

#endif /* MOMOBS_MUJOCO_IMPLEMENTATION_DONE */
#endif /* MOMOBS_IMPLEMENTATION */
