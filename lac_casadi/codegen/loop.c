/* The closed loop's control steps in C (lac_casadi): impedance controller, MuJoCo step, metrics, log.
 *
 * Appended to the CasADi-generated lac_control (the control law of lac_casadi.controller,
 * kinematic projector, before clipping). The macros LAC_NQ, LAC_NA, LAC_NG (gain vector
 * length), LAC_IW_SIZE and LAC_W_SIZE are defined before this file.
 *
 * lac_loop_run runs control steps i0 .. i1-1 of a run exactly as the Python loop of
 * lac_casadi.runtime.simulate does between two planner events: read q, dq; stop on a
 * non-finite or diverging state; q_d from the piecewise-linear plan; the torques; stop on
 * non-finite torques; clip them to the actuator limits; apply them; update the metrics;
 * write a log row every log_every steps and a distance sample every distance_every steps;
 * mj_step. The targets of every step are precomputed by the caller.
 *
 * Returns 0 when all steps ran, 1 when the state became non-finite or MuJoCo flagged bad
 * accelerations at step acc[LAC_ACC_STOP], 2 when the torques were non-finite there, 3 when
 * lac_control failed, 4 when no plan was set. Static work memory, no allocation, not thread-safe.
 */
#include <mujoco/mujoco.h>

/* accumulator slots */
#define LAC_ACC_CLIP 0       /* steps with a clipped torque */
#define LAC_ACC_VIOL 1       /* steps with a joint outside its limits */
#define LAC_ACC_STEPS 2      /* control steps run */
#define LAC_ACC_MARGIN 3     /* smallest joint-limit margin [rad] */
#define LAC_ACC_ROT 4        /* largest orientation error [rad] */
#define LAC_ACC_NLOG 5       /* log rows written */
#define LAC_ACC_NSAMPLE 6    /* distance samples written */
#define LAC_ACC_STOP 7       /* the step a run stopped at */
#define LAC_ACC_PEMAX 8      /* LAC_NA: largest position error per arm [m] */
#define LAC_ACC_PESQ (8 + LAC_NA) /* LAC_NA: sum of squared position errors per arm [m^2] */
#define LAC_ACC_SIZE (8 + 2 * LAC_NA)

static const casadi_real* lac_loop_arg[16];
static casadi_real* lac_loop_res[16];
static casadi_int lac_loop_iw[LAC_IW_SIZE];
static casadi_real lac_loop_w[LAC_W_SIZE];

int lac_loop_acc_size(void) { return LAC_ACC_SIZE; }

/* The run's fixed arguments, bound once by lac_loop_bind (the caller keeps the arrays alive). */
static struct {
  const mjModel* m; mjData* d; double dt;
  const int *qadr, *vadr, *act, *geoms; int n_pairs;
  const double *gains, *tau_max, *lo, *hi, *targets, *target_v;
  int log_every, distance_every; double* acc;
  double *log_t, *log_q, *log_qd, *log_tau, *log_taun, *log_pe, *log_re, *sample_t, *sample_d, *sample_J;
  const double *plan_t, *plan_v; int plan_n;
} lac_ctx;

void lac_loop_bind(const mjModel* m, mjData* d, double dt,
                   const int* qadr, const int* vadr, const int* act, const int* geoms, int n_pairs,
                   const double* gains, const double* tau_max, const double* lo, const double* hi,
                   const double* targets, const double* target_v, int log_every, int distance_every, double* acc,
                   double* log_t, double* log_q, double* log_qd, double* log_tau, double* log_taun,
                   double* log_pe, double* log_re, double* sample_t, double* sample_d, double* sample_J) {
  lac_ctx.m = m; lac_ctx.d = d; lac_ctx.dt = dt;
  lac_ctx.qadr = qadr; lac_ctx.vadr = vadr; lac_ctx.act = act; lac_ctx.geoms = geoms; lac_ctx.n_pairs = n_pairs;
  lac_ctx.gains = gains; lac_ctx.tau_max = tau_max; lac_ctx.lo = lo; lac_ctx.hi = hi;
  lac_ctx.targets = targets; lac_ctx.target_v = target_v;
  lac_ctx.log_every = log_every; lac_ctx.distance_every = distance_every; lac_ctx.acc = acc;
  lac_ctx.log_t = log_t; lac_ctx.log_q = log_q; lac_ctx.log_qd = log_qd; lac_ctx.log_tau = log_tau;
  lac_ctx.log_taun = log_taun; lac_ctx.log_pe = log_pe; lac_ctx.log_re = log_re;
  lac_ctx.sample_t = sample_t; lac_ctx.sample_d = sample_d; lac_ctx.sample_J = sample_J;
  lac_ctx.plan_n = 0;
}

/* The plan q_d(t) the next steps follow: knot times [n] and values [n * LAC_NQ]. */
void lac_loop_set_plan(const double* plan_t, const double* plan_v, int plan_n) {
  lac_ctx.plan_t = plan_t; lac_ctx.plan_v = plan_v; lac_ctx.plan_n = plan_n;
}

int lac_loop_run(int i0, int i1) {
  const mjModel* m = lac_ctx.m; mjData* d = lac_ctx.d;
  const double dt = lac_ctx.dt;
  const int *qadr = lac_ctx.qadr, *vadr = lac_ctx.vadr, *act = lac_ctx.act, *geoms = lac_ctx.geoms;
  const int n_pairs = lac_ctx.n_pairs, log_every = lac_ctx.log_every, distance_every = lac_ctx.distance_every;
  const double *gains = lac_ctx.gains, *tau_max = lac_ctx.tau_max, *lo = lac_ctx.lo, *hi = lac_ctx.hi;
  const double *targets = lac_ctx.targets, *target_v = lac_ctx.target_v;
  const double *plan_t = lac_ctx.plan_t, *plan_v = lac_ctx.plan_v;
  const int plan_n = lac_ctx.plan_n;
  double* acc = lac_ctx.acc;
  double *log_t = lac_ctx.log_t, *log_q = lac_ctx.log_q, *log_qd = lac_ctx.log_qd, *log_tau = lac_ctx.log_tau;
  double *log_taun = lac_ctx.log_taun, *log_pe = lac_ctx.log_pe, *log_re = lac_ctx.log_re;
  double *sample_t = lac_ctx.sample_t, *sample_d = lac_ctx.sample_d, *sample_J = lac_ctx.sample_J;
  if (plan_n < 1) return 4;
  double q[LAC_NQ], dq[LAC_NQ], qd[LAC_NQ], tau[LAC_NQ], taun[LAC_NQ], pe[LAC_NA], re[LAC_NA];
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
    /* q_d(t): the plan, linear between its knots, held outside them */
    if (t <= plan_t[0]) {
      for (int j = 0; j < LAC_NQ; ++j) qd[j] = plan_v[j];
    } else if (t >= plan_t[plan_n - 1]) {
      for (int j = 0; j < LAC_NQ; ++j) qd[j] = plan_v[(plan_n - 1) * LAC_NQ + j];
    } else {
      int k = 0;
      while (k + 1 < plan_n - 1 && plan_t[k + 1] <= t) ++k;
      double s = (t - plan_t[k]) / (plan_t[k + 1] - plan_t[k]);
      for (int j = 0; j < LAC_NQ; ++j)
        qd[j] = (1 - s) * plan_v[k * LAC_NQ + j] + s * plan_v[(k + 1) * LAC_NQ + j];
    }
    lac_loop_arg[0] = q;
    lac_loop_arg[1] = dq;
    lac_loop_arg[2] = qd;
    lac_loop_arg[3] = targets + (long) i * 12 * LAC_NA;
    lac_loop_arg[4] = target_v + (long) i * 6 * LAC_NA;
    lac_loop_arg[5] = gains;
    lac_loop_res[0] = tau;
    lac_loop_res[1] = taun;
    lac_loop_res[2] = pe;
    lac_loop_res[3] = re;
    lac_loop_res[4] = J;
    if (lac_control(lac_loop_arg, lac_loop_res, lac_loop_iw, lac_loop_w, 0)) {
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
      double c = tau[j] > tau_max[j] ? tau_max[j] : (tau[j] < -tau_max[j] ? -tau_max[j] : tau[j]);
      clipped |= c != tau[j];
      tau[j] = c;
      d->ctrl[act[j]] = c;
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
