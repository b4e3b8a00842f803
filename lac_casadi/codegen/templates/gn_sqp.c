/* Banded Gauss-Newton SQP for the look-ahead horizon NLP (lac_casadi, kinds 'gn' and 'gn-rti').
 *
 * Appended to the CasADi-generated stage functions lac_stage_eval (cost, gradient and
 * lower-triangular generalised Gauss-Newton Hessian of one horizon step, every term but
 * the jerk), lac_stage_value (the cost alone), lac_stage_pose_curvature (the pose term's
 * second-order part, see lac_pose_model) and lac_flange_positions. lac_plan.h (the one
 * definition of the C interface and of lac_stats) and the macros LAC_MAX_ITER, LAC_MAX_LS,
 * LAC_TOL_STEP, LAC_TOL_DEC, LAC_TOL_FINAL, LAC_RTI, LAC_IW_SIZE, LAC_W_SIZE and the arrays
 * lac_lbx, lac_ubx (joint bounds) and lac_max_step (rate limits) come before this file.
 *
 * The NLP:  min_x  sum_k J_k(q_k) + w5 sum_k ||(q_k - 3 q_{k-1} + 3 q_{k-2} - q_{k-3}) / dt^3||^2
 *           s.t.   q_min <= q_k <= q_max,  |q_k - q_{k-1}| <= s  (k = 1..N),
 * x = (q_1, ..., q_N), the three previous commands standing in for q_{-2..0}, and
 * s = velocity_fraction * v_max * dt the joints' largest change per step.
 *
 * Each iteration solves the QP  min_d 1/2 d'Hd + g'd  over the same constraints shifted to x,
 * with H the Gauss-Newton Hessian (its stage blocks corrected along the last steps by secants of
 * the stage gradients, see lac_secant; with -DLAC_POSE_CURV=1 also the pose term's second-order
 * part, see lac_pose_model): stage blocks on the diagonal plus the jerk's constant part,
 * which couples q_k only to q_{k-1..k-3} of the same joint. Ordered stage by stage, H is a band
 * matrix of half-bandwidth 3 nq, and the rate constraints couple only neighbouring stages: the
 * QP of gn_qp.h (a dual active-set method on the banded Cholesky factor, factorised once per QP)
 * keeps the band whatever binds. With nothing binding (the usual case: the joint-limit band keeps
 * plans away from the bounds) the QP is one factorisation and one solve.
 *
 * Globalisation: Levenberg-Marquardt damping lm I added to H, and Armijo backtracking on the
 * cost (the feasible set is convex and x and x + d are both in it, so the whole segment is).
 * The damping is at least LAC_LM_MIN and follows Nielsen's rule: it grows when a step needs
 * backtracking and shrinks with the ratio of achieved to predicted decrease. Along the
 * self-motion of long horizons the Gauss-Newton model has almost no curvature (the jerk barely
 * constrains the slow modes), and an undamped step runs far along them, past where the cost
 * turns up. The full-step candidate is evaluated with the full stage evaluation, so an accepted
 * full step costs no extra evaluation; backtracking uses the cheaper cost-only function. The
 * evaluation at the returned plan is kept: the next solve, from that plan shifted, copies the
 * stages whose inputs are bitwise the same (see lac_record).
 * Converged: the step is below LAC_TOL_STEP, or the model's predicted decrease (with the
 * damping at its minimum) or an accepted step's achieved decrease is below LAC_TOL_DEC (1 + |f|).
 * Kind 'gn-rti' takes LAC_MAX_ITER undamped full steps without line search.
 *
 * Non-finite values are failures: a cost, gradient or Hessian entry that is NaN or inf is an
 * evaluation error (status 3), as is a plan that is not finite; non-finite or negative inputs
 * are refused before any evaluation (status 7).
 *
 * Every instance owns its memory (lac_create / lac_free): no mutable static data, so separate
 * instances may run concurrently on separate threads. One instance is used by one thread at a time.
 */
#include <stdlib.h>
#include <string.h>
#include <time.h>
#ifdef LAC_TRACE
#include <stdio.h>
#endif

/* Levenberg-Marquardt damping of the Gauss-Newton Hessian (kind 'gn'): at least LAC_LM_MIN,
 * raised by Nielsen's rule when a step falls short of its prediction or needs backtracking.
 * The floor sits near the curvature the Gauss-Newton model misses along the self-motion (the
 * exact Hessian's smallest eigenvalues there are an order above the model's at N = 40): a lower
 * floor lets the first step of a long-horizon update overshoot and backtrack (docs/performance.md). */
#ifndef LAC_LM_MIN
#define LAC_LM_MIN 3e-2
#endif
/* The QP's cap on working-set changes (0: gn_qp.h's default, 4 NV + 20). */
#ifndef LAC_QP_MAX_ITER
#define LAC_QP_MAX_ITER 0
#endif
/* 1: the model's stage blocks carry a secant correction of the curvature their Gauss-Newton blocks
 * miss or overstate (see lac_secant); 0: the plain Gauss-Newton blocks. */
#ifndef LAC_SECANT
#define LAC_SECANT 1
#endif
/* 1: the model's stage blocks add the pose term's second-order part (lac_pose_model); 0 (the
 * default): they are the Gauss-Newton blocks alone. Opt-in: it cuts the iterations where targets
 * are out of reach but adds them where the flanges track, because the other terms' second-order
 * parts, which the model still leaves out, cancel it along the self-motion (docs/performance.md). */
#ifndef LAC_POSE_CURV
#define LAC_POSE_CURV 0
#endif
#define LAC_NV (LAC_N * LAC_NQ)
#include "gn_qp.h"

static double lac_now(void) { return lac_clock(); }

static const double lac_jc[4] = {1.0, -3.0, 3.0, -1.0};

/* What one full evaluation saw and gave per stage, before the jerk: inputs (q, target, weights)
 * and outputs (cost, gradient; the Hessians stay in the hs array the evaluation filled).
 * The previous solve's evaluation at its returned plan is kept as one: the next solve starts from
 * that plan shifted by one step, whose stage k is the old stage k + 1 with the same target when
 * the trajectory is sampled at the same instants; the stage function is then called with bitwise
 * the same inputs, and its outputs are copied instead (exact, not an approximation). */
typedef struct {
  double q[LAC_N][LAC_NQ], t[LAC_N][LAC_NT], w[10], f[LAC_N], g[LAC_N][LAC_NQ];
} lac_record;

struct lac_solver {
  /* the CasADi functions' work memory */
  const casadi_real* arg[64];
  casadi_real* res[64];
  casadi_int iw[LAC_IW_SIZE];
  casadi_real w[LAC_W_SIZE];
  /* the iterate, the trial point, the step, gradients and stage Hessians (column-major) at both */
  double x[LAC_NV], xt[LAC_NV], d[LAC_NV], g[LAC_NV], gt[LAC_NV], hv[LAC_NV];
  double hs[LAC_N][LAC_NQ * LAC_NQ], hst[LAC_N][LAC_NQ * LAC_NQ];
  /* the QP's bounds on d and its multipliers */
  double lo[LAC_NV], hi[LAC_NV], vlo[LAC_NV], vhi[LAC_NV], lam[LAC_NV], lam_v[LAC_NV];
  double step_lo[LAC_NQ], step_hi[LAC_NQ]; /* the bounds of q_1: joint bounds and rate limits from q_0 */
  lac_blk HB[LAC_N][4];                    /* the QP's Hessian, lower blocks */
  lac_qp_work qp;
  /* The last QP's active set, the next QP's guess (gn_qp.h's warm start): within a solve the previous
   * iteration's, at the start of a solve the previous solve's shifted by one step (see lac_shift_guess). */
  int guess_rows[LAC_NV];
  signed char guess_sides[LAC_NV];
  int guess_n;
  lac_record rec, rect, cache; /* the evaluations in (g, hs) and (gt, hst); the previous solve's */
  double cache_h[LAC_N][LAC_NQ * LAC_NQ];
  /* the secant corrections of the stage blocks (full, column-major), and the iterate and stage
   * gradients before the last accepted step */
  double sc[LAC_N][LAC_NQ * LAC_NQ], x_prev[LAC_NV], gs_prev[LAC_N][LAC_NQ];
  /* the pose term's second-order parts (lower, column-major) at the inputs recorded with them
   * (lac_pose_model); pc_on: this QP's model has them */
  double pc[LAC_N][LAC_NQ * LAC_NQ], pc_q[LAC_N][LAC_NQ], pc_t[LAC_N][LAC_NT], pc_w;
  int pc_valid, pc_on;
  int cache_valid, cache_hits;
  int sc_on; /* some correction is not zero */
  double eval_time, qp_time;
  double deadline; /* seconds a solve may take before it returns its last accepted iterate (0: no limit) */
  double t_full, t_cost; /* the last full evaluation's seconds with no stage reused, the last cost-only's */
  double t_finish;       /* the last lac_finish's seconds (the plan's position errors, the checks) */
  double t_qp_setup;     /* the last QP's seconds (assembly included) that added no constraint */
  int t_fresh;           /* which of t_full (1), t_cost (2), t_qp_setup (4) this solve measured */
  double* err_out; /* where each solve writes its plan's position errors (NULL: nowhere) */
  double p[LAC_NP], x0[LAC_NV]; /* lac_plan's packed inputs */
#ifdef LAC_TEST_HOOKS
  int test_poor;  /* the next solve treats the plain model as poor from its first QP */
  int test_drops;    /* corrections dropped for an indefinite QP Hessian, over the instance's life */
  int test_pc_drops; /* solves whose models dropped the pose curvature for an indefinite QP Hessian */
#endif
};

lac_solver* lac_create(void) { return (lac_solver*) calloc(1, sizeof(lac_solver)); }

void lac_free(lac_solver* s) { free(s); }

/* q_m for m = -2 .. N: the history, then the decision variables */
static const double* lac_qk(const double* x, const double* p, int m) {
  return m <= 0 ? p + (m + 2) * LAC_NQ : x + (m - 1) * LAC_NQ;
}

/* Cost of the jerk term and, if grad != 0, its gradient added to grad. */
static double lac_jerk(const double* x, const double* p, double w5, double* grad) {
  const double s = 1.0 / (LAC_DT * LAC_DT * LAC_DT);
  double f = 0.0;
  int k, j, l;
  if (w5 == 0.0) return 0.0;
  for (k = 1; k <= LAC_N; ++k) {
    for (j = 0; j < LAC_NQ; ++j) {
      double r = 0.0;
      for (l = 0; l < 4; ++l) r += lac_jc[l] * lac_qk(x, p, k - l)[j];
      r *= s;
      f += r * r;
      if (grad)
        for (l = 0; l < 4; ++l)
          if (k - l >= 1) grad[(k - l - 1) * LAC_NQ + j] += 2.0 * w5 * s * lac_jc[l] * r;
    }
  }
  return w5 * f;
}

static int lac_all_finite(const double* v, int n) {
  int i;
  for (i = 0; i < n; ++i)
    if (!isfinite(v[i])) return 0;
  return 1;
}

/* Full evaluation at x: cost, gradient and stage Hessians, recorded in rec. Returns 0 on success,
 * the stage function's code if it failed, -1 if anything it computed is not finite. */
static int lac_eval_full(lac_solver* s, const double* x, const double* p, double* f, double* g,
                         double hs[LAC_N][LAC_NQ * LAC_NQ], lac_record* rec) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  double fk = 0.0, t0 = lac_now(), dt;
  int k, ret = 0, reused = 0;
  const int same_w = s->cache_valid && !memcmp(w, s->cache.w, sizeof(s->cache.w));
  *f = 0.0;
  for (k = 0; k < LAC_N && !ret; ++k) {
    const double* tk = p + 3 * LAC_NQ + k * LAC_NT;
    if (same_w && k + 1 < LAC_N && !memcmp(x + k * LAC_NQ, s->cache.q[k + 1], sizeof(s->cache.q[0])) &&
        !memcmp(tk, s->cache.t[k + 1], sizeof(s->cache.t[0]))) {
      fk = s->cache.f[k + 1];
      memcpy(g + k * LAC_NQ, s->cache.g[k + 1], sizeof(s->cache.g[0]));
      memcpy(hs[k], s->cache_h[k + 1], sizeof(s->cache_h[0]));
      ++s->cache_hits;
      ++reused;
    } else {
      s->arg[0] = x + k * LAC_NQ;
      s->arg[1] = tk;
      s->arg[2] = w;
      s->arg[3] = w + 5;
      s->res[0] = &fk;
      s->res[1] = g + k * LAC_NQ;
      s->res[2] = hs[k];
      ret = lac_stage_eval(s->arg, s->res, s->iw, s->w, 0);
    }
    memcpy(rec->q[k], x + k * LAC_NQ, sizeof(rec->q[0]));
    memcpy(rec->t[k], tk, sizeof(rec->t[0]));
    memcpy(rec->g[k], g + k * LAC_NQ, sizeof(rec->g[0]));
    rec->f[k] = fk;
    *f += fk;
  }
  memcpy(rec->w, w, sizeof(rec->w));
  if (!ret) *f += lac_jerk(x, p, w[4], g);
  if (!ret && !(isfinite(*f) && lac_all_finite(g, LAC_NV) && lac_all_finite(&hs[0][0], LAC_N * LAC_NQ * LAC_NQ)))
    ret = -1;
  dt = lac_now() - t0;
  s->eval_time += dt;
  if (!reused && !ret) {
    s->t_full = dt;
    s->t_fresh |= 1;
  }
  return ret;
}

/* The full-step trial was accepted: its evaluation becomes the one at x. */
static void lac_take_trial(lac_solver* s) {
  memcpy(s->g, s->gt, sizeof(s->g));
  memcpy(s->hs, s->hst, sizeof(s->hs));
  memcpy(&s->rec, &s->rect, sizeof(s->rec));
}

/* Cost only at x. Returns 0 on success (a finite cost). */
static int lac_eval_cost(lac_solver* s, const double* x, const double* p, double* f) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  double fk = 0.0, t0 = lac_now();
  int k, ret = 0;
  *f = 0.0;
  for (k = 0; k < LAC_N && !ret; ++k) {
    s->arg[0] = x + k * LAC_NQ;
    s->arg[1] = p + 3 * LAC_NQ + k * LAC_NT;
    s->arg[2] = w;
    s->res[0] = &fk;
    ret = lac_stage_value(s->arg, s->res, s->iw, s->w, 0);
    *f += fk;
  }
  if (!ret) *f += lac_jerk(x, p, w[4], 0);
  if (!ret && !isfinite(*f)) ret = -1;
  s->eval_time += lac_now() - t0;
  if (!ret) {
    s->t_cost = lac_now() - t0;
    s->t_fresh |= 2;
  }
  return ret;
}

/* The pose term's second-order part S_k of every stage at x, into pc (the exact Hessian of w1 f1 less
 * its Gauss-Newton block: 2 w1 sum_i r_i d^2 r_i / dq^2 over the pose residuals r). Where a target
 * is out of reach the residuals stay large, and the Gauss-Newton model, which drops S_k, overstates
 * the cost's curvature along the steps: they then deliver a steady multiple of their predicted
 * decrease and the SQP converges linearly (docs/performance.md). With S_k the model is the exact
 * Hessian but for the second-order parts of f2 and f4. Where a flange tracks its target those
 * cancel its part of S_k along the self-motion, and that part alone overstates the curvature there:
 * so S_k holds only the parts of arms whose pose error is above POSE_CURVATURE_GATE (0.5 mm, in
 * lac_stage_pose_curvature itself). Opt-in (docs/performance.md).
 * S_k is indefinite in general; the QP's factorisation says when the model is (lac_solve_packed
 * then drops S for the rest of the solve). `shift`: the previous solve's values serve stage k when
 * its inputs (q_k, target_k, w1) are bitwise those of stage k + 1 there, as lac_eval_full reuses
 * its evaluations. Returns 0, or 1 if the function failed or gave a non-finite value. */
static int lac_pose_model(lac_solver* s, const double* x, const double* p, int shift) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  double t0 = lac_now();
  int k, ret = 0;
  shift = shift && s->pc_valid && s->pc_w == w[0];
  for (k = 0; k < LAC_N && !ret; ++k) {
    const double* tk = p + 3 * LAC_NQ + k * LAC_NT;
    if (shift && k + 1 < LAC_N && !memcmp(x + k * LAC_NQ, s->pc_q[k + 1], sizeof(s->pc_q[0])) &&
        !memcmp(tk, s->pc_t[k + 1], sizeof(s->pc_t[0]))) {
      memcpy(s->pc[k], s->pc[k + 1], sizeof(s->pc[0])); /* stage k + 1 is not yet overwritten */
    } else {
      s->arg[0] = x + k * LAC_NQ;
      s->arg[1] = tk;
      s->arg[2] = w;
      s->res[0] = s->pc[k];
      ret = lac_stage_pose_curvature(s->arg, s->res, s->iw, s->w, 0);
      if (!ret && !lac_all_finite(s->pc[k], LAC_NQ * LAC_NQ)) ret = 1;
    }
    memcpy(s->pc_q[k], x + k * LAC_NQ, sizeof(s->pc_q[0]));
    memcpy(s->pc_t[k], tk, sizeof(s->pc_t[0]));
  }
  s->pc_w = w[0];
  s->pc_valid = !ret;
  s->eval_time += lac_now() - t0;
  return ret != 0;
}

/* The blocks of H: stage blocks (with the pose curvature when s->pc_on, and the secant corrections
 * when `corrected`), the jerk's 2 w5 D'D, a small diagonal shift, and the Levenberg-Marquardt
 * damping lm on the diagonal. */
static void lac_assemble(lac_solver* s, double hs[LAC_N][LAC_NQ * LAC_NQ], double w5, double lm, int corrected) {
  const double s2 = 2.0 * w5 / (LAC_DT * LAC_DT * LAC_DT * LAC_DT * LAC_DT * LAC_DT);
  double dmax = 0.0, shift;
  int k, i, j, a, b;
  memset(s->HB, 0, sizeof(s->HB));
  for (k = 0; k < LAC_N; ++k)
    for (j = 0; j < LAC_NQ; ++j)
      for (i = j; i < LAC_NQ; ++i)
        s->HB[k][0][j][i] = s->HB[k][0][i][j] = hs[k][j * LAC_NQ + i] + (corrected ? s->sc[k][j * LAC_NQ + i] : 0.0) +
                                                (s->pc_on ? s->pc[k][j * LAC_NQ + i] : 0.0);
  /* jerk: residual k (1..N) touches q_{k-a}, q_{k-b} (a <= b) of the same joint */
  if (w5 != 0.0)
    for (k = 1; k <= LAC_N; ++k)
      for (a = 0; a < 4; ++a)
        for (b = a; b < 4; ++b) {
          if (k - b < 1) continue;
          for (j = 0; j < LAC_NQ; ++j) s->HB[k - a - 1][b - a][j][j] += s2 * lac_jc[a] * lac_jc[b];
        }
  for (k = 0; k < LAC_N; ++k)
    for (i = 0; i < LAC_NQ; ++i)
      if (s->HB[k][0][i][i] > dmax) dmax = s->HB[k][0][i][i];
  /* keeps the factorisation defined when a weight is 0 and a direction carries no curvature */
  shift = 1e-10 * dmax + 1e-12 + lm;
  for (k = 0; k < LAC_N; ++k)
    for (i = 0; i < LAC_NQ; ++i) s->HB[k][0][i][i] += shift;
}

/* After an accepted step from x_prev to x (the evaluation at x in rec and hs) whose decrease the
 * model did not predict to 5 %: each stage cost
 * depends on its own q_k alone, so the change y_k of its gradient over the step s_k gives the
 * stage's mean curvature along s_k exactly, s_k'y_k. The Gauss-Newton block G_k drops the terms'
 * second derivatives (of the Jacobians and, in f2 and f4, of the inner functions), so its
 * curvature along s_k, s_k'G_k s_k, can be well off: too little and the steps overshoot, too much
 * and they stop short; either way the SQP converges only linearly. The correction S_k is replaced
 * along s_k, S_k <- (I - P) S_k (I - P) + c s_k s_k' / |s_k|^4 with P = s_k s_k' / |s_k|^2, so that
 * the model block G_k + S_k has the secant's curvature c + s_k'G_k s_k = s_k'y_k along s_k and
 * keeps S_k's other directions; c is bounded below by -0.9 s_k'G_k s_k (the model keeps a tenth
 * of its Gauss-Newton curvature). The band is kept (S_k is a block of stage k).
 * A solve that continues the previous one (warm-started from its plan shifted) starts from its
 * corrections shifted by one step with the plan (stage k takes the old stage k + 1's, the last
 * keeps its own): the curvature missed along the self-motion persists from one update to the
 * next (lac_start_secant). The corrections are learnt from every step but used only once a step
 * of the solve has shown the plain model poor (backtracked, or a gain ratio outside [0.5, 2]), so
 * that an update the plain model solves in two iterations is solved as before; and convergence
 * found with the corrected model is confirmed by a QP with the plain one (a correction carried
 * from an earlier update can overstate the curvature along a flat direction, and the corrected
 * steps there end short of the minimum). Where a correction leaves the QP's Hessian indefinite,
 * the QP says so and the corrections are dropped (lac_solve_packed). */
static void lac_secant(lac_solver* s) {
  int k, i, j;
  for (k = 0; k < LAC_N; ++k) {
    double sk[LAC_NQ], v[LAC_NQ], ss = 0.0, sy = 0.0, sgs = 0.0, svs = 0.0, c;
    double* S = s->sc[k];
    for (i = 0; i < LAC_NQ; ++i) {
      sk[i] = s->x[k * LAC_NQ + i] - s->x_prev[k * LAC_NQ + i];
      ss += sk[i] * sk[i];
      sy += sk[i] * (s->rec.g[k][i] - s->gs_prev[k][i]);
    }
    if (!(ss > 0.0)) continue;
    for (j = 0; j < LAC_NQ; ++j) {
      double gj = 0.0, vj = 0.0;
      for (i = 0; i < LAC_NQ; ++i) {
        gj += s->hs[k][i >= j ? j * LAC_NQ + i : i * LAC_NQ + j] * sk[i]; /* hs holds the lower triangle */
        vj += S[j * LAC_NQ + i] * sk[i];
      }
      v[j] = vj;
      sgs += sk[j] * gj;
      svs += sk[j] * vj;
    }
    c = sy - sgs;
    if (c < -0.9 * sgs) c = -0.9 * sgs;
    if (!isfinite(c)) continue;
    for (j = 0; j < LAC_NQ; ++j)
      for (i = 0; i < LAC_NQ; ++i) S[j * LAC_NQ + i] += (-(sk[i] * v[j] + v[i] * sk[j]) + (svs + c) * sk[i] * sk[j] / ss) / ss;
    s->sc_on = 1;
  }
}

/* The corrections at the start of a solve (see lac_secant): the previous solve's, moved one step
 * earlier with its plan, when this solve continues it (its feasible start, x0 after
 * lac_feasible_start, is that plan shifted by one step, to 1e-8 rad, up to the extrapolated last
 * step: whether the caller or the solver made x0 feasible, the decision is the same); otherwise
 * none, so that a solve from any other start does not depend on what the instance solved before.
 * Called before s->x changes. */
static void lac_start_secant(lac_solver* s, const double* x0) {
  int i, same = s->sc_on;
  if (!same) return; /* every correction is zero already */
  for (i = 0; same && i < LAC_NV - LAC_NQ; ++i) same = fabs(x0[i] - s->x[i + LAC_NQ]) <= 1e-8;
  if (same) {
    memmove(s->sc[0], s->sc[1], (LAC_N - 1) * sizeof(s->sc[0]));
    return;
  }
  memset(s->sc, 0, sizeof(s->sc));
  s->sc_on = 0;
}

/* The QP's constraints on d at the iterate x: joint bounds (the first step's also within the
 * rate limit of q_0) and the rate limits between neighbouring steps. */
static void lac_qp_bounds(lac_solver* s, const double* x) {
  int k, j, i;
  for (j = 0; j < LAC_NQ; ++j) {
    s->lo[j] = s->step_lo[j] - x[j];
    s->hi[j] = s->step_hi[j] - x[j];
    s->vlo[j] = -INFINITY;
    s->vhi[j] = INFINITY;
  }
  for (k = 1; k < LAC_N; ++k)
    for (j = 0; j < LAC_NQ; ++j) {
      const double dx = x[k * LAC_NQ + j] - x[(k - 1) * LAC_NQ + j];
      i = k * LAC_NQ + j;
      s->lo[i] = lac_lbx[j] - x[i];
      s->hi[i] = lac_ubx[j] - x[i];
      s->vlo[i] = -lac_max_step[j] - dx;
      s->vhi[i] = lac_max_step[j] - dx;
    }
}

/* x + alpha d, clipped to the joint bounds (the QP's solution meets them to its tolerance). */
static void lac_trial_point(const lac_solver* s, const double* x, const double* d, double alpha, double* xt) {
  int i;
  for (i = 0; i < LAC_NV; ++i) {
    const double lo = i < LAC_NQ ? s->step_lo[i] : lac_lbx[i % LAC_NQ];
    const double hi = i < LAC_NQ ? s->step_hi[i] : lac_ubx[i % LAC_NQ];
    const double v = x[i] + alpha * d[i];
    xt[i] = v < lo ? lo : (v > hi ? hi : v);
  }
}

/* The stationarity residual g + lam + D' lam_v of the last QP's multipliers, inf-norm. */
static double lac_kkt_residual(const lac_solver* s) {
  double m = 0.0;
  int i;
  for (i = 0; i < LAC_NV; ++i) {
    double r = s->g[i] + s->lam[i];
    if (i >= LAC_NQ) r += s->lam_v[i];
    if (i + LAC_NQ < LAC_NV) r -= s->lam_v[i + LAC_NQ];
    if (fabs(r) > m) m = fabs(r);
  }
  return m;
}

/* The start: x0 moved into the feasible set step by step (each q_k into the joint bounds and
 * within the rate limit of q_{k-1}), written to `out` (the projection LacProblem.feasible_plan
 * makes: a feasible x0 is returned unchanged). Returns 0, or 1 if q_0 lies so far outside the
 * joint bounds that no first step reaches them (`out` is then not written). */
static int lac_feasible_start(lac_solver* s, const double* x0, const double* p, double* out) {
  const double* q0 = p + 2 * LAC_NQ;
  int k, j;
  for (j = 0; j < LAC_NQ; ++j) {
    const double lo = q0[j] - lac_max_step[j], hi = q0[j] + lac_max_step[j];
    s->step_lo[j] = lo > lac_lbx[j] ? lo : lac_lbx[j];
    s->step_hi[j] = hi < lac_ubx[j] ? hi : lac_ubx[j];
    if (s->step_lo[j] > s->step_hi[j]) return 1;
  }
  for (k = 0; k < LAC_N; ++k)
    for (j = 0; j < LAC_NQ; ++j) {
      const double prev = k ? out[(k - 1) * LAC_NQ + j] : q0[j];
      double lo = prev - lac_max_step[j], hi = prev + lac_max_step[j], v = x0[k * LAC_NQ + j];
      if (k == 0) {
        lo = s->step_lo[j];
        hi = s->step_hi[j];
      } else {
        if (lo < lac_lbx[j]) lo = lac_lbx[j];
        if (hi > lac_ubx[j]) hi = lac_ubx[j];
      }
      out[k * LAC_NQ + j] = v < lo ? lo : (v > hi ? hi : v);
    }
  return 0;
}

/* The previous solve's active set, moved one step earlier as its plan is: a row of step k becomes
 * the same row of step k - 1; the rate row of step 1 becomes step 0's joint bound (which carries
 * the rate limit from q_0); rows of step 0 leave. */
static void lac_shift_guess(lac_solver* s) {
  int q, n = 0;
  for (q = 0; q < s->guess_n; ++q) {
    int c = s->guess_rows[q];
    if (c < LAC_NV) {
      if (c < LAC_NQ) continue;
      c -= LAC_NQ;
    } else {
      const int r = c - LAC_NV;
      c = r < 2 * LAC_NQ ? r % LAC_NQ : c - LAC_NQ;
    }
    s->guess_rows[n] = c;
    s->guess_sides[n++] = s->guess_sides[q];
  }
  s->guess_n = n;
}

/* 0 when x0 and p are finite and the weights (w, sqrt w) non-negative. */
static int lac_check_inputs(const double* x0, const double* p) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  int k;
  if (!lac_all_finite(x0, LAC_NV) || !lac_all_finite(p, LAC_NP)) return 1;
  for (k = 0; k < 10; ++k)
    if (w[k] < 0.0) return 1;
  return 0;
}

int lac_position_errors(lac_solver* s, const double* x, const double* p, double* err) {
  double pos[LAC_NT / 4];
  int k, a, ret;
  for (k = 0; k < LAC_N; ++k) {
    s->arg[0] = x + k * LAC_NQ;
    s->res[0] = pos;
    ret = lac_flange_positions(s->arg, s->res, s->iw, s->w, 0);
    if (ret) return ret;
    for (a = 0; a < LAC_NT / 12; ++a) {
      const double* t = p + 3 * LAC_NQ + k * LAC_NT + 12 * a;
      double dx = t[0] - pos[3 * a], dy = t[1] - pos[3 * a + 1], dz = t[2] - pos[3 * a + 2];
      err[k * (LAC_NT / 12) + a] = sqrt(dx * dx + dy * dy + dz * dz);
    }
  }
  return 0;
}

void lac_set_position_error_output(lac_solver* s, double* err) { s->err_out = err; }

int lac_set_deadline(lac_solver* s, double seconds) {
  if (!(seconds >= 0.0) || !isfinite(seconds)) return 1;
  s->deadline = seconds;
  return 0;
}

#ifdef LAC_TEST_HOOKS
/* Tests only: the reserves as one slow measurement of each would leave them [s]. */
void lac_test_set_reserves(lac_solver* s, double t_full, double t_cost, double t_qp_setup) {
  s->t_full = t_full;
  s->t_cost = t_cost;
  s->t_qp_setup = t_qp_setup;
}

/* Tests only: a correction c I in every stage block, which the next solve keeps when it continues
 * this one (lac_start_secant) and uses from its first QP. */
void lac_test_plant_correction(lac_solver* s, double c) {
  int k, i;
  memset(s->sc, 0, sizeof(s->sc));
  for (k = 0; k < LAC_N; ++k)
    for (i = 0; i < LAC_NQ; ++i) s->sc[k][i * LAC_NQ + i] = c;
  s->sc_on = 1;
  s->test_poor = 1;
}

/* Tests only: how often a solve of this instance dropped its corrections for an indefinite QP. */
int lac_test_correction_drops(const lac_solver* s) { return s->test_drops; }

/* Tests only: how many solves of this instance dropped the pose curvature for an indefinite QP. */
int lac_test_pose_curvature_drops(const lac_solver* s) { return s->test_pc_drops; }
#endif

/* No time left before the solve's deadline (t_end on lac_clock; 0: none) for work that takes `need` s? */
static int lac_late(double t_end, double need) { return t_end > 0.0 && lac_now() + need > t_end; }

/* Fill stats and return the usable flag (0 usable). */
static int lac_finish(lac_solver* s, const double* p, double* x_out, double* lam_x, lac_stats* stats, int status,
                      int it, int ret, double du, double step_inf, double cost, int qp_iters, int qp_status,
                      int qp_active, int n_eval, int n_cost, double t_start, int evaluated) {
  double pr = 0.0, vel = 0.0, t_in = lac_now();
  int i, k, j;
  memcpy(x_out, s->x, sizeof(s->x));
  if (lam_x) memcpy(lam_x, s->lam, sizeof(s->lam));
  if (!lac_all_finite(x_out, LAC_NV) || !isfinite(cost)) {
    if (status != 6 && status != 7) status = 3;
    evaluated = 0;
  }
  if (s->err_out && (status == 7 || lac_position_errors(s, s->x, p, s->err_out)))
    for (i = 0; i < LAC_N * (LAC_NT / 12); ++i) s->err_out[i] = NAN;
  /* keep the evaluation at the returned plan for the next solve (see lac_record) */
  s->cache_valid = evaluated && !ret && status != 3;
  if (s->cache_valid) {
    memcpy(&s->cache, &s->rec, sizeof(s->cache));
    memcpy(s->cache_h, s->hs, sizeof(s->cache_h));
  }
  for (k = 0; k < LAC_N; ++k)
    for (j = 0; j < LAC_NQ; ++j) {
      const double q = x_out[k * LAC_NQ + j], prev = k ? x_out[(k - 1) * LAC_NQ + j] : p[2 * LAC_NQ + j];
      const double v = lac_lbx[j] - q, u = q - lac_ubx[j], dv = fabs(q - prev) - lac_max_step[j];
      if (v > pr) pr = v;
      if (u > pr) pr = u;
      if (dv > vel) vel = dv;
    }
  if (stats) {
    stats->status = status;
    stats->iterations = it;
    stats->pr_inf = pr;
    stats->du_inf = du;
    stats->step_inf = step_inf;
    stats->cost = cost;
    stats->return_code = ret;
    stats->qp_iterations = qp_iters;
    stats->evaluations = n_eval;
    stats->cost_evaluations = n_cost;
    stats->t_eval = s->eval_time;
    stats->t_qp = s->qp_time;
    stats->t_total = lac_now() - t_start;
    stats->stage_reuses = s->cache_hits;
    stats->qp_active = qp_active;
    stats->qp_status = qp_status;
    stats->vel_inf = vel;
  }
  /* A reserve this solve did not measure again is halved. Otherwise one slow measurement (the
   * thread preempted, a page fault) would stop every later solve before its first QP: such a
   * solve measures nothing, so its reserves would never shrink back. */
  if (!(s->t_fresh & 1)) s->t_full *= 0.5;
  if (!(s->t_fresh & 2)) s->t_cost *= 0.5;
  if (!(s->t_fresh & 4)) s->t_qp_setup *= 0.5;
  s->t_finish = lac_now() - t_in;
  if (status == 8) return 0; /* the last accepted iterate: feasible, and no worse than the start */
  return LAC_RTI ? status != 0 : status > 1;
}

int lac_solve_packed(lac_solver* s, const double* x0, const double* p, const double* lam_x0, double* x_out,
                     double* lam_x, lac_stats* stats) {
  double t_start = lac_now(), f = 0.0, ft = 0.0, step_inf = 0.0, du = 0.0, cost = NAN, nu = 2.0;
  double lm = LAC_RTI ? 0.0 : LAC_LM_MIN; /* one rti step is the plain Gauss-Newton step */
  int corrected = 0, confirm = 0; /* this QP's model has the secant corrections; the next one must not */
  /* the models of this solve have the pose curvature (until one is indefinite); pc holds it at x */
  int pc_want = LAC_POSE_CURV, pc_fresh = 0, pc_have = 0;
  /* a step of this solve was backtracked or delivered less than half or more than twice its
   * prediction: from then on the QPs use the corrected model (see lac_secant) */
  int poor = 0;
#ifdef LAC_TEST_HOOKS
  poor = s->test_poor;
  s->test_poor = 0;
#endif
  const double w5 = p[3 * LAC_NQ + LAC_N * LAC_NT + 4];
  int i, it = 0, status = 2, ret, qp_iters = 0, qp_status = 0, qp_active = 0, n_eval = 0, n_cost = 0, evaluated = 0;
  /* the deadline on lac_clock: no QP starts without the time to evaluate its step after it, no
   * constraint is added to a QP past that time, and no evaluation starts that the last one of its
   * kind says would end past the deadline (less the time the last solve took to finish); the solve
   * then returns its last accepted iterate (status 8) */
  const double t_end = s->deadline > 0.0 ? t_start + s->deadline - s->t_finish : 0.0;
  (void) lam_x0;
  s->eval_time = s->qp_time = 0.0;
  s->cache_hits = 0;
  s->t_fresh = 0;
  memset(s->lam, 0, sizeof(s->lam));
  memset(s->lam_v, 0, sizeof(s->lam_v));
  /* the feasible start goes to the trial buffer first: lac_start_secant compares it with the
   * previous plan, which s->x still holds */
  status = lac_check_inputs(x0, p) ? 7 : lac_feasible_start(s, x0, p, s->xt) ? 6 : 0;
  lac_start_secant(s, status ? x0 : s->xt);
  if (status) { /* invalid input, or no first step reaches the bounds: the plan returned holds q_0 */
    for (i = 0; i < LAC_NV; ++i) s->x[i] = p[2 * LAC_NQ + i % LAC_NQ];
    s->cache_valid = 0;
    return lac_finish(s, p, x_out, lam_x, stats, status, 0, 0, du, 0.0, NAN, 0, 0, 0, 0, 0, t_start, 0);
  }
  memcpy(s->x, s->xt, sizeof(s->x));
  status = 2;
  lac_shift_guess(s);
  ret = lac_eval_full(s, s->x, p, &f, s->g, s->hs, &s->rec);
  ++n_eval;
  if (ret) status = 3;
  cost = f;
  evaluated = !ret; /* rec, g and hs hold the evaluation at x */
  while (!ret && it < LAC_MAX_ITER) {
    double slope = 0.0, model = 0.0, alpha = 1.0, dd = 0.0, tq = lac_now();
    int accepted = 0, late = 0, ls, final, fits = 0;
    lac_qp_info qi;
    if (lac_late(t_end, s->t_qp_setup + s->t_full)) { /* no time for a QP and the evaluation of its step */
      status = 8;
      break;
    }
    lac_qp_bounds(s, s->x);
    corrected = LAC_SECANT && s->sc_on && poor && !confirm;
    if (pc_want && !corrected && !pc_fresh) { /* at the solve's first iterate, from the previous solve's */
      pc_have = !lac_pose_model(s, s->x, p, it == 0);
      pc_fresh = 1;
    }
    /* the secant corrections are fitted to the Gauss-Newton blocks: a model has them or S, not both */
    s->pc_on = pc_want && pc_have && pc_fresh && !corrected;
    lac_assemble(s, s->hs, w5, lm, corrected);
    lac_qp_solve_warm(&s->qp, (const lac_blk(*)[4]) s->HB, s->g, s->lo, s->hi, s->vlo, s->vhi, LAC_QP_MAX_ITER,
                      t_end > 0.0 ? t_end - s->t_full : 0.0, s->guess_rows, s->guess_sides, s->guess_n, s->d, s->lam, s->lam_v, &qi);
#ifdef LAC_TRACE
    { /* how good the QP's guess of its active set was (benchmarks/qp_guess.py) */
      int a, b, right = 0;
      for (a = 0; a < s->guess_n; ++a)
        for (b = 0; b < qi.n_active; ++b) right += s->guess_rows[a] == s->qp.act[b] && s->guess_sides[a] == s->qp.side[b];
      fprintf(stderr, "qp guess %d right %d active %d changes %d status %d starts %d fixed %d pc %d\n", s->guess_n, right,
              qi.n_active, qi.iterations, qi.status, qi.factorizations, qi.fixed, s->pc_on);
    }
#endif
    if (qi.status != LAC_QP_NOT_PD) { /* an indefinite model ends the QP without a solution: the guess stands */
      s->guess_n = qi.status == LAC_QP_OPTIMAL ? qi.n_active : 0;
      memcpy(s->guess_rows, s->qp.act, (size_t) s->guess_n * sizeof(int));
      memcpy(s->guess_sides, s->qp.side, (size_t) s->guess_n);
    }
    tq = lac_now() - tq;
    s->qp_time += tq;
    if (qi.iterations == 0 && qi.status == LAC_QP_OPTIMAL) {
      s->t_qp_setup = tq;
      s->t_fresh |= 4;
    }
    qp_iters += qi.iterations + 1;
    qp_status = qi.status;
    qp_active = qi.n_active;
    du = lac_kkt_residual(s);
#if LAC_SECANT
    if (qi.status == LAC_QP_NOT_PD && corrected) { /* the correction made the model indefinite: drop it */
      memset(s->sc, 0, sizeof(s->sc));
      s->sc_on = 0;
#ifdef LAC_TEST_HOOKS
      ++s->test_drops;
#endif
      continue;
    }
#endif
    if (qi.status == LAC_QP_NOT_PD && s->pc_on) { /* the pose curvature made the model indefinite */
      pc_want = 0;
#ifdef LAC_TEST_HOOKS
      ++s->test_pc_drops;
#endif
      continue;
    }
    if (qi.status == LAC_QP_DEADLINE) { /* the QP's iterate is not a feasible step: none is taken */
      status = 8;
      break;
    }
    if (qi.status == LAC_QP_INFEASIBLE) {
      status = 6;
      break;
    }
    if (qi.status != LAC_QP_OPTIMAL) {
      status = 5;
      break;
    }
    ++it;
    step_inf = 0.0;
    for (i = 0; i < LAC_NV; ++i) {
      if (fabs(s->d[i]) > step_inf) step_inf = fabs(s->d[i]);
      slope += s->g[i] * s->d[i];
      dd += s->d[i] * s->d[i];
    }
    lac_band_mv((const lac_blk(*)[4]) s->HB, s->d, s->hv);
    for (i = 0; i < LAC_NV; ++i) model += 0.5 * s->d[i] * s->hv[i];
    /* predicted change of the cost by the Gauss-Newton model (the damping is not the cost's), <= 0 */
    model += slope - 0.5 * lm * dd;
#if LAC_RTI
    lac_trial_point(s, s->x, s->d, 1.0, s->x);
    cost = f + model;
    status = 0;
    evaluated = 0;
    if (it < LAC_MAX_ITER) {
      ret = lac_eval_full(s, s->x, p, &f, s->g, s->hs, &s->rec);
      ++n_eval;
      cost = f;
      if (ret) status = 3;
      evaluated = !ret;
    }
    continue;
#else
    if (step_inf <= LAC_TOL_STEP || -model <= LAC_TOL_DEC * (1.0 + fabs(f))) {
      /* Converged only by the undamped model: a damped step can be short far from a minimum; nor
       * by a corrected model: a correction carried from an earlier update can overstate the
       * curvature along a flat direction, and its steps there end short of the minimum. One QP
       * with neither confirms it. */
      if (lm > LAC_LM_MIN || corrected) {
        lm = LAC_LM_MIN;
        confirm = corrected;
        continue;
      }
      status = step_inf <= LAC_TOL_STEP ? 0 : 1;
      break;
    }
    /* A last step: its predicted decrease is below LAC_TOL_FINAL (1 + |f|), so once it is
     * accepted as a full step that delivered what the model predicted (half to 1.5 times: the
     * prediction bounds what is left only where the model fits), the solve stops. */
    final = lm <= LAC_LM_MIN && !corrected && -model <= LAC_TOL_FINAL * (1.0 + fabs(f));
    confirm = 0;
    for (ls = 0; ls <= LAC_MAX_LS; ++ls) {
      lac_trial_point(s, s->x, s->d, alpha, s->xt);
      if (ls == 0) {
        ret = lac_eval_full(s, s->xt, p, &ft, s->gt, s->hst, &s->rect);
        ++n_eval;
      } else {
        if (lac_late(t_end, s->t_cost)) {
          late = 1;
          break;
        }
        ret = lac_eval_cost(s, s->xt, p, &ft);
        ++n_cost;
      }
      if (ret) { /* a failed or non-finite evaluation counts as no decrease */
        ret = 0;
        alpha *= 0.5;
        continue;
      }
      if (ft <= f + 1e-4 * alpha * slope) {
        accepted = 1;
        break;
      }
      alpha *= 0.5;
    }
#ifdef LAC_TRACE
    fprintf(stderr, "it %d f %.10g model %.3e actual %.3e ls %d lm %.2e step %.3e du %.3e qp %d active %d\n", it, f,
            model, ft - f, ls, lm, step_inf, du, qp_iters, qp_active);
#endif
    if (late) { /* the iterate, its evaluation and its cost stand */
      status = 8;
      break;
    }
    if (!accepted) {
      status = 4;
      break;
    }
    /* Damping: the Gauss-Newton model fits where the full step delivered most of its predicted
     * decrease; a backtracked or poorly predicted step raises the damping, so the next direction
     * turns from the flat directions (where the model has almost no curvature) to the gradient. */
    if (ls > 0) {
      poor = 1;
      lm = lm < LAC_LM_MIN ? LAC_LM_MIN : nu * lm;
      nu *= 2.0;
    } else { /* Nielsen's update from the gain ratio rho of the full step */
      double rho = (ft - f) / model, c = 2.0 * rho - 1.0, fac = 1.0 - c * c * c;
      fits = rho >= 0.95 && rho <= 1.0 / 0.95;
      if (!(rho >= 0.5 && rho <= 2.0)) poor = 1;
      lm *= fac > 1.0 / 3.0 ? fac : 1.0 / 3.0;
      if (lm < LAC_LM_MIN) lm = LAC_LM_MIN;
      nu = 2.0;
    }
    memcpy(s->x_prev, s->x, sizeof(s->x));
    memcpy(s->gs_prev, s->rec.g, sizeof(s->gs_prev));
    memcpy(s->x, s->xt, sizeof(s->x));
    pc_fresh = 0;
    evaluated = 0;
    if (final && ls == 0 && ft - f <= 0.5 * model && ft - f >= 1.5 * model) {
      /* stop without the QP that would confirm it; the full evaluation still serves the next solve */
      f = cost = ft;
      status = 0;
      lac_take_trial(s);
      evaluated = 1;
      break;
    }
    /* The step delivered (almost) nothing: the cost is converged even where the model is not. */
    if (f - ft <= LAC_TOL_DEC * (1.0 + fabs(f))) {
      f = cost = ft;
      status = 1;
      if (ls == 0) { /* the trial's evaluation is the one at the returned plan */
        lac_take_trial(s);
        evaluated = 1;
      }
      break;
    }
    if (ls == 0) {
      f = ft;
      lac_take_trial(s);
    } else if (lac_late(t_end, s->t_full)) { /* the step is taken; its full evaluation would only serve a next step */
      f = cost = ft;
      status = 8;
      break;
    } else {
      ret = lac_eval_full(s, s->x, p, &f, s->g, s->hs, &s->rec);
      ++n_eval;
      if (ret) {
        status = 3;
        break;
      }
    }
    evaluated = 1;
    cost = f;
    /* a full step within 5 % of its prediction: the model fits along it, and a secant over it
     * would only carry the noise of a long step's mean curvature into the corrections */
    if (LAC_SECANT && !fits) lac_secant(s);
    if (it >= LAC_MAX_ITER) status = 2;
#endif
  }
  return lac_finish(s, p, x_out, lam_x, stats, status, it, ret, du, step_inf, cost, qp_iters, qp_status, qp_active,
                    n_eval, n_cost, t_start, evaluated);
}

int lac_plan(lac_solver* s, const double* q_commanded, const double* targets, const double* weights,
             const double* q_init, double* q_traj, lac_stats* stats) {
  int k;
  for (k = 0; k < 3 * LAC_NQ; ++k) s->p[k] = q_commanded[k];
  for (k = 0; k < LAC_N * LAC_NT; ++k) s->p[3 * LAC_NQ + k] = targets[k];
  for (k = 0; k < 5; ++k) {
    /* a NaN or negative weight is refused (status 7), never replaced */
    const double wk = weights[k];
    s->p[3 * LAC_NQ + LAC_N * LAC_NT + k] = wk;
    s->p[3 * LAC_NQ + LAC_N * LAC_NT + 5 + k] = wk >= 0.0 ? sqrt(wk) : wk;
  }
  for (k = 0; k < LAC_NV; ++k) s->x0[k] = q_init ? q_init[k] : q_commanded[2 * LAC_NQ + k % LAC_NQ];
  return lac_solve_packed(s, s->x0, s->p, 0, q_traj, 0, stats);
}
