/* The closed-loop simulation of momobs_jax.sim.simulate on MuJoCo's C library.
 *
 * The same loop as the MJX scan in simulate.py (docs/dynamics.md), one world per noise
 * seed, the worlds spread over POSIX threads (each world on one thread, in order, so the
 * results do not depend on the thread count). Per sample k:
 *   measure   q_mes = q quantised, qd_mes = qd + eps_v[k] (the noise drawn by JAX);
 *   control   g(q_mes) on the controller's model, the PD on the measurements, the servos'
 *             set-points (robots/actuators.py);
 *   apply     qfrc_applied = tau_c + tau_joint + tau_friction, xfrc_applied on one body;
 *   mj_forward, record (the constraint force split by row type, J^T w, the actuators'
 *             torque), then the model's integrator (mj_Euler or mj_implicit; never mj_step,
 *             whose checks would reset a diverging state instead of reporting it);
 *   optionally the observer's inputs at the measured state on the observer's model:
 *             p = M qd, beta = C^T qd - g, tau + qfrc_passive, with
 *             C^T qd = Mdot qd - C qd and Mdot qd summed over bodies from the com Jacobians
 *             and their time derivatives (mj_jac, mj_jacDot): momobs_observer_terms of the
 *             momobs_terms.h, which the deployable runtime shares.
 * Built by momobs_jax/sim/native.py against the mujoco wheel's own headers and library.
 */
#include <math.h>
#include <pthread.h>
#include <setjmp.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "momobs_terms.h" /* the observer's terms, shared with the deployable runtime */

#define MOMOBS_SIM_ABI 3

typedef struct {
  /* sizes */
  int nworld, T, nv, nu, nthread;
  int body;          /* body the wrench acts on */
  int integrator;    /* 0: mj_Euler, 1: mj_implicit */
  int correct;       /* record tau_implicit = M qacc - (qfrc_smooth + qfrc_constraint) */
  int shared_ref;    /* 1: the reference is shared by every world; 0: one per world */
  int shared_dist;   /* the same for the disturbance */
  /* inputs: (T, nv) or (nworld, T, nv); wrench (T, 6) or (nworld, T, 6) */
  const double *q_ref, *qd_ref, *tau_joint, *wrench;
  const double *eps_v, *eps_t; /* (nworld, T, nv): sigma_v N(0,1), torque_std N(0,1) */
  const double *kp, *kd, *viscous, *coulomb, *v_c; /* (nv,) */
  double encoder_resolution;
  /* servos (nu > 0) */
  const int *driven, *pos_fb, *vel_fb;   /* (nv,) */
  const int *dof, *integ, *act_adr;      /* (nu,) */
  const double *gear, *gain, *bias;      /* (nu,), (nu,), (nu, 3) */
  /* outputs (nworld, T, nv) unless stated; any may be NULL except q and qd */
  double *q, *qd, *q_mes, *qd_mes, *tau, *tau_mes, *qacc, *qfrc_constraint;
  double *contact, *limit, *friction_loss, *equality, *tau_wrench, *tau_friction;
  double *tau_implicit, *ctrl; /* ctrl: (nworld, T, nu) */
  /* observer inputs (NULL: not computed) */
  double *in_tau, *in_beta, *in_p;
} momobs_sim_args;

int momobs_sim_abi(void) { return MOMOBS_SIM_ABI; }
size_t momobs_sim_sizeof_args(void) { return sizeof(momobs_sim_args); }

/* Offsets of a few fields, in the order of native.py's _CHECKED: its mirror is checked. */
size_t momobs_sim_offset(int i) {
  switch (i) {
    case 0: return offsetof(momobs_sim_args, shared_dist);
    case 1: return offsetof(momobs_sim_args, q_ref);
    case 2: return offsetof(momobs_sim_args, encoder_resolution);
    case 3: return offsetof(momobs_sim_args, driven);
    case 4: return offsetof(momobs_sim_args, gear);
    case 5: return offsetof(momobs_sim_args, q);
    case 6: return offsetof(momobs_sim_args, in_p);
    default: return (size_t)-1;
  }
}

/* What every thread's job starts with: its worlds, and whether it failed. */
typedef struct {
  int first, stride; /* worlds first, first + stride, ... */
  int failed;        /* 1: out of memory, 2: a MuJoCo error (message in `error`) */
  int world;         /* the world a MuJoCo error stopped */
  char error[400];
} job_head;

/* MuJoCo errors (mju_error: e.g. its arena full) in these threads. MuJoCo calls the global
 * mju_user_error, or else prints and exits the process; the Python bindings set their own
 * handler per thread for their calls only, so the threads here reach the global one. While
 * jobs run it is on_error: it copies the message and jumps back to the job's start (the
 * world's mjData is then deleted, never reused); on any other thread it does what MuJoCo
 * would have done (the previous handler, or print and exit). */
static _Thread_local jmp_buf *tl_escape;
static _Thread_local job_head *tl_job;
static void (*previous_handler)(const char *);
static int handler_users;
static pthread_mutex_t handler_lock = PTHREAD_MUTEX_INITIALIZER;
static _Thread_local char last_error[480]; /* per calling thread: concurrent calls */

static void on_error(const char *msg) {
  if (tl_escape && tl_job) {
    snprintf(tl_job->error, sizeof(tl_job->error), "%s", msg);
    tl_job->failed = 2;
    longjmp(*tl_escape, 1);
  }
  if (previous_handler) {
    previous_handler(msg);
    return;
  }
  fprintf(stderr, "ERROR: %s\n", msg);
  exit(EXIT_FAILURE);
}

static void handler_enter(void) {
  pthread_mutex_lock(&handler_lock);
  if (handler_users++ == 0) {
    previous_handler = mju_user_error == on_error ? NULL : mju_user_error;
    mju_user_error = on_error;
  }
  pthread_mutex_unlock(&handler_lock);
}

static void handler_leave(void) {
  pthread_mutex_lock(&handler_lock);
  if (--handler_users == 0) mju_user_error = previous_handler;
  pthread_mutex_unlock(&handler_lock);
}

/* The message of this thread's last run that returned 2: "world W: MuJoCo's message"
 * (W = -1: before the first world, making the thread's mjData). */
const char *momobs_last_error(void) { return last_error; }

/* Runs `worker` on `n` jobs of `size` bytes each (each starting with a job_head), one thread
 * per job, the first on the calling thread; a thread that cannot start leaves its job to the
 * calling thread. Returns 0, 1 if memory ran out, or 2 on a MuJoCo error (then
 * momobs_last_error says which world and what). */
static int run_jobs(void *(*worker)(void *), void *jobs, size_t size, int n) {
  char *base = (char *)jobs;
  pthread_t *th = (pthread_t *)calloc((size_t)n, sizeof(pthread_t));
  char *started = (char *)calloc((size_t)n, 1);
  int status = 0;
  if (!th || !started) {
    free(th);
    free(started);
    return 1;
  }
  handler_enter();
  for (int i = 0; i < n; i++) *(job_head *)(base + i * size) = (job_head){i, n, 0, -1, {0}};
  for (int i = 1; i < n; i++)
    started[i] = pthread_create(&th[i], NULL, worker, base + i * size) == 0;
  worker(base);
  for (int i = 1; i < n; i++) {
    if (started[i])
      pthread_join(th[i], NULL);
    else
      worker(base + i * size);
  }
  handler_leave();
  for (int i = 0; i < n; i++) {
    job_head *h = (job_head *)(base + i * size);
    if (h->failed == 2 && status != 2) {
      snprintf(last_error, sizeof(last_error), "world %d: %s", h->world, h->error);
      status = 2;
    } else if (h->failed && !status) {
      status = 1;
    }
  }
  free(th);
  free(started);
  return status;
}

typedef struct {
  job_head h;
  const mjModel *plant, *ctl, *obs;
  const momobs_sim_args *a;
} job;

/* g(q) on a model without constraints: rne at zero velocity. */
static void gravity(const mjModel *m, mjData *d, const double *q, double *g) {
  mju_copy(d->qpos, q, m->nq);
  mju_zero(d->qvel, m->nv);
  mj_kinematics(m, d);
  mj_comPos(m, d);
  mj_comVel(m, d);
  mj_rne(m, d, 0, g);
}

/* The observer's inputs at (q, qd) with measured torque tau_m (work: 14 nv doubles): the
   terms of momobs_terms.h, which the deployable runtime (export/c/momobs_mujoco.h) steps
   on too: one copy for both. */
static void observer_input(const mjModel *m, mjData *d, const double *q, const double *qd,
                           const double *tau_m, double *o_tau, double *o_beta, double *o_p,
                           double *work) {
  momobs_observer_terms(m, d, q, qd, tau_m, o_tau, o_beta, o_p, work);
}

/* Eq. (9) at (q, qd) given the observer's p_hat_dot: qacc = M^-1 (p_hat_dot - Mdot qd), with
   Mdot qd from observer_input (work + 12 nv) and M's factor from its mj_fwdPosition.
   work: 19 nv doubles. */
static void acceleration(const mjModel *m, mjData *d, const double *q, const double *qd,
                         const double *p_hat_dot, double *o_qacc, double *work) {
  int nv = m->nv;
  double *zero = work + 14 * nv, *scratch = zero + nv, *rhs = scratch + 3 * nv;
  const double *mdot = work + 12 * nv;
  mju_zero(zero, nv);
  observer_input(m, d, q, qd, zero, scratch, scratch + nv, scratch + 2 * nv, work);
  for (int i = 0; i < nv; i++) rhs[i] = p_hat_dot[i] - mdot[i];
  mj_solveM(m, d, o_qacc, rhs, 1);
}

#define ROW(ptr, w, k, n) ((ptr) ? (ptr) + ((size_t)(w) * a->T + (k)) * (n) : NULL)

/* A growable scratch vector (one value per constraint row). */
typedef struct {
  double *x;
  size_t cap;
} scratch;

static int grow(scratch *s, size_t n) {
  if (n <= s->cap) return 1;
  double *x = (double *)realloc(s->x, sizeof(double) * (n + 64));
  if (!x) return 0;
  s->x = x;
  s->cap = n + 64;
  return 1;
}

/* out = J^T f over the constraint rows of one origin (0 contact, 1 limit, 2 friction loss,
 * 3 equality). */
static void split(const mjModel *m, mjData *d, int origin, double *vec, double *out) {
  if (!out) return;
  int any = 0;
  for (int r = 0; r < d->nefc; r++) {
    int t = d->efc_type[r];
    int in = 0;
    if (origin == 0) in = t == mjCNSTR_CONTACT_FRICTIONLESS || t == mjCNSTR_CONTACT_PYRAMIDAL ||
                      t == mjCNSTR_CONTACT_ELLIPTIC;
    if (origin == 1) in = t == mjCNSTR_LIMIT_JOINT || t == mjCNSTR_LIMIT_TENDON;
    if (origin == 2) in = t == mjCNSTR_FRICTION_DOF || t == mjCNSTR_FRICTION_TENDON;
    if (origin == 3) in = t == mjCNSTR_EQUALITY;
    vec[r] = in ? d->efc_force[r] : 0.0;
    any |= in;
  }
  if (any)
    mj_mulJacTVec(m, d, out, vec);
  else
    mju_zero(out, m->nv);
}

static void run_world(job *jb, int w, mjData *d, mjData *dc, mjData *dob, double *work,
                      scratch *buf) {
  const momobs_sim_args *a = jb->a;
  const mjModel *m = jb->plant;
  int nv = a->nv, nu = a->nu, T = a->T;
  double h = m->opt.timestep;
  double *g = work, *e_p = g + nv, *e_d = e_p + nv, *tau_c = e_d + nv, *tdes = tau_c + nv;
  double *fric = tdes + nv, *qm = fric + nv, *qdm = qm + nv, *q0 = qdm + nv, *qd0 = q0 + nv;
  double *acc = qd0 + nv, *ma = acc + nv, *tm = ma + nv, *owork = tm + nv;
  size_t rw = a->shared_ref ? 0 : (size_t)w, dw = a->shared_dist ? 0 : (size_t)w;
  const double *qr0 = a->q_ref + rw * T * nv, *qdr0 = a->qd_ref + rw * T * nv;
  const double *tj0 = a->tau_joint + dw * T * nv, *wr0 = a->wrench + dw * T * 6;

  mj_resetData(m, d);
  mju_copy(d->qpos, qr0, nv);
  mju_copy(d->qvel, qdr0, nv);
  if (nu) { /* integrator actuators start at the set-point of g(q_ref[0]) */
    gravity(jb->ctl, dc, qr0, g);
    for (int i = 0; i < nu; i++) {
      if (!a->integ[i]) continue;
      int j = a->dof[i];
      double gr = a->gear[i];
      d->act[a->act_adr[i]] = (g[j] / gr - a->bias[3 * i] - a->bias[3 * i + 1] * gr * qr0[j] -
                               a->bias[3 * i + 2] * gr * qdr0[j]) / a->gain[i];
    }
  }
  for (int k = 0; k < T; k++) {
    const double *qr = qr0 + (size_t)k * nv, *qdr = qdr0 + (size_t)k * nv;
    const double *tj = tj0 + (size_t)k * nv, *wr = wr0 + (size_t)k * 6;
    const double *ev = a->eps_v + ((size_t)w * T + k) * nv;
    const double *et = a->eps_t + ((size_t)w * T + k) * nv;
    double res = a->encoder_resolution;
    mju_copy(q0, d->qpos, nv);
    mju_copy(qd0, d->qvel, nv);
    for (int i = 0; i < nv; i++) {
      qm[i] = res > 0 ? nearbyint(q0[i] / res) * res : q0[i];
      qdm[i] = qd0[i] + ev[i];
    }
    gravity(jb->ctl, dc, qm, g);
    for (int i = 0; i < nv; i++) {
      e_p[i] = a->kp[i] * (qr[i] - qm[i]);
      e_d[i] = a->kd[i] * (qdr[i] - qdm[i]);
      tau_c[i] = e_p[i] + e_d[i] + g[i];
      fric[i] = -(a->viscous[i] * qd0[i] + a->coulomb[i] * tanh(qd0[i] / a->v_c[i]));
    }
    if (nu) {
      for (int i = 0; i < nv; i++)
        tdes[i] = g[i] + (a->pos_fb[i] ? 0.0 : e_p[i]) + (a->vel_fb[i] ? 0.0 : e_d[i]);
      for (int i = 0; i < nu; i++) {
        int j = a->dof[i];
        double gr = a->gear[i];
        double c = (tdes[j] / gr - a->bias[3 * i] - a->bias[3 * i + 1] * gr * qr[j] -
                    a->bias[3 * i + 2] * gr * qdr[j]) / a->gain[i];
        if (a->integ[i]) c = (c - d->act[a->act_adr[i]]) / h;
        d->ctrl[i] = c;
      }
      for (int i = 0; i < nv; i++)
        if (a->driven[i]) tau_c[i] = 0.0;
    }
    for (int i = 0; i < nv; i++) d->qfrc_applied[i] = tau_c[i] + tj[i] + fric[i];
    mju_zero(d->xfrc_applied, 6 * m->nbody);
    mju_copy(d->xfrc_applied + 6 * a->body, wr, 6);
    mj_forward(m, d);

    if (!grow(buf, (size_t)d->nefc)) {
      jb->h.failed = 1;
      return;
    }
    double *out;
    if ((out = ROW(a->q, w, k, nv))) mju_copy(out, q0, nv);
    if ((out = ROW(a->qd, w, k, nv))) mju_copy(out, qd0, nv);
    if ((out = ROW(a->q_mes, w, k, nv))) mju_copy(out, qm, nv);
    if ((out = ROW(a->qd_mes, w, k, nv))) mju_copy(out, qdm, nv);
    if ((out = ROW(a->qfrc_constraint, w, k, nv))) mju_copy(out, d->qfrc_constraint, nv);
    if ((out = ROW(a->tau_friction, w, k, nv))) mju_copy(out, fric, nv);
    if ((out = ROW(a->ctrl, w, k, nu)) && nu) mju_copy(out, d->ctrl, nu);
    split(m, d, 0, buf->x, ROW(a->contact, w, k, nv));
    split(m, d, 1, buf->x, ROW(a->limit, w, k, nv));
    split(m, d, 2, buf->x, ROW(a->friction_loss, w, k, nv));
    split(m, d, 3, buf->x, ROW(a->equality, w, k, nv));
    if ((out = ROW(a->tau_wrench, w, k, nv))) {
      mju_zero(out, nv);
      mj_applyFT(m, d, wr, wr + 3, d->xipos + 3 * a->body, a->body, out);
    }
    /* the forward's values the integrator does not change, kept before it runs */
    for (int i = 0; i < nv; i++) ma[i] = d->qfrc_smooth[i] + d->qfrc_constraint[i];
    for (int i = 0; i < nv; i++) tm[i] = d->qfrc_actuator[i] + tau_c[i];
    mju_copy(acc, d->qacc, nv);
    if (a->integrator == 1)
      mj_implicit(m, d);
    else
      mj_Euler(m, d);
    double *timp = ROW(a->tau_implicit, w, k, nv);
    double *tau = ROW(a->tau, w, k, nv), *taum = ROW(a->tau_mes, w, k, nv);
    if (a->correct) {
      for (int i = 0; i < nv; i++) acc[i] = (d->qvel[i] - qd0[i]) / h;
      mj_mulM(m, d, fric, acc); /* fric reused: M qacc_used */
      for (int i = 0; i < nv; i++) {
        double ti = fric[i] - ma[i];
        tm[i] += ti;
        if (timp) timp[i] = ti;
      }
    } else if (timp) {
      mju_zero(timp, nv);
    }
    if ((out = ROW(a->qacc, w, k, nv))) mju_copy(out, acc, nv);
    for (int i = 0; i < nv; i++) {
      if (tau) tau[i] = tm[i];
      tm[i] += et[i];
      if (taum) taum[i] = tm[i];
    }
    if (a->in_tau) {
      observer_input(jb->obs, dob, qm, qdm, tm, ROW(a->in_tau, w, k, nv),
                     ROW(a->in_beta, w, k, nv), ROW(a->in_p, w, k, nv), owork);
    }
  }
}

static void *worker(void *arg) {
  job *jb = (job *)arg;
  const momobs_sim_args *a = jb->a;
  /* the mjData are made after setjmp (mj_makeData reports a failed allocation through
   * mju_error, which must jump back here too): volatile, so that they are valid after it */
  mjData *volatile d = NULL, *volatile dc = NULL, *volatile dob = NULL;
  double *const work = (double *)malloc(sizeof(double) * (size_t)(30 * a->nv + 16));
  scratch *const buf = (scratch *)calloc(1, sizeof(scratch));
  jmp_buf escape;
  if (!work || !buf) {
    jb->h.failed = 1;
  } else if (setjmp(escape) == 0) {
    tl_escape = &escape;
    tl_job = &jb->h;
    d = mj_makeData(jb->plant);
    dc = mj_makeData(jb->ctl);
    dob = mj_makeData(jb->obs);
    if (!d || !dc || !dob) jb->h.failed = 1;
    for (int w = jb->h.first; w < a->nworld && !jb->h.failed; w += jb->h.stride) {
      jb->h.world = w;
      run_world(jb, w, d, dc, dob, work, buf);
    }
  }
  tl_escape = NULL;
  tl_job = NULL;
  free(work);
  if (buf) free(buf->x);
  free(buf);
  if (d) mj_deleteData(d);
  if (dc) mj_deleteData(dc);
  if (dob) mj_deleteData(dob);
  return NULL;
}

/* Returns 0, 1 if memory ran out, or 2 on a MuJoCo error (momobs_last_error). */
int momobs_sim_run(const mjModel *plant, const mjModel *ctl, const mjModel *obs,
                   const momobs_sim_args *a) {
  int nthread = a->nthread < 1 ? 1 : a->nthread;
  if (nthread > a->nworld) nthread = a->nworld;
  job *jobs = (job *)calloc((size_t)nthread, sizeof(job));
  if (!jobs) return 1;
  for (int i = 0; i < nthread; i++) jobs[i] = (job){{0, 0, 0}, plant, ctl, obs ? obs : ctl, a};
  int status = run_jobs(worker, jobs, sizeof(job), nthread);
  free(jobs);
  return status;
}

/* --- the observer's inputs along given trajectories (a log, or a run for another model) --- */
typedef struct {
  job_head h;
  const mjModel *m;
  int nworld, T;
  const double *q, *qd, *tau;
  double *o_tau, *o_beta, *o_p;
  const double *p_hat_dot; /* set: eq. (9)'s accelerations into o_qacc instead of the inputs */
  double *o_qacc;
} inputs_job;

static void *inputs_worker(void *arg) {
  inputs_job *jb = (inputs_job *)arg;
  const mjModel *m = jb->m;
  int nv = m->nv;
  mjData *volatile d = NULL; /* made after setjmp: see worker */
  double *const work = (double *)malloc(sizeof(double) * (size_t)(20 * nv + 16));
  jmp_buf escape;
  if (!work) {
    jb->h.failed = 1;
  } else if (setjmp(escape) == 0) {
    tl_escape = &escape;
    tl_job = &jb->h;
    d = mj_makeData(m);
    if (!d) jb->h.failed = 1;
    for (int w = jb->h.first; w < jb->nworld && !jb->h.failed; w += jb->h.stride) {
      jb->h.world = w;
      for (int k = 0; k < jb->T; k++) {
        size_t at = ((size_t)w * jb->T + k) * nv;
        if (jb->p_hat_dot)
          acceleration(m, d, jb->q + at, jb->qd + at, jb->p_hat_dot + at, jb->o_qacc + at, work);
        else
          observer_input(m, d, jb->q + at, jb->qd + at, jb->tau + at, jb->o_tau + at,
                         jb->o_beta + at, jb->o_p + at, work);
      }
    }
  }
  tl_escape = NULL;
  tl_job = NULL;
  free(work);
  if (d) mj_deleteData(d);
  return NULL;
}

/* inputs (tau + qfrc_passive, C^T qd - g, M qd) of (nworld, T, nv) arrays on model m (whose
 * constraints and contacts the caller disabled). Returns as momobs_sim_run. */
int momobs_inputs_run(const mjModel *m, int nworld, int T, const double *q, const double *qd,
                      const double *tau, double *o_tau, double *o_beta, double *o_p,
                      int nthread) {
  if (nthread < 1) nthread = 1;
  if (nthread > nworld) nthread = nworld;
  inputs_job *jobs = (inputs_job *)calloc((size_t)nthread, sizeof(inputs_job));
  if (!jobs) return 1;
  for (int i = 0; i < nthread; i++)
    jobs[i] = (inputs_job){{0, 0, 0}, m, nworld, T, q, qd, tau, o_tau, o_beta, o_p, NULL, NULL};
  int status = run_jobs(inputs_worker, jobs, sizeof(inputs_job), nthread);
  free(jobs);
  return status;
}

/* eq. (9)'s accelerations M^-1 (p_hat_dot - Mdot qd) of (nworld, T, nv) arrays on model m */
int momobs_accel_run(const mjModel *m, int nworld, int T, const double *q, const double *qd,
                     const double *p_hat_dot, double *o_qacc, int nthread) {
  if (nthread < 1) nthread = 1;
  if (nthread > nworld) nthread = nworld;
  inputs_job *jobs = (inputs_job *)calloc((size_t)nthread, sizeof(inputs_job));
  if (!jobs) return 1;
  for (int i = 0; i < nthread; i++)
    jobs[i] = (inputs_job){{0, 0, 0}, m, nworld, T, q, qd, NULL, NULL, NULL, NULL,
                           p_hat_dot, o_qacc};
  int status = run_jobs(inputs_worker, jobs, sizeof(inputs_job), nthread);
  free(jobs);
  return status;
}
