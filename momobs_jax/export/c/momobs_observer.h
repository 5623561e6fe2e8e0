/*
 * momobs_observer.h -- momentum observers for a robot's real-time loop (momobs-jax).
 *
 * The first-order observer (FO, paper eqs. 5-6), the super-twisting SOSM (eq. 7) and the
 * SOSML (eq. 10) of "Sliding Mode Momentum Observers for Estimation of External Torques and
 * Joint Acceleration", in explicit Euler at the sample period, exactly as momobs-jax runs them
 * (momobs_jax/observers/first_order.py, sliding_mode.py; docs/observers.md), with the same
 * operation order, so that a double-precision run equals the library's float64 one.
 *
 * C99, one header, no dependency beyond <math.h> (link with -lm), no allocation, no globals:
 * safe to call from a 1 kHz loop. Every function exists twice: `_d` (double) and `_f` (float).
 *
 *   In ONE .c file:      #define MOMOBS_IMPLEMENTATION
 *                        #include "momobs_observer.h"
 *   Everywhere else:     #include "momobs_observer.h"
 *
 *   momobs_config_d cfg;
 *   momobs_d obs;
 *   momobs_config_default_d(&cfg);          all zero: set kind, n, dt and the gains
 *   cfg.kind = MOMOBS_SOSML; cfg.n = 7; cfg.dt = 1e-3;
 *   ... cfg.S1[j], cfg.T1[j], cfg.S2[j], cfg.T2[j] for j < 7 ...
 *   if (momobs_init_d(&obs, &cfg) != MOMOBS_OK) { ... momobs_status_string(code) ... }
 *   each sample:  rc = momobs_step_d(&obs, tau, beta, p, qd, tau_ext, flags);
 *                 if (rc < 0) { ... the sample was refused, the state is as it was ... }
 *
 * Every step is checked by default: a sample with a NaN or infinite input
 * (MOMOBS_ERR_INPUT), or one whose update would make the state or the estimate NaN or
 * infinite (MOMOBS_ERR_OVERFLOW: a finite but absurd input such as p = 1e308, or 3e38 in
 * float) is refused before anything is written -- state, tau_ext and flags stay as they
 * were, obs.error_joint names the joint -- and the next good sample goes on from there. One
 * such sample taken in would make every later estimate NaN with rc >= 0 and flags 0: a push
 * never detected. momobs_step_unchecked_d skips both checks; use it only where every input
 * is checked upstream (momobs_inputs_finite_d) and bounded.
 *
 * ABI 5 (MOMOBS_ABI_VERSION): state-dependent thresholds (use_state_thresholds,
 * threshold_qd, threshold_qdd, threshold_tau, qdd_cutoff; the observer's qd_prev and qdd).
 * ABI 4: the time-varying Kalman filter (MOMOBS_KF, Q and R as K and
 * K2) and the observer's covariance P11, P12, P22 (after z; every other kind as in ABI 3).
 * ABI 3: the filtered first-order (MOMOBS_FFO), second-order (MOMOBS_MO2), extended-state
 * (MOMOBS_ESO) and disturbance (MOMOBS_DOB) observers and the steady-state Kalman filter
 * (MOMOBS_KFSS), the config's K2 and the observer's third state z.
 * ABI 2: momobs_step and momobs_step_dt refuse what ABI 1's
 * momobs_step_checked refused and, in addition, an update that overflows;
 * momobs_step_checked is gone (momobs_step_dt is it), and ABI 1's unchecked step is
 * momobs_step_unchecked.
 *
 * Inputs per sample, each of n joints, evaluated on the MEASURED state (docs/dynamics.md):
 *   tau   known joint torque: motor torque + modelled passive torque        [N m or N]
 *   beta  C(q, qd)^T qd - g(q)                                             [N m or N]
 *   p     generalised momentum M(q) qd                                     [N m s or N s]
 *   qd    joint velocity; read only when friction compensation or state-dependent
 *         thresholds are on (else may be NULL)
 * Output: tau_ext, the external torque estimate at this sample [N m or N], and optionally
 * flags[j] = 1 where |tau_ext[j]| > h[j] (0 everywhere when thresholds are off), with
 *   h[j] = threshold[j]                                   (constant thresholds), or
 *   h[j] = ((threshold[j] + threshold_qd[j] |qd[j]|) + threshold_qdd[j] |a[j]|)
 *          + threshold_tau[j] |tau[j]|                    (use_state_thresholds = 1),
 *   a[j] = a[j] + lam ((qd[j] - qd_prev[j]) / dt - a[j]),  lam = 1 - exp(-2 pi qdd_cutoff dt)
 *          (computed in double), a = 0 and qd_prev = qd at the first sample; tau as passed
 *          (before friction compensation): momobs_jax.detection's rule, calibrated there
 *          for a false-alarm rate (docs/detection.md).
 *
 * Equations (p~ = p^ - p; per joint; dt is the period the update after this sample covers):
 *   FO:     r_k = K ((p_k - p_0) - I_k);   I_{k+1} = I_k + dt ((tau_k + beta_k) + r_k);  out r_k
 *   SOSML:  e = p^_k - p_k
 *           p^_{k+1} = p^_k + dt ((((tau + beta) - T1 sgn(e) |e|^1/2) - T2 e) + sigma_k)
 *           sigma_{k+1} = sigma_k + dt ((-S1) sgn(e) - S2 e);                    out sigma_k
 *           p^_0 = p_0, sigma_0 = 0, I_0 = 0 (set by the first accepted step after
 *           init/reset).
 *   SOSM:   the SOSML with S2 = T2 = 0, gains S = S1, T = T1 (the library does the same).
 * Friction compensation (optional, per joint), subtracted from tau before the observer:
 *   tau_f = viscous qd + coulomb tanh(qd / v_c) + offset.
 *
 * Exact equality with the library needs the same rounding: compile without -ffast-math and
 * with -ffp-contract=off (no fused multiply-add), as momobs-jax's tests do.
 */
#ifndef MOMOBS_OBSERVER_H
#define MOMOBS_OBSERVER_H

#define MOMOBS_ABI_VERSION 5

/* Largest joint count a config can hold (storage is inline, no allocation). */
#ifndef MOMOBS_MAX_JOINTS
#define MOMOBS_MAX_JOINTS 16
#endif

#ifdef __cplusplus
extern "C" {
#endif

enum momobs_kind {
    MOMOBS_FO = 0,
    MOMOBS_SOSM = 1,
    MOMOBS_SOSML = 2,
    MOMOBS_FFO = 3,
    MOMOBS_MO2 = 4,
    MOMOBS_ESO = 5,
    MOMOBS_DOB = 6,
    MOMOBS_KFSS = 7,
    MOMOBS_KF = 8
};

/* Return codes; steps return the number of flagged joints (>= 0) on success. */
enum momobs_status {
    MOMOBS_OK = 0,
    MOMOBS_ERR_NULL = -1,      /* a required pointer is NULL */
    MOMOBS_ERR_KIND = -2,      /* kind is not one of enum momobs_kind */
    MOMOBS_ERR_JOINTS = -3,    /* n outside 1..MOMOBS_MAX_JOINTS */
    MOMOBS_ERR_DT = -4,        /* dt not finite and > 0 */
    MOMOBS_ERR_GAIN = -5,      /* a gain not finite and > 0 (joint in error_joint) */
    MOMOBS_ERR_THRESHOLD = -6, /* a threshold not finite and > 0, a state-dependent gain not
                                  finite and >= 0, qdd_cutoff not finite and > 0, or state
                                  thresholds without use_thresholds */
    MOMOBS_ERR_FRICTION = -7,  /* viscous/coulomb < 0, v_c <= 0 or a non-finite value */
    MOMOBS_ERR_STATE = -8,     /* step on an observer whose init failed or never ran */
    MOMOBS_ERR_INPUT = -9,     /* a sample's input is NaN or infinite (joint in error_joint) */
    MOMOBS_ERR_OVERFLOW = -10  /* the sample would make the state or the estimate NaN or
                                  infinite (joint in error_joint) */
};

/* Configuration (per joint j < n). FO reads K; SOSM reads S1 (= S) and T1 (= T); SOSML reads
 * S1, T1, S2, T2; FFO reads K and K2 (= W, the low-pass bandwidth); MO2 reads K (= K1) and
 * K2; ESO reads K (= W0, its bandwidth in rad/s); DOB reads K (= G, its Q filter's
 * cut-off); KFSS reads K (= L1) and K2 (= L2); KF reads K (= Q, tau_e's random-walk
 * intensity in (N m)^2/s) and K2 (= R, the momentum's noise variance in X^2). Units as in
 * the paper otherwise: K, K2, T2 in 1/s, T1 in X^1/2/s, S1 in X/s^2, S2 in 1/s^2
 * (X = N m s or N s). */
typedef struct {
    int kind;
    int n;
    double dt; /* s, > 0 */
    double K[MOMOBS_MAX_JOINTS];
    double S1[MOMOBS_MAX_JOINTS];
    double T1[MOMOBS_MAX_JOINTS];
    double S2[MOMOBS_MAX_JOINTS];
    double T2[MOMOBS_MAX_JOINTS];
    double K2[MOMOBS_MAX_JOINTS];
    int use_thresholds;                    /* 1: flags[j] = |tau_ext[j]| > threshold[j] */
    double threshold[MOMOBS_MAX_JOINTS];   /* N m or N, > 0 */
    int use_friction;                      /* 1: subtract tau_f from tau (needs qd) */
    double viscous[MOMOBS_MAX_JOINTS];     /* N m s/rad, >= 0 */
    double coulomb[MOMOBS_MAX_JOINTS];     /* N m, >= 0 */
    double v_c[MOMOBS_MAX_JOINTS];         /* rad/s, > 0: width of the tanh */
    double offset[MOMOBS_MAX_JOINTS];      /* N m, finite */
    int use_state_thresholds;              /* 1: thresholds grow with |qd|, |a|, |tau| */
    double threshold_qd[MOMOBS_MAX_JOINTS];  /* N m s/rad, >= 0 */
    double threshold_qdd[MOMOBS_MAX_JOINTS]; /* N m s^2/rad, >= 0 */
    double threshold_tau[MOMOBS_MAX_JOINTS]; /* 1, >= 0 */
    double qdd_cutoff;                       /* Hz, > 0: the acceleration's low-pass */
} momobs_config_d;

typedef struct {
    momobs_config_d cfg;
    /* x: FO, FFO, MO2: I_k; SOSM/SOSML: p^_k; ESO: z1_k; DOB: p_(k-1); KFSS, KF: p
     *    predicted
     * y: FO, FFO, MO2: p_0; SOSM/SOSML: sigma_k; ESO: z2_k; DOB: tau + beta at k-1; KFSS,
     *    KF: d predicted
     * z: FFO, DOB: f_(k-1); MO2: r_k; else unused
     * P11, P12, P22: KF: the predicted covariance's entries (p, p), (p, d), (d, d); else 0 */
    double x[MOMOBS_MAX_JOINTS];
    double y[MOMOBS_MAX_JOINTS];
    double z[MOMOBS_MAX_JOINTS];
    double P11[MOMOBS_MAX_JOINTS];
    double P12[MOMOBS_MAX_JOINTS];
    double P22[MOMOBS_MAX_JOINTS];
    double qd_prev[MOMOBS_MAX_JOINTS]; /* state thresholds: the last accepted qd */
    double qdd[MOMOBS_MAX_JOINTS];     /* state thresholds: the filtered acceleration a */
    int ready;                   /* 1 after a successful init */
    int started;                 /* 1 once the first sample set the initial state */
    int error_joint;             /* joint of the last init or step error, -1 if none */
} momobs_d;

typedef struct {
    int kind;
    int n;
    float dt;
    float K[MOMOBS_MAX_JOINTS];
    float S1[MOMOBS_MAX_JOINTS];
    float T1[MOMOBS_MAX_JOINTS];
    float S2[MOMOBS_MAX_JOINTS];
    float T2[MOMOBS_MAX_JOINTS];
    float K2[MOMOBS_MAX_JOINTS];
    int use_thresholds;
    float threshold[MOMOBS_MAX_JOINTS];
    int use_friction;
    float viscous[MOMOBS_MAX_JOINTS];
    float coulomb[MOMOBS_MAX_JOINTS];
    float v_c[MOMOBS_MAX_JOINTS];
    float offset[MOMOBS_MAX_JOINTS];
    int use_state_thresholds;
    float threshold_qd[MOMOBS_MAX_JOINTS];
    float threshold_qdd[MOMOBS_MAX_JOINTS];
    float threshold_tau[MOMOBS_MAX_JOINTS];
    float qdd_cutoff;
} momobs_config_f;

typedef struct {
    momobs_config_f cfg;
    float x[MOMOBS_MAX_JOINTS];
    float y[MOMOBS_MAX_JOINTS];
    float z[MOMOBS_MAX_JOINTS];
    float P11[MOMOBS_MAX_JOINTS];
    float P12[MOMOBS_MAX_JOINTS];
    float P22[MOMOBS_MAX_JOINTS];
    float qd_prev[MOMOBS_MAX_JOINTS];
    float qdd[MOMOBS_MAX_JOINTS];
    int ready;
    int started;
    int error_joint;
} momobs_f;

/* A readable name of a return code. */
const char *momobs_status_string(int status);

#define MOMOBS__DECLARE(real, sfx)                                                            \
    /* Every field zero (kind FO, n 0, dt 0: init rejects it until you fill it in). */        \
    void momobs_config_default##sfx(momobs_config##sfx *cfg);                                 \
    /* Check cfg and copy it; the next step is sample 0. MOMOBS_OK or an error code. */       \
    int momobs_init##sfx(momobs##sfx *obs, const momobs_config##sfx *cfg);                    \
    /* Forget the state: the next step is sample 0 again (the config is kept). */             \
    void momobs_reset##sfx(momobs##sfx *obs);                                                 \
    /* One sample at the configured dt; flags may be NULL. The number of flagged joints       \
     * (>= 0), or an error code with nothing written: MOMOBS_ERR_INPUT for a NaN or           \
     * infinite input (tau, beta, p; qd with friction on), MOMOBS_ERR_OVERFLOW for a sample   \
     * whose update would make the state or the estimate NaN or infinite. */                  \
    int momobs_step##sfx(momobs##sfx *obs, const real *tau, const real *beta, const real *p,  \
                         const real *qd, real *tau_ext, int *flags);                          \
    /* momobs_step with a dt of its own (> 0), e.g. a measured period; the same checks. */    \
    int momobs_step_dt##sfx(momobs##sfx *obs, real dt, const real *tau, const real *beta,     \
                            const real *p, const real *qd, real *tau_ext, int *flags);        \
    /* UNCHECKED: momobs_step_dt without the NaN/inf and overflow checks (the same numbers    \
     * on samples it would accept). One bad sample poisons the state for good, silently:      \
     * every later estimate NaN, rc >= 0, flags 0. Only for inputs checked upstream. */       \
    int momobs_step_unchecked##sfx(momobs##sfx *obs, real dt, const real *tau,                \
                                   const real *beta, const real *p, const real *qd,           \
                                   real *tau_ext, int *flags);                                \
    /* 1 if every input a step reads is finite (tau, beta, p; qd with friction on), else 0    \
     * (also 0 for a NULL pointer the step needs). */                                         \
    int momobs_inputs_finite##sfx(const momobs##sfx *obs, const real *tau, const real *beta,  \
                                  const real *p, const real *qd);

MOMOBS__DECLARE(double, _d)
MOMOBS__DECLARE(float, _f)

#ifdef __cplusplus
}
#endif

#endif /* MOMOBS_OBSERVER_H */

/* ------------------------------------------------------------------------------------------ */
#ifdef MOMOBS_IMPLEMENTATION
#ifndef MOMOBS_IMPLEMENTATION_DONE
#define MOMOBS_IMPLEMENTATION_DONE

#include <math.h>
#include <string.h>

const char *momobs_status_string(int status)
{
    switch (status) {
    case MOMOBS_OK: return "ok";
    case MOMOBS_ERR_NULL: return "a required pointer is NULL";
    case MOMOBS_ERR_KIND: return "kind must be one of enum momobs_kind (MOMOBS_FO ... MOMOBS_KF)";
    case MOMOBS_ERR_JOINTS: return "n must be between 1 and MOMOBS_MAX_JOINTS";
    case MOMOBS_ERR_DT: return "dt must be finite and > 0";
    case MOMOBS_ERR_GAIN: return "every gain must be finite and > 0";
    case MOMOBS_ERR_THRESHOLD:
        return "every threshold must be finite and > 0, every state-dependent gain finite and "
               ">= 0, qdd_cutoff finite and > 0 (state thresholds need use_thresholds)";
    case MOMOBS_ERR_FRICTION:
        return "friction needs viscous >= 0, coulomb >= 0, v_c > 0, all finite";
    case MOMOBS_ERR_STATE: return "the observer was not initialised (or its init failed)";
    case MOMOBS_ERR_INPUT: return "an input (tau, beta, p or qd) is NaN or infinite";
    case MOMOBS_ERR_OVERFLOW:
        return "the sample would make the observer's state or estimate NaN or infinite";
    default: return "unknown status";
    }
}

/* The body of both precisions: `real` the type, `sfx` the suffix, SQRT/FABS/TANH the libm
 * functions of that type. The arithmetic below is written in the library's operation order
 * (docs/observers.md); do not "simplify" it, or double runs stop equalling float64 ones. */
#define MOMOBS__DEFINE(real, sfx, SQRT, FABS, TANH)                                           \
    static int momobs__positive##sfx(real x) { return x > (real)0 && isfinite(x); }           \
    static int momobs__gain_ok##sfx(real x) { return x >= (real)0 && isfinite(x); }           \
    /* Does a step read qd? (friction compensation, state-dependent thresholds) */            \
    static int momobs__reads_qd##sfx(const momobs_config##sfx *c)                             \
    {                                                                                         \
        return c->use_friction || c->use_state_thresholds;                                    \
    }                                                                                         \
                                                                                              \
    static real momobs__sign##sfx(real x)                                                     \
    {                                                                                         \
        return x > (real)0 ? (real)1 : (x < (real)0 ? (real)-1 : (real)0);                    \
    }                                                                                         \
                                                                                              \
    void momobs_config_default##sfx(momobs_config##sfx *cfg)                                  \
    {                                                                                         \
        if (cfg) memset(cfg, 0, sizeof *cfg);                                                 \
    }                                                                                         \
                                                                                              \
    void momobs_reset##sfx(momobs##sfx *obs)                                                  \
    {                                                                                         \
        if (obs) obs->started = 0;                                                            \
    }                                                                                         \
                                                                                              \
    int momobs_init##sfx(momobs##sfx *obs, const momobs_config##sfx *cfg)                     \
    {                                                                                         \
        int j;                                                                                \
        if (!obs) return MOMOBS_ERR_NULL;                                                     \
        obs->ready = 0;                                                                       \
        obs->started = 0;                                                                     \
        obs->error_joint = -1;                                                                \
        if (!cfg) return MOMOBS_ERR_NULL;                                                     \
        if (cfg->kind < MOMOBS_FO || cfg->kind > MOMOBS_KF) return MOMOBS_ERR_KIND;           \
        if (cfg->n < 1 || cfg->n > MOMOBS_MAX_JOINTS) return MOMOBS_ERR_JOINTS;               \
        if (!momobs__positive##sfx(cfg->dt)) return MOMOBS_ERR_DT;                            \
        if (cfg->use_state_thresholds &&                                                      \
            !(cfg->use_thresholds && momobs__positive##sfx(cfg->qdd_cutoff)))                 \
            return MOMOBS_ERR_THRESHOLD;                                                      \
        for (j = 0; j < cfg->n; ++j) {                                                        \
            int ok;                                                                           \
            obs->error_joint = j;                                                             \
            if (cfg->kind == MOMOBS_FO || cfg->kind == MOMOBS_ESO || cfg->kind == MOMOBS_DOB) \
                ok = momobs__positive##sfx(cfg->K[j]);                                        \
            else if (cfg->kind == MOMOBS_FFO || cfg->kind == MOMOBS_MO2 ||                    \
                     cfg->kind == MOMOBS_KFSS || cfg->kind == MOMOBS_KF)                      \
                ok = momobs__positive##sfx(cfg->K[j]) && momobs__positive##sfx(cfg->K2[j]);   \
            else                                                                              \
                ok = momobs__positive##sfx(cfg->S1[j]) && momobs__positive##sfx(cfg->T1[j]) &&\
                     (cfg->kind == MOMOBS_SOSM || (momobs__positive##sfx(cfg->S2[j]) &&       \
                                                   momobs__positive##sfx(cfg->T2[j])));       \
            if (!ok) return MOMOBS_ERR_GAIN;                                                  \
            if (cfg->use_thresholds && !momobs__positive##sfx(cfg->threshold[j]))             \
                return MOMOBS_ERR_THRESHOLD;                                                  \
            if (cfg->use_state_thresholds &&                                                  \
                !(momobs__gain_ok##sfx(cfg->threshold_qd[j]) &&                               \
                  momobs__gain_ok##sfx(cfg->threshold_qdd[j]) &&                              \
                  momobs__gain_ok##sfx(cfg->threshold_tau[j])))                               \
                return MOMOBS_ERR_THRESHOLD;                                                  \
            if (cfg->use_friction &&                                                          \
                !(cfg->viscous[j] >= (real)0 && isfinite(cfg->viscous[j]) &&                  \
                  cfg->coulomb[j] >= (real)0 && isfinite(cfg->coulomb[j]) &&                  \
                  momobs__positive##sfx(cfg->v_c[j]) && isfinite(cfg->offset[j])))            \
                return MOMOBS_ERR_FRICTION;                                                   \
        }                                                                                     \
        obs->error_joint = -1;                                                                \
        obs->cfg = *cfg;                                                                      \
        if (cfg->kind == MOMOBS_SOSM) { /* eq. 7 is eq. 10 with S2 = T2 = 0 */                \
            for (j = 0; j < cfg->n; ++j) obs->cfg.S2[j] = obs->cfg.T2[j] = (real)0;           \
        }                                                                                     \
        obs->ready = 1;                                                                       \
        return MOMOBS_OK;                                                                     \
    }                                                                                         \
                                                                                              \
    /* The joint of the first input a step reads that is NaN or infinite, -1 if none. */      \
    static int momobs__bad_input##sfx(const momobs##sfx *obs, const real *tau,                \
                                      const real *beta, const real *p, const real *qd)        \
    {                                                                                         \
        int j;                                                                                \
        for (j = 0; j < obs->cfg.n; ++j) {                                                    \
            if (!isfinite(tau[j]) || !isfinite(beta[j]) || !isfinite(p[j])) return j;         \
            if (momobs__reads_qd##sfx(&obs->cfg) && !isfinite(qd[j])) return j;              \
        }                                                                                     \
        return -1;                                                                            \
    }                                                                                         \
                                                                                              \
    /* What every step checks before it reads a sample: MOMOBS_OK or an error code. */        \
    static int momobs__usable##sfx(const momobs##sfx *obs, real dt, const real *tau,          \
                                   const real *beta, const real *p, const real *qd,           \
                                   const real *tau_ext)                                       \
    {                                                                                         \
        if (!obs || !tau || !beta || !p || !tau_ext) return MOMOBS_ERR_NULL;                  \
        if (!obs->ready) return MOMOBS_ERR_STATE;                                             \
        if (momobs__reads_qd##sfx(&obs->cfg) && !qd) return MOMOBS_ERR_NULL;                 \
        if (!momobs__positive##sfx(dt)) return MOMOBS_ERR_DT;                                 \
        return MOMOBS_OK;                                                                     \
    }                                                                                         \
                                                                                              \
    /* One sample's update, written to nx, ny, nz, n11, n12, n22 (the next state), out (the   \
     * estimate), na (the filtered acceleration) and nh (the thresholds); the observer is     \
     * only read, so that a refused sample leaves it as it was. */                            \
    static void momobs__update##sfx(const momobs##sfx *obs, real dt, const real *tau,         \
                                    const real *beta, const real *p, const real *qd,          \
                                    real *nx, real *ny, real *nz, real *n11, real *n12,       \
                                    real *n22, real *out, real *na, real *nh)                 \
    {                                                                                         \
        const momobs_config##sfx *c = &obs->cfg;                                              \
        int j;                                                                                \
        real lam = (real)0;                                                                   \
        if (c->use_state_thresholds) /* in double, as momobs_jax.detection computes it */     \
            lam = (real)(1.0 - exp(-2.0 * 3.14159265358979323846 * (double)c->qdd_cutoff *    \
                                   (double)dt));                                              \
        for (j = 0; j < c->n; ++j) {                                                          \
            if (c->use_state_thresholds) {                                                    \
                real a = obs->started ? obs->qdd[j] + lam * ((qd[j] - obs->qd_prev[j]) / dt - \
                                                             obs->qdd[j])                     \
                                      : (real)0;                                              \
                na[j] = a;                                                                    \
                nh[j] = ((c->threshold[j] + c->threshold_qd[j] * FABS(qd[j])) +               \
                         c->threshold_qdd[j] * FABS(a)) +                                     \
                        c->threshold_tau[j] * FABS(tau[j]);                                   \
            } else {                                                                          \
                na[j] = (real)0;                                                              \
                nh[j] = c->threshold[j];                                                      \
            }                                                                                 \
        }                                                                                     \
        for (j = 0; j < c->n; ++j) {                                                          \
            real x = obs->x[j], y = obs->y[j], z = obs->z[j], t = tau[j];                     \
            real P11 = obs->P11[j], P12 = obs->P12[j], P22 = obs->P22[j];                     \
            int kf = c->kind == MOMOBS_KF;                                                    \
            int momentum = c->kind == MOMOBS_SOSM || c->kind == MOMOBS_SOSML ||               \
                           c->kind == MOMOBS_ESO || c->kind == MOMOBS_DOB ||                  \
                           c->kind == MOMOBS_KFSS || kf;                                      \
            if (!obs->started) { /* init(gains, first sample) of the library */               \
                x = momentum ? p[j] : (real)0;                                                \
                y = momentum ? (real)0 : p[j];                                                \
                z = (real)0;                                                                  \
                /* KF's prior: p_0 with variance R, d = 0 with variance Q x 1 s */            \
                P11 = kf ? c->K2[j] : (real)0;                                                \
                P12 = (real)0;                                                                \
                P22 = kf ? c->K[j] : (real)0;                                                 \
            }                                                                                 \
            if (c->use_friction)                                                              \
                t = t - ((c->viscous[j] * qd[j] + c->coulomb[j] * TANH(qd[j] / c->v_c[j])) +  \
                         c->offset[j]);                                                       \
            nz[j] = z;                                                                        \
            n11[j] = P11;                                                                     \
            n12[j] = P12;                                                                     \
            n22[j] = P22;                                                                     \
            if (c->kind == MOMOBS_FO || c->kind == MOMOBS_FFO) {                              \
                real r = c->K[j] * ((p[j] - y) - x); /* eq. 5 */                              \
                out[j] = r;                                                                   \
                nx[j] = x + dt * ((t + beta[j]) + r);                                         \
                ny[j] = y;                                                                    \
                if (c->kind == MOMOBS_FFO) { /* the low-pass of r */                          \
                    out[j] = z + (c->K2[j] * dt) * (r - z);                                   \
                    nz[j] = out[j];                                                           \
                }                                                                             \
            } else if (c->kind == MOMOBS_KFSS) { /* update with p_k, then predict */          \
                real innovation = p[j] - x;                                                   \
                real p_now = x + c->K[j] * innovation;                                        \
                out[j] = y + c->K2[j] * innovation;                                           \
                nx[j] = p_now + dt * ((t + beta[j]) + out[j]);                                \
                ny[j] = out[j];                                                               \
            } else if (kf) { /* update with p_k (gains P C^T / S), then predict */            \
                real S = P11 + c->K2[j];                                                      \
                real k1 = P11 / S, k2 = P12 / S;                                              \
                real innovation = p[j] - x;                                                   \
                real p_now = x + k1 * innovation;                                             \
                real a11 = P11 * (c->K2[j] / S), a12 = P12 * (c->K2[j] / S);                  \
                real a22 = P22 - k2 * P12; /* the updated covariance */                       \
                out[j] = y + k2 * innovation;                                                 \
                nx[j] = p_now + dt * ((t + beta[j]) + out[j]);                                \
                ny[j] = out[j];                                                               \
                n11[j] = a11 + dt * ((real)2 * a12 + dt * a22);                               \
                n12[j] = a12 + dt * a22;                                                      \
                n22[j] = a22 + c->K[j] * dt;                                                  \
            } else if (c->kind == MOMOBS_DOB) {                                               \
                out[j] = z + (c->K[j] * (p[j] - x) - (c->K[j] * dt) * (y + z));               \
                nx[j] = p[j];                                                                 \
                ny[j] = t + beta[j];                                                          \
                nz[j] = out[j];                                                               \
            } else if (c->kind == MOMOBS_ESO) {                                               \
                real e = p[j] - x;                                                            \
                real w = c->K[j];                                                             \
                out[j] = y + dt * ((w * w) * e);                                              \
                nx[j] = x + dt * (((t + beta[j]) + y) + ((real)2 * w) * e);                   \
                ny[j] = out[j];                                                               \
            } else if (c->kind == MOMOBS_MO2) {                                               \
                real e = (p[j] - y) - x;                                                      \
                out[j] = z + dt * (c->K[j] * (c->K2[j] * e - z));                             \
                nx[j] = x + dt * ((t + beta[j]) + z);                                         \
                ny[j] = y;                                                                    \
                nz[j] = out[j];                                                               \
            } else {                                                                          \
                real e = x - p[j];                                                            \
                real s = momobs__sign##sfx(e);                                                \
                real root = s * SQRT(FABS(e));                                                \
                real p_hat_dot = (((t + beta[j]) - c->T1[j] * root) - c->T2[j] * e) +         \
                                 y; /* eq. 10a */                                             \
                real sigma_dot = (-c->S1[j]) * s - c->S2[j] * e; /* eq. 10b */                \
                out[j] = y;                                                                   \
                nx[j] = x + dt * p_hat_dot;                                                   \
                ny[j] = y + dt * sigma_dot;                                                   \
            }                                                                                 \
        }                                                                                     \
    }                                                                                         \
                                                                                              \
    /* Take an update in: the state, tau_ext and flags; the number of flagged joints. */      \
    static int momobs__commit##sfx(momobs##sfx *obs, const real *nx, const real *ny,          \
                                   const real *nz, const real *n11, const real *n12,          \
                                   const real *n22, const real *out, const real *na,          \
                                   const real *nh, const real *qd, real *tau_ext, int *flags) \
    {                                                                                         \
        const momobs_config##sfx *c = &obs->cfg;                                              \
        int j, flagged = 0;                                                                   \
        for (j = 0; j < c->n; ++j) {                                                          \
            if (c->use_state_thresholds) {                                                    \
                obs->qd_prev[j] = qd[j];                                                      \
                obs->qdd[j] = na[j];                                                          \
            }                                                                                 \
            obs->x[j] = nx[j];                                                                \
            obs->y[j] = ny[j];                                                                \
            obs->z[j] = nz[j];                                                                \
            obs->P11[j] = n11[j];                                                             \
            obs->P12[j] = n12[j];                                                             \
            obs->P22[j] = n22[j];                                                             \
            tau_ext[j] = out[j];                                                              \
            if (c->use_thresholds) {                                                          \
                int hit = FABS(out[j]) > nh[j];                                               \
                flagged += hit;                                                               \
                if (flags) flags[j] = hit;                                                    \
            } else if (flags) {                                                               \
                flags[j] = 0;                                                                 \
            }                                                                                 \
        }                                                                                     \
        obs->started = 1;                                                                     \
        obs->error_joint = -1;                                                                \
        return flagged;                                                                       \
    }                                                                                         \
                                                                                              \
    int momobs_step_unchecked##sfx(momobs##sfx *obs, real dt, const real *tau,                \
                                   const real *beta, const real *p, const real *qd,           \
                                   real *tau_ext, int *flags)                                 \
    {                                                                                         \
        real nx[MOMOBS_MAX_JOINTS], ny[MOMOBS_MAX_JOINTS], nz[MOMOBS_MAX_JOINTS];             \
        real n11[MOMOBS_MAX_JOINTS], n12[MOMOBS_MAX_JOINTS], n22[MOMOBS_MAX_JOINTS];          \
        real out[MOMOBS_MAX_JOINTS], na[MOMOBS_MAX_JOINTS], nh[MOMOBS_MAX_JOINTS];            \
        int status = momobs__usable##sfx(obs, dt, tau, beta, p, qd, tau_ext);                 \
        if (status != MOMOBS_OK) return status;                                               \
        momobs__update##sfx(obs, dt, tau, beta, p, qd, nx, ny, nz, n11, n12, n22, out, na, nh);\
        return momobs__commit##sfx(obs, nx, ny, nz, n11, n12, n22, out, na, nh, qd, tau_ext,  \
                                   flags);                                                    \
    }                                                                                         \
                                                                                              \
    int momobs_step_dt##sfx(momobs##sfx *obs, real dt, const real *tau, const real *beta,     \
                            const real *p, const real *qd, real *tau_ext, int *flags)         \
    {                                                                                         \
        real nx[MOMOBS_MAX_JOINTS], ny[MOMOBS_MAX_JOINTS], nz[MOMOBS_MAX_JOINTS];             \
        real n11[MOMOBS_MAX_JOINTS], n12[MOMOBS_MAX_JOINTS], n22[MOMOBS_MAX_JOINTS];          \
        real out[MOMOBS_MAX_JOINTS], na[MOMOBS_MAX_JOINTS], nh[MOMOBS_MAX_JOINTS];            \
        int j, status = momobs__usable##sfx(obs, dt, tau, beta, p, qd, tau_ext);              \
        if (status != MOMOBS_OK) return status;                                               \
        j = momobs__bad_input##sfx(obs, tau, beta, p, qd);                                    \
        if (j >= 0) {                                                                         \
            obs->error_joint = j;                                                             \
            return MOMOBS_ERR_INPUT;                                                          \
        }                                                                                     \
        momobs__update##sfx(obs, dt, tau, beta, p, qd, nx, ny, nz, n11, n12, n22, out, na, nh);\
        /* the estimate is finite where the next state is: FO's r enters nx, SOSML's is y */  \
        for (j = 0; j < obs->cfg.n; ++j) {                                                    \
            if (!isfinite(nx[j]) || !isfinite(ny[j]) || !isfinite(nz[j]) ||                   \
                !isfinite(n11[j]) || !isfinite(n12[j]) || !isfinite(n22[j]) ||                \
                !isfinite(na[j]) || !isfinite(nh[j])) {                                       \
                obs->error_joint = j;                                                         \
                return MOMOBS_ERR_OVERFLOW;                                                   \
            }                                                                                 \
        }                                                                                     \
        return momobs__commit##sfx(obs, nx, ny, nz, n11, n12, n22, out, na, nh, qd, tau_ext,  \
                                   flags);                                                    \
    }                                                                                         \
                                                                                              \
    int momobs_step##sfx(momobs##sfx *obs, const real *tau, const real *beta, const real *p,  \
                         const real *qd, real *tau_ext, int *flags)                           \
    {                                                                                         \
        if (!obs) return MOMOBS_ERR_NULL;                                                     \
        return momobs_step_dt##sfx(obs, obs->cfg.dt, tau, beta, p, qd, tau_ext, flags);       \
    }                                                                                         \
                                                                                              \
    int momobs_inputs_finite##sfx(const momobs##sfx *obs, const real *tau, const real *beta,  \
                                  const real *p, const real *qd)                              \
    {                                                                                         \
        if (!obs || !tau || !beta || !p || (momobs__reads_qd##sfx(&obs->cfg) && !qd)) return 0;\
        return momobs__bad_input##sfx(obs, tau, beta, p, qd) < 0;                             \
    }

MOMOBS__DEFINE(double, _d, sqrt, fabs, tanh)
MOMOBS__DEFINE(float, _f, sqrtf, fabsf, tanhf)

#endif /* MOMOBS_IMPLEMENTATION_DONE */
#endif /* MOMOBS_IMPLEMENTATION */
