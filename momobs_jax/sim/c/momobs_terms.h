/*
 * momobs_terms.h -- the momentum observer's inputs at one sample with MuJoCo's C library:
 * (tau + qfrc_passive, C^T qd - g, M qd), the one copy the closed-loop simulator
 * (closed_loop.c) and the deployable runtime (momobs_jax/export/c/momobs_mujoco.h) share.
 * Header only, C99 with <mujoco/mujoco.h>.
 */
#ifndef MOMOBS_TERMS_H
#define MOMOBS_TERMS_H

#include <mujoco/mujoco.h>

/* The terms without checks on a model m whose constraints and contacts are disabled, and its
 * data d (work: 14 nv doubles; after it, work + 12 nv holds Mdot qd). */
static inline void momobs_observer_terms(const mjModel *m, mjData *d, const double *q,
                                         const double *qd, const double *tau_m, double *o_tau,
                                         double *o_beta, double *o_p, double *work)
{
    int nv = m->nv, b, i;
    double *jp = work, *jr = jp + 3 * nv, *jdp = jr + 3 * nv, *jdr = jdp + 3 * nv;
    double *mdot = jdr + 3 * nv, *tmp = mdot + nv;
    mju_copy(d->qpos, q, m->nq);
    mju_copy(d->qvel, qd, nv);
    mj_fwdPosition(m, d);
    mj_fwdVelocity(m, d);
    mj_mulM(m, d, o_p, qd);
    for (i = 0; i < nv; i++) o_tau[i] = tau_m[i] + d->qfrc_passive[i];
    /* Mdot qd = sum_b m (Jp'^T v + Jp^T Jp' qd) + Jr'^T I w + Jr^T (w x I w) + Jr^T I Jr' qd */
    mju_zero(mdot, nv);
    for (b = 1; b < m->nbody; b++) {
        double mass = m->body_mass[b], v[3], a[3], w[3], wd[3], Iw[3], h[3], Iwd[3], R[9], Il[3];
        mj_jac(m, d, jp, jr, d->xipos + 3 * b, b);
        mj_jacDot(m, d, jdp, jdr, d->xipos + 3 * b, b);
        mju_mulMatVec(v, jp, qd, 3, nv);
        mju_mulMatVec(a, jdp, qd, 3, nv);
        mju_mulMatVec(w, jr, qd, 3, nv);
        mju_mulMatVec(wd, jdr, qd, 3, nv);
        mju_copy(R, d->ximat + 9 * b, 9);
        /* I w = R diag(inertia) R^T w */
        mju_mulMatTVec3(Il, R, w);
        for (i = 0; i < 3; i++) Il[i] *= m->body_inertia[3 * b + i];
        mju_mulMatVec3(Iw, R, Il);
        mju_mulMatTVec3(Il, R, wd);
        for (i = 0; i < 3; i++) Il[i] *= m->body_inertia[3 * b + i];
        mju_mulMatVec3(Iwd, R, Il);
        mju_cross(h, w, Iw);
        for (i = 0; i < 3; i++) {
            v[i] *= mass;
            a[i] *= mass;
            h[i] += Iwd[i];
        }
        mju_mulMatTVec(tmp, jdp, v, 3, nv);
        mju_addTo(mdot, tmp, nv);
        mju_mulMatTVec(tmp, jp, a, 3, nv);
        mju_addTo(mdot, tmp, nv);
        mju_mulMatTVec(tmp, jdr, Iw, 3, nv);
        mju_addTo(mdot, tmp, nv);
        mju_mulMatTVec(tmp, jr, h, 3, nv);
        mju_addTo(mdot, tmp, nv);
    }
    /* beta = C^T qd - g = Mdot qd - (qfrc_bias - g) - g = Mdot qd - qfrc_bias */
    for (i = 0; i < nv; i++) o_beta[i] = mdot[i] - d->qfrc_bias[i];
}

#endif /* MOMOBS_TERMS_H */
