/* The closed loop's control steps in C (lac_casadi): impedance controller, MuJoCo step, metrics, log.
 *
 * Appended to the CasADi-generated lac_control(q, dq, q_d, dq_d, target, target_v, target_a, gains) (the
 * control law of lac_casadi.symbolic.control_law, either projector, before clipping). The macros LAC_NQ, LAC_NA, LAC_NG (gain vector
 * length), LAC_IW_SIZE and LAC_W_SIZE are defined before this file.
 *
 * Per-instance state, as acados' capsule: lac_loop_create allocates a context holding the
 * run's bound arrays, the CasADi work memory and the run's state (the plan, the last applied
 * q_d); lac_loop_set_plan and lac_loop_run use only that context, lac_loop_free releases it.
 * There is no mutable static memory, so contexts of one library may run on several threads
 * at once (ctypes releases the GIL during the calls).
 *
 * lac_loop_run runs control steps i0 .. i1-1 of a run exactly as the Python loop of
 * lac_casadi.sim.loops does between two planner events: read q, dq; stop on a
 * non-finite or diverging state; q_d from the piecewise-linear plan, rate-limited to
 * q_d_step per step from the last applied q_d; dq_d, the finite difference of the applied q_d
 * over dt (zero at a run's first step, where the last applied q_d is q_init); the torques; stop on non-finite torques; clip
 * them to the actuator limits; apply them; update the metrics; write a log row every
 * log_every steps and a distance sample every distance_every steps; mj_step. The targets of
 * every step (poses, twists and their accelerations) are precomputed by the caller.
 *
 * Returns 0 when all steps ran, 1 when the state became non-finite or MuJoCo flagged bad
 * accelerations at step acc[LAC_ACC_STOP], 2 when the torques were non-finite there, 3 when
 * lac_control failed, 4 when no plan was set. No allocation outside lac_loop_create.
 */
#include <mujoco/mujoco.h>
#include <stdlib.h>

/* accumulator slots */
#define LAC_ACC_CLIP 0       /* steps with a clipped torque */
#define LAC_ACC_VIOL 1       /* steps with a joint outside its limits */
#define LAC_ACC_STEPS 2      /* control steps run */
#define LAC_ACC_MARGIN 3     /* smallest joint-limit margin [rad] */
#define LAC_ACC_ROT 4        /* largest orientation error [rad] */
#define LAC_ACC_NLOG 5       /* log rows written */
#define LAC_ACC_NSAMPLE 6    /* distance samples written */
#define LAC_ACC_STOP 7       /* the step a run stopped at */
#define LAC_ACC_QDLIM 8      /* steps in which the rate limit changed q_d */
#define LAC_ACC_DQDJUMP 9    /* largest change of dq_d between two steps, any joint [rad/s] */
#define LAC_ACC_PEMAX 10     /* LAC_NA: largest position error per arm [m] */
#define LAC_ACC_PESQ (10 + LAC_NA) /* LAC_NA: sum of squared position errors per arm [m^2] */
#define LAC_ACC_SIZE (10 + 2 * LAC_NA)

/* One run's context: the caller keeps the bound arrays alive while it exists. */
typedef struct lac_loop_ctx {
  const mjModel* m; mjData* d; double dt;
  const int *qadr, *vadr, *act, *geoms; int n_pairs;
  const double *gains, *tau_max, *lo, *hi, *targets, *target_v, *target_a;
  int log_every, distance_every; double* acc;
  double *log_t, *log_q, *log_qd, *log_tau, *log_taun, *log_pe, *log_re, *sample_t, *sample_d, *sample_J;
  const double *plan_t, *plan_v; int plan_n;
  double q_d_step[LAC_NQ];  /* the largest change of q_d in one control step [rad] (inf: none) */
  double q_d_prev[LAC_NQ];  /* q_d applied at the last control step run [rad] */
  double dq_d_prev[LAC_NQ]; /* dq_d applied at the last control step run [rad/s] (0 before the first) */
  const casadi_real* arg[16];
  casadi_real* res[16];
  casadi_int iw[LAC_IW_SIZE];
  casadi_real w[LAC_W_SIZE];
} lac_loop_ctx;

int lac_loop_acc_size(void) { return LAC_ACC_SIZE; }

/* A new context bound to the run's arrays, with no plan yet; NULL when it cannot be allocated.
 * q_d_step [LAC_NQ] and q_init [LAC_NQ] are copied; q_init is the "last applied q_d" of the first step. */
lac_loop_ctx* lac_loop_create(const mjModel* m, mjData* d, double dt,
                              const int* qadr, const int* vadr, const int* act, const int* geoms, int n_pairs,
                              const double* gains, const double* tau_max, const double* lo, const double* hi,
                              const double* targets, const double* target_v, const double* target_a,
                              int log_every, int distance_every,
                              double* acc, double* log_t, double* log_q, double* log_qd, double* log_tau,
                              double* log_taun, double* log_pe, double* log_re, double* sample_t, double* sample_d,
                              double* sample_J, const double* q_d_step, const double* q_init) {
  lac_loop_ctx* c = (lac_loop_ctx*) calloc(1, sizeof(lac_loop_ctx));
  if (!c) return NULL;
  c->m = m; c->d = d; c->dt = dt;
  c->qadr = qadr; c->vadr = vadr; c->act = act; c->geoms = geoms; c->n_pairs = n_pairs;
  c->gains = gains; c->tau_max = tau_max; c->lo = lo; c->hi = hi;
  c->targets = targets; c->target_v = target_v; c->target_a = target_a;
  c->log_every = log_every; c->distance_every = distance_every; c->acc = acc;
  c->log_t = log_t; c->log_q = log_q; c->log_qd = log_qd; c->log_tau = log_tau;
  c->log_taun = log_taun; c->log_pe = log_pe; c->log_re = log_re;
  c->sample_t = sample_t; c->sample_d = sample_d; c->sample_J = sample_J;
  for (int j = 0; j < LAC_NQ; ++j) {
    c->q_d_step[j] = q_d_step[j];
    c->q_d_prev[j] = q_init[j];
    c->dq_d_prev[j] = 0.0;
  }
  c->plan_n = 0;
  return c;
}

void lac_loop_free(lac_loop_ctx* c) { free(c); }

/* The plan q_d(t) the next steps follow: knot times [n] and values [n * LAC_NQ] (kept alive by
 * the caller). The last applied q_d carries over: the rate limit bridges a jump at the switch.
 * Returns 0, or 4 (and keeps the plan it had) without a context or a knot. */
int lac_loop_set_plan(lac_loop_ctx* c, const double* plan_t, const double* plan_v, int plan_n) {
  if (!c || plan_n < 1) return 4;
  c->plan_t = plan_t; c->plan_v = plan_v; c->plan_n = plan_n;
  return 0;
}

/* q_d(t) of the plan, linear between its knots and held outside them: the operations of
 * runtime.Plan.__call__. Products and sums stay separate roundings (no fused multiply-add),
 * as numpy rounds them, so that both loops follow the same q_d bit for bit. */
#if defined(__GNUC__) && !defined(__clang__)
__attribute__((optimize("fp-contract=off")))
#endif
static void lac_plan_at(const double* plan_t, const double* plan_v, int plan_n, double t, double* qd) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
  if (t <= plan_t[0]) {
    for (int j = 0; j < LAC_NQ; ++j) qd[j] = plan_v[j];
  } else if (t >= plan_t[plan_n - 1]) {
    for (int j = 0; j < LAC_NQ; ++j) qd[j] = plan_v[(plan_n - 1) * LAC_NQ + j];
  } else {
    int k = 0;
    while (k + 1 < plan_n - 1 && plan_t[k + 1] <= t) ++k;
    double s = (t - plan_t[k]) / (plan_t[k + 1] - plan_t[k]);
    for (int j = 0; j < LAC_NQ; ++j) {
      double a = (1 - s) * plan_v[k * LAC_NQ + j], b = s * plan_v[(k + 1) * LAC_NQ + j];
      qd[j] = a + b;
    }
  }
}

/* The safety rate limit of sim.plan.rate_limit_q_d: q_d moves at most q_d_step[j] from the last
 * applied q_d; a joint the limit leaves alone keeps the plan's value exactly. dqd gets the
 * applied q_d's finite difference (qd - prev) / dt [rad/s], the operations of the Python loop.
 * Returns whether the limit changed q_d. */
/* A plan that runs exactly at the limit reaches it up to rounding; only a step beyond the limit by
 * more than this factor is clamped (and counted), so the count means real jumps, not last bits. */
#define LAC_QD_RATE_SLACK (1.0 + 1e-9)

static int lac_rate_limit(const double* step, double dt, double* prev, double* qd, double* dqd) {
  int limited = 0;
  for (int j = 0; j < LAC_NQ; ++j) {
    const double delta = qd[j] - prev[j], lim = step[j] * LAC_QD_RATE_SLACK;
    if (delta > lim || delta < -lim) {
      qd[j] = prev[j] + (delta > lim ? step[j] : -step[j]);
      limited = 1;
    }
    dqd[j] = (qd[j] - prev[j]) / dt;
    prev[j] = qd[j];
  }
  return limited;
}

/* The largest |dqd[j] - prev[j]| [rad/s]; prev becomes dqd. */
static double lac_velocity_jump(double* prev, const double* dqd) {
  double jump = 0.0;
  for (int j = 0; j < LAC_NQ; ++j) {
    const double dj = fabs(dqd[j] - prev[j]);
    if (dj > jump) jump = dj;
    prev[j] = dqd[j];
  }
  return jump;
}

int lac_loop_run(lac_loop_ctx* c, int i0, int i1) {
  if (!c || c->plan_n < 1) return 4;
  const mjModel* m = c->m; mjData* d = c->d;
  const double dt = c->dt;
  const int *qadr = c->qadr, *vadr = c->vadr, *act = c->act, *geoms = c->geoms;
  const int n_pairs = c->n_pairs, log_every = c->log_every, distance_every = c->distance_every;
  const double *gains = c->gains, *tau_max = c->tau_max, *lo = c->lo, *hi = c->hi;
  const double *targets = c->targets, *target_v = c->target_v, *target_a = c->target_a;
  double* acc = c->acc;
  double *log_t = c->log_t, *log_q = c->log_q, *log_qd = c->log_qd, *log_tau = c->log_tau;
  double *log_taun = c->log_taun, *log_pe = c->log_pe, *log_re = c->log_re;
  double *sample_t = c->sample_t, *sample_d = c->sample_d, *sample_J = c->sample_J;
  double q[LAC_NQ], dq[LAC_NQ], qd[LAC_NQ], dqd[LAC_NQ], tau[LAC_NQ], taun[LAC_NQ], pe[LAC_NA], re[LAC_NA];
  double J[6 * LAC_NQ], fromto[6];
  for (int i = i0; i < i1; ++i) {
    double t = i * dt;
    int finite = 1;
    for (int j = 0; j < LAC_NQ; ++j) {
      q[j] = d->qpos[qadr[j]];
      dq[j] = d->qvel[vadr[j]];
      finite &= isfinite(q[j]) && isfinite(dq[j]);
    }
    if (!finite || d->warning[mjWARN_BADQACC].number > 0) {
      acc[LAC_ACC_STOP] = i;
      return 1;
    }
    lac_plan_at(c->plan_t, c->plan_v, c->plan_n, t, qd);
    acc[LAC_ACC_QDLIM] += lac_rate_limit(c->q_d_step, dt, c->q_d_prev, qd, dqd);
    const double jump = lac_velocity_jump(c->dq_d_prev, dqd);
    if (jump > acc[LAC_ACC_DQDJUMP]) acc[LAC_ACC_DQDJUMP] = jump;
    c->arg[0] = q;
    c->arg[1] = dq;
    c->arg[2] = qd;
    c->arg[3] = dqd;
    c->arg[4] = targets + (long) i * 12 * LAC_NA;
    c->arg[5] = target_v + (long) i * 6 * LAC_NA;
    c->arg[6] = target_a + (long) i * 6 * LAC_NA;
    c->arg[7] = gains;
    c->res[0] = tau;
    c->res[1] = taun;
    c->res[2] = pe;
    c->res[3] = re;
    c->res[4] = J;
    if (lac_control(c->arg, c->res, c->iw, c->w, 0)) {
      acc[LAC_ACC_STOP] = i;
      return 3;
    }
    int clipped = 0, outside = 0;
    double margin = acc[LAC_ACC_MARGIN];
    for (int j = 0; j < LAC_NQ; ++j) {
      if (!isfinite(tau[j])) {
        acc[LAC_ACC_STOP] = i;
        return 2;
      }
    }
    for (int j = 0; j < LAC_NQ; ++j) {
      double cl = tau[j] > tau_max[j] ? tau_max[j] : (tau[j] < -tau_max[j] ? -tau_max[j] : tau[j]);
      clipped |= cl != tau[j];
      tau[j] = cl;
      d->ctrl[act[j]] = cl;
      outside |= q[j] < lo[j] - 1e-9 || q[j] > hi[j] + 1e-9;
      double mj = q[j] - lo[j] < hi[j] - q[j] ? q[j] - lo[j] : hi[j] - q[j];
      if (mj < margin) margin = mj;
    }
    acc[LAC_ACC_CLIP] += clipped;
    acc[LAC_ACC_VIOL] += outside;
    acc[LAC_ACC_MARGIN] = margin;
    for (int a = 0; a < LAC_NA; ++a) {
      if (pe[a] > acc[LAC_ACC_PEMAX + a]) acc[LAC_ACC_PEMAX + a] = pe[a];
      acc[LAC_ACC_PESQ + a] += pe[a] * pe[a];
      if (re[a] > acc[LAC_ACC_ROT]) acc[LAC_ACC_ROT] = re[a];
    }
    acc[LAC_ACC_STEPS] += 1;
    if (i % log_every == 0) {
      long r = (long) acc[LAC_ACC_NLOG];
      log_t[r] = t;
      for (int j = 0; j < LAC_NQ; ++j) {
        log_q[r * LAC_NQ + j] = q[j];
        log_qd[r * LAC_NQ + j] = qd[j];
        log_tau[r * LAC_NQ + j] = tau[j];
        log_taun[r * LAC_NQ + j] = taun[j];
      }
      for (int a = 0; a < LAC_NA; ++a) {
        log_pe[r * LAC_NA + a] = pe[a];
        log_re[r * LAC_NA + a] = re[a];
      }
      acc[LAC_ACC_NLOG] += 1;
    }
    if (i % distance_every == 0) {
      long r = (long) acc[LAC_ACC_NSAMPLE];
      double dist = INFINITY;
      for (int p = 0; p < n_pairs; ++p) {
        double dp = mj_geomDistance(m, d, geoms[2 * p], geoms[2 * p + 1], 1.0, fromto);
        if (dp < dist) dist = dp;
      }
      sample_t[r] = t;
      sample_d[r] = dist;
      for (int j = 0; j < 6 * LAC_NQ; ++j) sample_J[r * 6 * LAC_NQ + j] = J[j];
      acc[LAC_ACC_NSAMPLE] += 1;
    }
    mj_step(m, d);
  }
  return 0;
}
