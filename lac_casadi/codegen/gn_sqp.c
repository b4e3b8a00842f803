/* Banded Gauss-Newton SQP for the look-ahead horizon NLP (lac_casadi, kinds 'gn' and 'gn-rti').
 *
 * Appended to the CasADi-generated stage functions lac_stage_eval (cost, gradient and
 * lower-triangular generalised Gauss-Newton Hessian of one horizon step, every term but
 * the jerk) and lac_stage_value (the cost alone). The macros LAC_N, LAC_NQ, LAC_NT, LAC_NP,
 * LAC_DT, LAC_MAX_ITER, LAC_MAX_LS, LAC_TOL_STEP, LAC_TOL_DEC, LAC_RTI and the bound arrays
 * lac_lbx, lac_ubx are defined before this file.
 *
 * The NLP:  min_x  sum_k J_k(q_k) + w5 sum_k ||(q_k - 3 q_{k-1} + 3 q_{k-2} - q_{k-3}) / dt^3||^2
 *           s.t.   q_min <= q_k <= q_max,
 * x = (q_1, ..., q_N), the three previous commands standing in for q_{-2..0}.
 *
 * Each iteration solves the box-constrained QP  min_d 1/2 d'Hd + g'd,  lb - x <= d <= ub - x,
 * with H the Gauss-Newton Hessian: stage blocks on the diagonal plus the jerk's constant part,
 * which couples q_k only to q_{k-1..k-3} of the same joint. Ordered stage by stage, H is a band
 * matrix of half-bandwidth 3 nq, and a banded Cholesky factorisation costs O(N nq (3 nq)^2),
 * linear in N. The QP is solved by a primal active-set method on the bounds: each working-set
 * change is one banded factorisation of H with the fixed variables' rows and columns replaced
 * by the identity; with no bound active (the usual case, the joint-limit band keeps plans away
 * from the bounds) the QP is a single factorisation and solve.
 *
 * Globalisation: Levenberg-Marquardt damping lm I added to H, and Armijo backtracking on the
 * cost (the bounds hold along the whole segment because x and x + d are both feasible). The
 * damping is at least LAC_LM_MIN and follows Nielsen's rule: it grows when a step needs
 * backtracking and shrinks with the ratio of achieved to predicted decrease. Along the
 * self-motion of long horizons the Gauss-Newton model has almost no curvature (the jerk barely
 * constrains the slow modes), and an undamped step runs far along them, past where the cost
 * turns up. The full-step candidate is evaluated with the full stage evaluation, so an accepted
 * full step costs no extra evaluation; backtracking uses the cheaper cost-only function. The
 * evaluation at the returned plan is kept: the next solve, from that plan shifted, copies the
 * stages whose inputs are bitwise the same (see lac_cache).
 * Converged: the step is below LAC_TOL_STEP, or the model's predicted decrease (with the
 * damping at its minimum) or an accepted step's achieved decrease is below LAC_TOL_DEC (1 + |f|).
 * Kind 'gn-rti' takes LAC_MAX_ITER undamped full steps without line search.
 *
 * Static work memory, no allocation, not thread-safe.
 */
#include <string.h>
#include <time.h>
#ifdef LAC_TRACE
#include <stdio.h>
#endif

/* Levenberg-Marquardt damping of the Gauss-Newton Hessian (kind 'gn'): at least LAC_LM_MIN,
 * raised by Nielsen's rule when a step falls short of its prediction or needs backtracking.
 * The floor sits near the curvature the Gauss-Newton model misses along the self-motion (the
 * exact Hessian's smallest eigenvalues there were 0.02-0.4 at N = 40, the model's 1e-3-6e-2):
 * with 1e-2 the first step of a long-horizon update overshot and backtracked, and N = 40 took
 * 5.7 iterations on average, 3.9 with 3e-2 (N = 5 to 20 unchanged or fewer). */
#ifndef LAC_LM_MIN
#define LAC_LM_MIN 3e-2
#endif
#define LAC_NV (LAC_N * LAC_NQ)

typedef struct {
  int status;          /* 0 converged, 1 converged (no descent left), 2 iteration cap, 3 error, 4 line search failed */
  int iterations;      /* SQP iterations (QP solves) */
  double pr_inf;       /* bound violation of the returned plan [rad] */
  double du_inf;       /* inf-norm of the projected gradient at the returned plan (before the last step for rti) */
  double step_inf;     /* inf-norm of the last step [rad] */
  double cost;         /* objective at the returned plan (rti: the QP model's prediction) */
  int return_code;     /* 0, or the failing stage function's return value */
  int qp_iterations;   /* active-set iterations (banded factorisations), all QPs */
  int evaluations;     /* full stage evaluations of the horizon */
  int cost_evaluations;/* cost-only evaluations of the horizon (backtracking) */
  double t_eval;       /* seconds in stage evaluations (full and cost-only) */
  double t_qp;         /* seconds in the QP (assembly, factorisations, solves) */
  double t_total;      /* seconds in lac_solve_packed */
  int stage_reuses;    /* stage evaluations copied from the previous solve (bitwise the same inputs) */
} lac_stats;

static double lac_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double) ts.tv_sec + 1e-9 * (double) ts.tv_nsec;
}

/* --- work memory -------------------------------------------------------------------- */
static const casadi_real* lac_arg[64];
static casadi_real* lac_res[64];
static casadi_int lac_iw[LAC_IW_SIZE];
static casadi_real lac_w[LAC_W_SIZE];

static double lac_x[LAC_NV], lac_xt[LAC_NV], lac_d[LAC_NV], lac_g[LAC_NV], lac_gt[LAC_NV];
static double lac_hs[LAC_N][LAC_NQ * LAC_NQ], lac_hst[LAC_N][LAC_NQ * LAC_NQ]; /* stage Hessians, column-major */
static double lac_rhs[LAC_NV], lac_dstar[LAC_NV], lac_grad_qp[LAC_NV];
static double lac_lo[LAC_NV], lac_hi[LAC_NV];
static signed char lac_ws[LAC_NV];      /* working set: 0 free, -1 at lower, +1 at upper */
static double lac_eval_time, lac_qp_time;


static const double lac_jc[4] = {1.0, -3.0, 3.0, -1.0};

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

/* What one full evaluation saw and gave per stage, before the jerk: inputs (q, target, weights)
 * and outputs (cost, gradient; the Hessians stay in the hs array the evaluation filled). */
typedef struct {
  double q[LAC_N][LAC_NQ], t[LAC_N][LAC_NT], w[10], f[LAC_N], g[LAC_N][LAC_NQ];
} lac_record;
static lac_record lac_rec, lac_rect; /* of the evaluations in (lac_g, lac_hs) and (lac_gt, lac_hst) */
/* The previous solve's evaluation at its returned plan. The next solve starts from that plan
 * shifted by one step, whose stage k is the old stage k + 1 with the same target when the
 * trajectory is sampled at the same instants: the stage function is then called with bitwise
 * the same inputs, and its outputs are copied instead (exact, not an approximation). */
static lac_record lac_cache;
static double lac_cache_h[LAC_N][LAC_NQ * LAC_NQ];
static int lac_cache_valid = 0, lac_cache_hits = 0;

/* Full evaluation at x: cost, gradient and stage Hessians, recorded in rec. Returns 0 on success. */
static int lac_eval_full(const double* x, const double* p, double* f, double* g, double hs[LAC_N][LAC_NQ * LAC_NQ],
                         lac_record* rec) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  double fk, t0 = lac_now();
  int k, j, ret = 0;
  const int same_w = lac_cache_valid && !memcmp(w, lac_cache.w, sizeof(lac_cache.w));
  *f = 0.0;
  for (k = 0; k < LAC_N && !ret; ++k) {
    const double* tk = p + 3 * LAC_NQ + k * LAC_NT;
    if (same_w && k + 1 < LAC_N && !memcmp(x + k * LAC_NQ, lac_cache.q[k + 1], sizeof(lac_cache.q[0])) &&
        !memcmp(tk, lac_cache.t[k + 1], sizeof(lac_cache.t[0]))) {
      fk = lac_cache.f[k + 1];
      memcpy(g + k * LAC_NQ, lac_cache.g[k + 1], sizeof(lac_cache.g[0]));
      memcpy(hs[k], lac_cache_h[k + 1], sizeof(lac_cache_h[0]));
      ++lac_cache_hits;
    } else {
      lac_arg[0] = x + k * LAC_NQ;
      lac_arg[1] = tk;
      lac_arg[2] = w;
      lac_arg[3] = w + 5;
      lac_res[0] = &fk;
      lac_res[1] = g + k * LAC_NQ;
      lac_res[2] = hs[k];
      ret = lac_stage_eval(lac_arg, lac_res, lac_iw, lac_w, 0);
    }
    memcpy(rec->q[k], x + k * LAC_NQ, sizeof(rec->q[0]));
    memcpy(rec->t[k], tk, sizeof(rec->t[0]));
    memcpy(rec->g[k], g + k * LAC_NQ, sizeof(rec->g[0]));
    rec->f[k] = fk;
    *f += fk;
  }
  memcpy(rec->w, w, sizeof(rec->w));
  if (!ret) *f += lac_jerk(x, p, w[4], g);
  for (j = 0; j < LAC_NV && !ret; ++j) if (!(g[j] == g[j])) ret = -1;
  if (!(*f == *f)) ret = -1;
  lac_eval_time += lac_now() - t0;
  return ret;
}

/* The full-step trial was accepted: its evaluation becomes the one at x. */
static void lac_take_trial(void) {
  memcpy(lac_g, lac_gt, sizeof(lac_g));
  memcpy(lac_hs, lac_hst, sizeof(lac_hs));
  memcpy(&lac_rec, &lac_rect, sizeof(lac_rec));
}

/* Cost only at x. Returns 0 on success. */
static int lac_eval_cost(const double* x, const double* p, double* f) {
  const double* w = p + 3 * LAC_NQ + LAC_N * LAC_NT;
  double fk, t0 = lac_now();
  int k, ret = 0;
  *f = 0.0;
  for (k = 0; k < LAC_N && !ret; ++k) {
    lac_arg[0] = x + k * LAC_NQ;
    lac_arg[1] = p + 3 * LAC_NQ + k * LAC_NT;
    lac_arg[2] = w;
    lac_res[0] = &fk;
    ret = lac_stage_value(lac_arg, lac_res, lac_iw, lac_w, 0);
    *f += fk;
  }
  if (!ret) *f += lac_jerk(x, p, w[4], 0);
  if (!(*f == *f)) ret = -1;
  lac_eval_time += lac_now() - t0;
  return ret;
}

/* --- block-banded linear algebra ------------------------------------------------------
 * H is stored by blocks: lac_HB[k][l] is the nq x nq block (k, k - l), l = 0..3, stored by
 * columns (M[c][r] is row r, column c). Every inner loop then runs down a contiguous column
 * with a fixed trip count (an axpy), which the compiler vectorises without reordering sums. */
typedef double lac_blk[LAC_NQ][LAC_NQ];
static lac_blk lac_HB[LAC_N][4], lac_LB[LAC_N][4];

/* The blocks of H: stage blocks, the jerk's 2 w5 D'D, a small diagonal shift, and the
 * Levenberg-Marquardt damping lm on the diagonal. */
static void lac_assemble(double hs[LAC_N][LAC_NQ * LAC_NQ], double w5, double lm) {
  const double s2 = 2.0 * w5 / (LAC_DT * LAC_DT * LAC_DT * LAC_DT * LAC_DT * LAC_DT);
  double dmax = 0.0, shift;
  int k, i, j, a, b;
  memset(lac_HB, 0, sizeof(lac_HB));
  for (k = 0; k < LAC_N; ++k)
    for (j = 0; j < LAC_NQ; ++j)
      for (i = j; i < LAC_NQ; ++i) lac_HB[k][0][j][i] = lac_HB[k][0][i][j] = hs[k][j * LAC_NQ + i];
  /* jerk: residual k (1..N) touches q_{k-a}, q_{k-b} (a <= b) of the same joint */
  if (w5 != 0.0)
    for (k = 1; k <= LAC_N; ++k)
      for (a = 0; a < 4; ++a)
        for (b = a; b < 4; ++b) {
          if (k - b < 1) continue;
          for (j = 0; j < LAC_NQ; ++j) lac_HB[k - a - 1][b - a][j][j] += s2 * lac_jc[a] * lac_jc[b];
        }
  for (k = 0; k < LAC_N; ++k)
    for (i = 0; i < LAC_NQ; ++i) if (lac_HB[k][0][i][i] > dmax) dmax = lac_HB[k][0][i][i];
  /* keeps the factorisation defined when a weight is 0 and a direction carries no curvature */
  shift = 1e-10 * dmax + 1e-12 + lm;
  for (k = 0; k < LAC_N; ++k)
    for (i = 0; i < LAC_NQ; ++i) lac_HB[k][0][i][i] += shift;
}

/* The output of each block kernel never overlaps its inputs: restrict lets gcc vectorise the
 * columns (without it the fully unrolled loops stay scalar). */

/* y += M v (M by columns) */
static void lac_gemv(lac_blk M, const double* restrict v, double* restrict y) {
  int c, r;
  for (c = 0; c < LAC_NQ; ++c)
    for (r = 0; r < LAC_NQ; ++r) y[r] += M[c][r] * v[c];
}

/* y += M' v */
static void lac_gemv_t(lac_blk M, const double* restrict v, double* restrict y) {
  int c, r;
  for (c = 0; c < LAC_NQ; ++c) {
    double s = 0.0;
    for (r = 0; r < LAC_NQ; ++r) s += M[c][r] * v[r];
    y[c] += s;
  }
}

/* y = H v */
static void lac_block_mv(const double* v, double* y) {
  int k, l;
  memset(y, 0, LAC_NV * sizeof(double));
  for (k = 0; k < LAC_N; ++k) {
    for (l = 0; l <= 3 && l <= k; ++l) lac_gemv(lac_HB[k][l], v + (k - l) * LAC_NQ, y + k * LAC_NQ);
    for (l = 1; l <= 3 && k + l < LAC_N; ++l) lac_gemv_t(lac_HB[k + l][l], v + (k + l) * LAC_NQ, y + k * LAC_NQ);
  }
}

/* C -= A B' */
static void lac_sub_abt(double C[restrict LAC_NQ][LAC_NQ], lac_blk A, lac_blk B) {
  int j, p, r;
  for (j = 0; j < LAC_NQ; ++j)
    for (p = 0; p < LAC_NQ; ++p) {
      const double b = B[p][j];
      for (r = 0; r < LAC_NQ; ++r) C[j][r] -= A[p][r] * b;
    }
}

/* X <- X L^-T for lower-triangular L: column j of the result is
 * (X(:, j) - sum_{p<j} Z(:, p) L(j, p)) / L(j, j) */
static void lac_trsm_rt(double X[restrict LAC_NQ][LAC_NQ], double L[restrict LAC_NQ][LAC_NQ]) {
  int j, p, r;
  for (j = 0; j < LAC_NQ; ++j) {
    const double inv = 1.0 / L[j][j];
    for (p = 0; p < j; ++p) {
      const double b = L[p][j];
      for (r = 0; r < LAC_NQ; ++r) X[j][r] -= X[p][r] * b;
    }
    for (r = 0; r < LAC_NQ; ++r) X[j][r] *= inv;
  }
}

/* In-place lower Cholesky factor (left-looking, by columns); 1 if not positive definite. */
static int lac_potrf(lac_blk A) {
  int j, p, r;
  for (j = 0; j < LAC_NQ; ++j) {
    double d, inv;
    for (p = 0; p < j; ++p) {
      const double b = A[p][j];
      for (r = j; r < LAC_NQ; ++r) A[j][r] -= A[p][r] * b;
    }
    d = A[j][j];
    if (!(d > 0.0)) return 1;
    d = sqrt(d);
    inv = 1.0 / d;
    A[j][j] = d;
    for (r = j + 1; r < LAC_NQ; ++r) A[j][r] *= inv;
    for (r = 0; r < j; ++r) A[j][r] = 0.0;
  }
  return 0;
}

/* Solve the equality-constrained QP of the working set: the free variables minimise the model
 * with the fixed ones held at dcur. Writes the solution to dstar. Returns 0, or 1 if the
 * reduced Hessian is not positive definite. */
static int lac_eqp(const double* g, const double* dcur, double* dstar, int n_fixed) {
  int i, j, k, l, m;
  memcpy(lac_LB, lac_HB, sizeof(lac_LB));
  if (!n_fixed) {
    for (i = 0; i < LAC_NV; ++i) lac_rhs[i] = -g[i];
  } else {
    /* rhs = -g - H d_fixed on the free rows; fixed rows and columns become the identity */
    for (i = 0; i < LAC_NV; ++i) lac_dstar[i] = lac_ws[i] ? dcur[i] : 0.0;
    lac_block_mv(lac_dstar, lac_grad_qp);
    for (i = 0; i < LAC_NV; ++i) lac_rhs[i] = lac_ws[i] ? dcur[i] : -g[i] - lac_grad_qp[i];
    for (k = 0; k < LAC_N; ++k)
      for (j = 0; j < LAC_NQ; ++j) {
        if (!lac_ws[k * LAC_NQ + j]) continue;
        for (l = 0; l <= 3; ++l) {
          if (l <= k) for (m = 0; m < LAC_NQ; ++m) lac_LB[k][l][m][j] = 0.0;         /* row j of (k, k-l) */
          if (k + l < LAC_N) for (m = 0; m < LAC_NQ; ++m) lac_LB[k + l][l][j][m] = 0.0; /* column j of (k+l, k) */
        }
        lac_LB[k][0][j][j] = 1.0;
      }
  }
  /* block Cholesky: L(k, k-l) = (H(k, k-l) - sum_{m>l} L(k, k-m) L(k-l, k-m)') L(k-l, k-l)^-T */
  for (k = 0; k < LAC_N; ++k) {
    int lmax = k < 3 ? k : 3;
    for (l = lmax; l >= 1; --l) {
      for (m = l + 1; m <= lmax; ++m) lac_sub_abt(lac_LB[k][l], lac_LB[k][m], lac_LB[k - l][m - l]);
      lac_trsm_rt(lac_LB[k][l], lac_LB[k - l][0]);
    }
    for (m = 1; m <= lmax; ++m) lac_sub_abt(lac_LB[k][0], lac_LB[k][m], lac_LB[k][m]);
    if (lac_potrf(lac_LB[k][0])) return 1;
  }
  /* L y = rhs, then L' dstar = y */
  for (i = 0; i < LAC_NV; ++i) lac_grad_qp[i] = 0.0;
  for (k = 0; k < LAC_N; ++k) {
    double* y = dstar + k * LAC_NQ;
    double acc[LAC_NQ];
    memset(acc, 0, sizeof(acc));
    for (l = 1; l <= 3 && l <= k; ++l) lac_gemv(lac_LB[k][l], dstar + (k - l) * LAC_NQ, acc);
    for (i = 0; i < LAC_NQ; ++i) y[i] = lac_rhs[k * LAC_NQ + i] - acc[i];
    for (j = 0; j < LAC_NQ; ++j) {
      y[j] /= lac_LB[k][0][j][j];
      for (i = j + 1; i < LAC_NQ; ++i) y[i] -= lac_LB[k][0][j][i] * y[j];
    }
  }
  for (k = LAC_N - 1; k >= 0; --k) {
    double* x = dstar + k * LAC_NQ;
    double acc[LAC_NQ];
    memset(acc, 0, sizeof(acc));
    for (l = 1; l <= 3 && k + l < LAC_N; ++l) lac_gemv_t(lac_LB[k + l][l], dstar + (k + l) * LAC_NQ, acc);
    for (i = 0; i < LAC_NQ; ++i) x[i] -= acc[i];
    for (i = LAC_NQ - 1; i >= 0; --i) {
      double s = x[i];
      for (j = i + 1; j < LAC_NQ; ++j) s -= lac_LB[k][0][i][j] * x[j];
      x[i] = s / lac_LB[k][0][i][i];
    }
  }
  return 0;
}

/* Box-constrained QP  min 1/2 d'Hd + g'd,  lo <= d <= hi  (lo <= 0 <= hi), by a primal active-set
 * method from d = 0. Returns 0 optimal, 1 iteration cap (d feasible, model decreased), 2 failure.
 * lam receives the bound multipliers in CasADi's convention (< 0 lower bound, > 0 upper). */
static int lac_qp(const double* g, double* d, double* lam, int* iters) {
  const int max_as = 4 * LAC_NV + 10;
  int i, it, n_fixed = 0;
  for (i = 0; i < LAC_NV; ++i) {
    d[i] = 0.0;
    lac_ws[i] = 0;
    if (lac_lo[i] >= 0.0 && g[i] > 0.0) lac_ws[i] = -1;      /* at the lower bound, pushed into it */
    else if (lac_hi[i] <= 0.0 && g[i] < 0.0) lac_ws[i] = 1;  /* at the upper bound */
    n_fixed += lac_ws[i] != 0;
  }
  for (it = 0; it < max_as; ++it) {
    double alpha = 1.0;
    int block = -1, worst = -1;
    double worst_mu = 0.0;
    ++*iters;
    if (lac_eqp(g, d, lac_dstar, n_fixed)) return 2;
    for (i = 0; i < LAC_NV; ++i) {
      double pi;
      if (lac_ws[i]) continue;
      pi = lac_dstar[i] - d[i];
      if (pi < 0.0 && lac_dstar[i] < lac_lo[i]) {
        double a = (lac_lo[i] - d[i]) / pi;
        if (a < alpha) { alpha = a; block = i; }
      } else if (pi > 0.0 && lac_dstar[i] > lac_hi[i]) {
        double a = (lac_hi[i] - d[i]) / pi;
        if (a < alpha) { alpha = a; block = i; }
      }
    }
    if (alpha < 0.0) alpha = 0.0;
    for (i = 0; i < LAC_NV; ++i) if (!lac_ws[i]) d[i] += alpha * (lac_dstar[i] - d[i]);
    if (block >= 0) {
      lac_ws[block] = lac_dstar[block] < lac_lo[block] ? -1 : 1;
      d[block] = lac_ws[block] < 0 ? lac_lo[block] : lac_hi[block];
      ++n_fixed;
      continue;
    }
    if (!n_fixed) { /* unconstrained minimiser, feasible: optimal */
      for (i = 0; i < LAC_NV; ++i) lam[i] = 0.0;
      return 0;
    }
    /* optimal for this working set: release the bound with the most negative multiplier */
    lac_block_mv(d, lac_grad_qp);
    for (i = 0; i < LAC_NV; ++i) {
      double mu;
      lac_grad_qp[i] += g[i];
      if (!lac_ws[i]) continue;
      mu = lac_ws[i] < 0 ? lac_grad_qp[i] : -lac_grad_qp[i];
      if (mu < worst_mu) { worst_mu = mu; worst = i; }
    }
    if (worst < 0 || worst_mu > -1e-12 * (1.0 + fabs(lac_grad_qp[worst]))) {
      for (i = 0; i < LAC_NV; ++i) lam[i] = lac_ws[i] ? -lac_grad_qp[i] : 0.0;
      return 0;
    }
    lac_ws[worst] = 0;
    --n_fixed;
  }
  for (i = 0; i < LAC_NV; ++i) lam[i] = 0.0;
  return 1;
}

static double lac_projected_gradient(const double* x, const double* g) {
  double m = 0.0;
  int i;
  for (i = 0; i < LAC_NV; ++i) {
    double gi = g[i];
    if (x[i] <= lac_lbx[i % LAC_NQ] && gi > 0.0) gi = 0.0;
    if (x[i] >= lac_ubx[i % LAC_NQ] && gi < 0.0) gi = 0.0;
    if (fabs(gi) > m) m = fabs(gi);
  }
  return m;
}

/* Where lac_solve_packed writes the position errors of every plan it returns (NULL: nowhere). */
static double* lac_err_out = 0;
int lac_position_errors(const double* x, const double* p, double* err);

int lac_solve_packed(const double* x0, const double* p, const double* lam_x0,
                     double* x_out, double* lam_x, lac_stats* stats) {
  static double lam[LAC_NV];
  double t_start = lac_now(), f = 0.0, ft = 0.0, step_inf = 0.0, du = 0.0, cost, nu = 2.0;
  double lm = LAC_RTI ? 0.0 : LAC_LM_MIN; /* one rti step is the plain Gauss-Newton step */
  const double w5 = p[3 * LAC_NQ + LAC_N * LAC_NT + 4];
  int i, k, it = 0, status = 2, ret, qp_iters = 0, n_eval = 0, n_cost = 0, evaluated = 0;
  (void) lam_x0;
  lac_eval_time = lac_qp_time = 0.0;
  for (i = 0; i < LAC_NV; ++i) {
    double lo = lac_lbx[i % LAC_NQ], hi = lac_ubx[i % LAC_NQ], v = x0[i];
    lac_x[i] = v < lo ? lo : (v > hi ? hi : v);
    lam[i] = 0.0;
  }
  lac_cache_hits = 0;
  ret = lac_eval_full(lac_x, p, &f, lac_g, lac_hs, &lac_rec);
  ++n_eval;
  if (ret) status = 3;
  cost = f;
  evaluated = !ret; /* lac_rec, lac_g and lac_hs hold the evaluation at lac_x */
  while (!ret && it < LAC_MAX_ITER) {
    double slope = 0.0, model = 0.0, alpha = 1.0, dd = 0.0, tq = lac_now();
    int qs, accepted = 0, ls, final;
    for (i = 0; i < LAC_NV; ++i) {
      lac_lo[i] = lac_lbx[i % LAC_NQ] - lac_x[i];
      lac_hi[i] = lac_ubx[i % LAC_NQ] - lac_x[i];
    }
    lac_assemble(lac_hs, w5, lm);
    qs = lac_qp(lac_g, lac_d, lam, &qp_iters);
    lac_qp_time += lac_now() - tq;
    du = lac_projected_gradient(lac_x, lac_g);
    if (qs == 2) { status = 3; ret = -2; break; }
    ++it;
    step_inf = 0.0;
    for (i = 0; i < LAC_NV; ++i) {
      if (fabs(lac_d[i]) > step_inf) step_inf = fabs(lac_d[i]);
      slope += lac_g[i] * lac_d[i];
      dd += lac_d[i] * lac_d[i];
    }
    lac_block_mv(lac_d, lac_grad_qp);
    for (i = 0; i < LAC_NV; ++i) model += 0.5 * lac_d[i] * lac_grad_qp[i];
    /* predicted change of the cost by the Gauss-Newton model (the damping is not the cost's), <= 0 */
    model += slope - 0.5 * lm * dd;
#if LAC_RTI
    for (i = 0; i < LAC_NV; ++i) {
      double lo = lac_lbx[i % LAC_NQ], hi = lac_ubx[i % LAC_NQ], v = lac_x[i] + lac_d[i];
      lac_x[i] = v < lo ? lo : (v > hi ? hi : v);
    }
    cost = f + model;
    status = 0;
    evaluated = 0;
    if (it < LAC_MAX_ITER) {
      ret = lac_eval_full(lac_x, p, &f, lac_g, lac_hs, &lac_rec);
      ++n_eval;
      cost = f;
      if (ret) status = 3;
      evaluated = !ret;
    }
    continue;
#else
    if (step_inf <= LAC_TOL_STEP || -model <= LAC_TOL_DEC * (1.0 + fabs(f))) {
      /* Converged only by the undamped model: a damped step can be short far from a minimum. */
      if (lm > LAC_LM_MIN) { lm = LAC_LM_MIN; continue; }
      status = step_inf <= LAC_TOL_STEP ? 0 : 1;
      break;
    }
    /* A last step: its predicted decrease is below LAC_TOL_FINAL (1 + |f|), so once it is
     * accepted the solve stops. */
    final = lm <= LAC_LM_MIN && -model <= LAC_TOL_FINAL * (1.0 + fabs(f));
    for (ls = 0; ls <= LAC_MAX_LS; ++ls) {
      for (i = 0; i < LAC_NV; ++i) {
        double lo = lac_lbx[i % LAC_NQ], hi = lac_ubx[i % LAC_NQ], v = lac_x[i] + alpha * lac_d[i];
        lac_xt[i] = v < lo ? lo : (v > hi ? hi : v);
      }
      if (ls == 0) {
        ret = lac_eval_full(lac_xt, p, &ft, lac_gt, lac_hst, &lac_rect);
        ++n_eval;
      } else {
        ret = lac_eval_cost(lac_xt, p, &ft);
        ++n_cost;
      }
      if (ret) { ret = 0; alpha *= 0.5; continue; } /* a failed evaluation counts as no decrease */
      if (ft <= f + 1e-4 * alpha * slope) { accepted = 1; break; }
      alpha *= 0.5;
    }
#ifdef LAC_TRACE
    fprintf(stderr, "it %d f %.10g model %.3e actual %.3e ls %d lm %.2e step %.3e du %.3e qp %d\n", it, f, model,
            ft - f, ls, lm, step_inf, du, qp_iters);
#endif
    if (!accepted) { status = 4; break; }
    /* Damping: the Gauss-Newton model fits where the full step delivered most of its predicted
     * decrease; a backtracked or poorly predicted step raises the damping, so the next direction
     * turns from the flat directions (where the model has almost no curvature) to the gradient. */
    if (ls > 0) {
      lm = lm < LAC_LM_MIN ? LAC_LM_MIN : nu * lm;
      nu *= 2.0;
    } else { /* Nielsen's update from the gain ratio rho of the full step */
      double rho = (ft - f) / model, c = 2.0 * rho - 1.0, fac = 1.0 - c * c * c;
      lm *= fac > 1.0 / 3.0 ? fac : 1.0 / 3.0;
      if (lm < LAC_LM_MIN) lm = LAC_LM_MIN;
      nu = 2.0;
    }
    memcpy(lac_x, lac_xt, sizeof(lac_x));
    evaluated = 0;
    if (final && ls == 0) {
      /* stop without the QP that would confirm it; the full evaluation still serves the next solve */
      f = cost = ft;
      status = 0;
      lac_take_trial();
      evaluated = 1;
      break;
    }
    /* The step delivered (almost) nothing: the cost is converged even where the model is not. */
    if (f - ft <= LAC_TOL_DEC * (1.0 + fabs(f))) {
      f = cost = ft;
      status = 1;
      if (ls == 0) { /* the trial's evaluation is the one at the returned plan */
        lac_take_trial();
        evaluated = 1;
      }
      break;
    }
    if (ls == 0) {
      f = ft;
      lac_take_trial();
    } else {
      ret = lac_eval_full(lac_x, p, &f, lac_g, lac_hs, &lac_rec);
      ++n_eval;
      if (ret) { status = 3; break; }
    }
    evaluated = 1;
    cost = f;
    if (it >= LAC_MAX_ITER) status = 2;
#endif
  }
  memcpy(x_out, lac_x, sizeof(lac_x));
  if (lam_x) memcpy(lam_x, lam, sizeof(lam));
  if (lac_err_out && lac_position_errors(lac_x, p, lac_err_out))
    for (i = 0; i < LAC_N * (LAC_NT / 12); ++i) lac_err_out[i] = NAN;
  /* keep the evaluation at the returned plan for the next solve (see lac_cache) */
  lac_cache_valid = evaluated && !ret && status != 3;
  if (lac_cache_valid) {
    memcpy(&lac_cache, &lac_rec, sizeof(lac_cache));
    memcpy(lac_cache_h, lac_hs, sizeof(lac_cache_h));
  }
  for (i = 0; i < LAC_NV; ++i) if (!(x_out[i] == x_out[i])) status = 3;
  if (stats) {
    double pr = 0.0;
    for (k = 0; k < LAC_NV; ++k) {
      double v = lac_lbx[k % LAC_NQ] - x_out[k], u = x_out[k] - lac_ubx[k % LAC_NQ];
      if (v > pr) pr = v;
      if (u > pr) pr = u;
    }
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
    stats->t_eval = lac_eval_time;
    stats->t_qp = lac_qp_time;
    stats->t_total = lac_now() - t_start;
    stats->stage_reuses = lac_cache_hits;
  }
  return LAC_RTI ? status == 3 : status > 1;
}

void lac_set_position_error_output(double* err) { lac_err_out = err; }

int lac_position_errors(const double* x, const double* p, double* err) {
  double pos[LAC_NT / 4];
  int k, a, ret;
  for (k = 0; k < LAC_N; ++k) {
    lac_arg[0] = x + k * LAC_NQ;
    lac_res[0] = pos;
    ret = lac_flange_positions(lac_arg, lac_res, lac_iw, lac_w, 0);
    if (ret) return ret;
    for (a = 0; a < LAC_NT / 12; ++a) {
      const double* t = p + 3 * LAC_NQ + k * LAC_NT + 12 * a;
      double dx = t[0] - pos[3 * a], dy = t[1] - pos[3 * a + 1], dz = t[2] - pos[3 * a + 2];
      err[k * (LAC_NT / 12) + a] = sqrt(dx * dx + dy * dy + dz * dz);
    }
  }
  return 0;
}

int lac_plan(const double* q_commanded, const double* targets, const double* weights,
             const double* q_init, double* q_traj, lac_stats* stats) {
  static double p[LAC_NP], x0[LAC_NV];
  int k;
  for (k = 0; k < 3 * LAC_NQ; ++k) p[k] = q_commanded[k];
  for (k = 0; k < LAC_N * LAC_NT; ++k) p[3 * LAC_NQ + k] = targets[k];
  for (k = 0; k < 5; ++k) {
    double wk = weights[k] > 0 ? weights[k] : 0;
    p[3 * LAC_NQ + LAC_N * LAC_NT + k] = wk;
    p[3 * LAC_NQ + LAC_N * LAC_NT + 5 + k] = sqrt(wk);
  }
  for (k = 0; k < LAC_NV; ++k) x0[k] = q_init ? q_init[k] : q_commanded[2 * LAC_NQ + k % LAC_NQ];
  return lac_solve_packed(x0, p, 0, q_traj, 0, stats);
}
