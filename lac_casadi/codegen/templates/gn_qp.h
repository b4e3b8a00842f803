/* Banded box-and-rate-constrained QP of lac_casadi's Gauss-Newton SQP (kinds 'gn' and 'gn-rti').
 *
 *   min_d  1/2 d'Hd + g'd,   d = (d_0, ..., d_{N-1}), d_k in R^NQ
 *   s.t.   lo <= d <= hi,
 *          vlo_k <= d_k - d_{k-1} <= vhi_k   (k = 1..N-1, elementwise; the rows of k = 0 are unused)
 *
 * H is symmetric positive definite and block-banded (block (k, m) = 0 for |k - m| > 3), given by
 * its lower blocks HB[k][l] = H(k, k - l), l = 0..3, stored by columns (B[c][r]: row r, column c).
 * The sizes LAC_N and LAC_NQ are macros defined before this file is included.
 *
 * Method: the dual active-set method of Goldfarb and Idnani (Math. Programming 27, 1983), in
 * range-space form on the banded Cholesky factor H = L L'. It starts at the unconstrained
 * minimiser -H^-1 g and adds the most violated constraint at each step, keeping every iterate
 * optimal for its active set; the dual objective rises at every step, so the working set never
 * returns to an earlier one (no cycling, and no anti-cycling rule to need). H is factorised once
 * per QP (and the inverses of its diagonal blocks kept): adding a constraint costs one forward solve
 * with L (of the constraint's normal, which is sparse), one backward solve, and O(NV m) work on U, an orthonormal basis of L^-1 N for the
 * m active normals N, kept with the triangular R of L^-1 N = U R (Gram-Schmidt with one
 * reorthogonalisation when needed, Givens rotations when a constraint is dropped). With no
 * constraint violated at the unconstrained minimiser, the QP costs one factorisation and one solve.
 * Linearly dependent constraints (a bound and a rate limit on the same joint chain) are the
 * method's partial steps: the dependent candidate moves only the multipliers until an active
 * constraint can leave; when none can, the QP is infeasible.
 *
 * From a guess of the active set, the guessed rows that fix a variable (its box row, or its rate
 * row from a fixed predecessor) are first eliminated: the reduced start (lac_qp_fix), whose
 * multipliers for those rows come from stationarity and are checked for their sign (see
 * lac_qp_solve_warm).
 *
 * Tolerances are relative: a constraint is violated when it is off by more than LAC_QP_TOL_FEAS
 * times (1 + |its bound|), and a candidate's normal is dependent on the active ones when its
 * component outside their span is below LAC_QP_TOL_DEP times its norm (both in the metric of H).
 *
 * Multipliers in CasADi's convention: H d + g + lam_box + D' lam_vel = 0, lam > 0 where an upper
 * side is active, < 0 where a lower side is, 0 where inactive; (D d)_k = d_k - d_{k-1}.
 *
 * All memory is in the caller's lac_qp_work: nothing static, safe to run concurrently on separate
 * work structs.
 */
#ifndef LAC_GN_QP_H
#define LAC_GN_QP_H

#include <math.h>
#include <string.h>
#include <time.h>

#ifndef LAC_NV
#define LAC_NV (LAC_N * LAC_NQ)
#endif
#define LAC_NC (2 * LAC_NV) /* constraint rows: NV box rows, then NV rate rows (the first NQ unused) */
#ifndef LAC_QP_TOL_FEAS
#define LAC_QP_TOL_FEAS 1e-11
#endif
#ifndef LAC_QP_REORTH
#define LAC_QP_REORTH 0.5
#endif
#ifndef LAC_QP_TOL_DEP
#define LAC_QP_TOL_DEP 1e-10
#endif
/* 1: a solve from a guess first tries the reduced start (lac_qp_fix); 0: it starts on H (the
 * baseline of benchmarks/reduced_start.py). */
#ifndef LAC_QP_FIX
#define LAC_QP_FIX 1
#endif

enum {
  LAC_QP_OPTIMAL = 0,
  LAC_QP_CAP = 1,
  LAC_QP_NOT_PD = 2,
  LAC_QP_INFEASIBLE = 3,
  LAC_QP_NONFINITE = 4,
  LAC_QP_DEADLINE = 5
};

/* CLOCK_MONOTONIC in seconds: the clock of the QP's deadline (and of the SQP's timings). */
static double lac_clock(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double) ts.tv_sec + 1e-9 * (double) ts.tv_nsec;
}

typedef double lac_blk[LAC_NQ][LAC_NQ]; /* M[c][r]: row r, column c */

typedef struct {
  int status;         /* LAC_QP_* */
  int iterations;     /* working-set changes (additions, drops and dual-only steps) */
  int factorizations; /* banded Cholesky factorisations of H (1 unless H is not positive definite) */
  int n_active;       /* active constraints at the returned point */
  int fixed;          /* of them, rows of the guess that fixed their variable (the reduced start; 0: not taken) */
} lac_qp_info;

typedef struct {
  lac_blk L[LAC_N][4];       /* the banded Cholesky factor of H, blocks as HB */
  lac_blk Linv[LAC_N];       /* the inverses of its diagonal blocks (lower triangular, by columns) */
  lac_blk LT[LAC_N][4];      /* the transposes: LT[k][l] = L(k + l, k)', LT[k][0] = L(k, k)^-T (backward solves) */
  double U[LAC_NV][LAC_NV];  /* U[i]: column i of the orthonormal basis of L^-1 N */
  double R[LAC_NV][LAC_NV];  /* R[j][i]: row i, column j of the triangular factor */
  int act[LAC_NV];           /* the active constraints' rows (0..LAC_NC-1), in the order of U and R */
  signed char side[LAC_NV];  /* +1 upper side active, -1 lower */
  signed char state[LAC_NC]; /* per constraint row: 0 inactive, else its active side */
  double u[LAC_NV];          /* the active constraints' multipliers (>= 0) */
  double x[LAC_NV], z[LAC_NV], v[LAC_NV], w[LAC_NV], r[LAC_NV], rv[LAC_NV], y0[LAC_NV];
  /* the reduced start (lac_qp_fix): H and g with the fixed variables' rows and columns replaced by
   * those of the identity, the fixed values and the row fixing each variable (-1: free) */
  lac_blk HF[LAC_N][4];
  double gf[LAC_NV], cf[LAC_NV], lf[LAC_NV];
  int fixrow[LAC_NV];
  signed char fixed[LAC_NV];  /* 1: the variable is fixed by the reduced start (its normal entries are dropped) */
  signed char fac_fixed[LAC_NV]; /* the fixed variables of the factor in L (valid while fac_valid) */
  int fac_valid;                 /* L, Linv and LT hold a factor of this solve's H or HF */
  signed char gstate[LAC_NC]; /* the guess: per row its side, 0 not guessed */
  int rest[LAC_NV];           /* the guess's rows the dual method adds (those that fix nothing) */
  signed char rest_side[LAC_NV];
} lac_qp_work;

/* --- block kernels --------------------------------------------------------------------
 * The output of each kernel never overlaps its inputs: restrict lets gcc vectorise the columns. */

/* y += M v */
static void lac_gemv(const lac_blk M, const double* restrict v, double* restrict y) {
  int c, r;
  for (c = 0; c < LAC_NQ; ++c)
    for (r = 0; r < LAC_NQ; ++r) y[r] += M[c][r] * v[c];
}

/* y += M' v */
static void lac_gemv_t(const lac_blk M, const double* restrict v, double* restrict y) {
  int c, r;
  for (c = 0; c < LAC_NQ; ++c) {
    double s = 0.0;
    for (r = 0; r < LAC_NQ; ++r) s += M[c][r] * v[r];
    y[c] += s;
  }
}

/* y = H v for the block-banded H of blocks HB */
static void lac_band_mv(const lac_blk HB[LAC_N][4], const double* v, double* y) {
  int k, l;
  memset(y, 0, LAC_NV * sizeof(double));
  for (k = 0; k < LAC_N; ++k) {
    for (l = 0; l <= 3 && l <= k; ++l) lac_gemv(HB[k][l], v + (k - l) * LAC_NQ, y + k * LAC_NQ);
    for (l = 1; l <= 3 && k + l < LAC_N; ++l) lac_gemv_t(HB[k + l][l], v + (k + l) * LAC_NQ, y + k * LAC_NQ);
  }
}

/* C -= A B' */
static void lac_sub_abt(double C[restrict LAC_NQ][LAC_NQ], const lac_blk A, const lac_blk B) {
  int j, p, r;
  for (j = 0; j < LAC_NQ; ++j)
    for (p = 0; p < LAC_NQ; ++p) {
      const double b = B[p][j];
      for (r = 0; r < LAC_NQ; ++r) C[j][r] -= A[p][r] * b;
    }
}

/* X <- X L^-T for lower-triangular L */
static void lac_trsm_rt(double X[restrict LAC_NQ][LAC_NQ], const double L[restrict LAC_NQ][LAC_NQ]) {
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

/* In-place lower Cholesky factor of one block (left-looking, by columns); 1 if not positive definite. */
static int lac_potrf(lac_blk A) {
  int j, p, r;
  for (j = 0; j < LAC_NQ; ++j) {
    double d, inv;
    for (p = 0; p < j; ++p) {
      const double b = A[p][j];
      for (r = j; r < LAC_NQ; ++r) A[j][r] -= A[p][r] * b;
    }
    d = A[j][j];
    if (!(d > 0.0) || !isfinite(d)) return 1;
    d = sqrt(d);
    inv = 1.0 / d;
    A[j][j] = d;
    for (r = j + 1; r < LAC_NQ; ++r) A[j][r] *= inv;
    for (r = 0; r < j; ++r) A[j][r] = 0.0;
  }
  return 0;
}

/* L = the banded Cholesky factor of the H of blocks HB; 1 if H is not positive definite.
 * L(k, k-l) = (H(k, k-l) - sum_{m>l} L(k, k-m) L(k-l, k-m)') L(k-l, k-l)^-T
 * The blocks of stage k depend on the rows of H up to stage k only: from k0 > 0, the blocks of the
 * stages before k0 are kept (a factor of an H whose rows before stage k0 are the same). */
static int lac_band_factor(lac_blk L[LAC_N][4], const lac_blk HB[LAC_N][4], int k0) {
  int k, l, m;
  memcpy(L + k0, HB + k0, sizeof(lac_blk) * (size_t) (LAC_N - k0) * 4);
  for (k = k0; k < LAC_N; ++k) {
    const int lmax = k < 3 ? k : 3;
    for (l = lmax; l >= 1; --l) {
      for (m = l + 1; m <= lmax; ++m) lac_sub_abt(L[k][l], L[k][m], L[k - l][m - l]);
      lac_trsm_rt(L[k][l], L[k - l][0]);
    }
    for (m = 1; m <= lmax; ++m) lac_sub_abt(L[k][0], L[k][m], L[k][m]);
    if (lac_potrf(L[k][0])) return 1;
  }
  return 0;
}

/* Linv[k] = L(k, k)^-1. The triangular solves inside the band then become block products,
 * which run in parallel lanes instead of one long chain of dependent divisions. */
static void lac_band_invert_diagonal(const lac_blk L[LAC_N][4], lac_blk Linv[LAC_N], int k0) {
  int k, i, j, l;
  for (k = k0; k < LAC_N; ++k) {
    const lac_blk* D = &L[k][0];
    memset(Linv[k], 0, sizeof(lac_blk));
    for (j = 0; j < LAC_NQ; ++j) { /* column j of the inverse: L x = e_j by forward substitution */
      Linv[k][j][j] = 1.0 / (*D)[j][j];
      for (i = j + 1; i < LAC_NQ; ++i) {
        double sum = 0.0;
        for (l = j; l < i; ++l) sum += (*D)[l][i] * Linv[k][j][l];
        Linv[k][j][i] = -sum / (*D)[i][i];
      }
    }
  }
}

/* y <- L^-1 y in place, for a y that is zero before stage k0 (the result is too). */
static void lac_band_fwd(const lac_blk L[LAC_N][4], const lac_blk Linv[LAC_N], double* y, int k0) {
  int k, l, i;
  for (k = k0; k < LAC_N; ++k) {
    double* yk = y + k * LAC_NQ;
    double acc[LAC_NQ];
    memset(acc, 0, sizeof(acc));
    for (l = 1; l <= 3 && k - l >= k0; ++l) lac_gemv(L[k][l], y + (k - l) * LAC_NQ, acc);
    for (i = 0; i < LAC_NQ; ++i) acc[i] = yk[i] - acc[i];
    memset(yk, 0, LAC_NQ * sizeof(double));
    lac_gemv(Linv[k], acc, yk);
  }
}

/* LT: the blocks the backward solve needs, transposed, so that it runs on column updates (which
 * vectorise) rather than on dot products (which the compiler may not reorder). */
static void lac_band_transpose(const lac_blk L[LAC_N][4], const lac_blk Linv[LAC_N], lac_blk LT[LAC_N][4], int k0) {
  int k, l, r, c;
  for (k = k0 > 3 ? k0 - 3 : 0; k < LAC_N; ++k) { /* LT[k][l] holds a block of stage k + l */
    for (c = 0; c < LAC_NQ; ++c)
      for (r = 0; r < LAC_NQ; ++r) LT[k][0][c][r] = Linv[k][r][c];
    for (l = 1; l <= 3 && k + l < LAC_N; ++l)
      for (c = 0; c < LAC_NQ; ++c)
        for (r = 0; r < LAC_NQ; ++r) LT[k][l][c][r] = L[k + l][l][r][c];
  }
}

/* x <- L^-T x in place, from the transposed blocks LT. */
static void lac_band_bwd(const lac_blk LT[LAC_N][4], double* x) {
  int k, l, i;
  for (k = LAC_N - 1; k >= 0; --k) {
    double* xk = x + k * LAC_NQ;
    double acc[LAC_NQ];
    memset(acc, 0, sizeof(acc));
    for (l = 1; l <= 3 && k + l < LAC_N; ++l) lac_gemv(LT[k][l], x + (k + l) * LAC_NQ, acc);
    for (i = 0; i < LAC_NQ; ++i) acc[i] = xk[i] - acc[i];
    memset(xk, 0, LAC_NQ * sizeof(double));
    lac_gemv(LT[k][0], acc, xk);
  }
}

/* --- constraint rows ------------------------------------------------------------------
 * Row c < NV is the box row of d_c; row c >= NV is the rate row r = c - NV, d_r - d_{r - NQ}
 * (stage r / NQ >= 1). a_c is the row's coefficient vector. */

static double lac_row_value(const double* x, int c) {
  return c < LAC_NV ? x[c] : x[c - LAC_NV] - x[c - LAC_NV - LAC_NQ];
}

/* v = L^-1 n for the signed normal n of row c's side; returns the first stage v is nonzero in. */
static int lac_row_solve(const lac_qp_work* wk, int c, int side, double* v) {
  const double s = side < 0 ? 1.0 : -1.0;
  int k0;
  memset(v, 0, LAC_NV * sizeof(double));
  if (c < LAC_NV) {
    v[c] = s;
    k0 = c / LAC_NQ;
  } else { /* in the reduced start, a fixed end of the rate row is a constant: its entry is dropped */
    const int r = c - LAC_NV;
    if (!wk->fixed[r]) v[r] = s;
    k0 = r / LAC_NQ;
    if (!wk->fixed[r - LAC_NQ]) {
      v[r - LAC_NQ] = -s;
      k0 = r / LAC_NQ - 1;
    }
  }
  lac_band_fwd((const lac_blk(*)[4]) wk->L, (const lac_blk*) wk->Linv, v, k0);
  return k0;
}

/* a'b over [from, NV), in eight interleaved partial sums: independent chains instead of one (the
 * compiler may not reorder a floating-point sum itself); the order is fixed, so is the result. */
static double lac_dot(const double* a, const double* b, int from) {
  double s[8] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
  int i = from, j;
  for (; i + 8 <= LAC_NV; i += 8)
    for (j = 0; j < 8; ++j) s[j] += a[i + j] * b[i + j];
  for (; i < LAC_NV; ++i) s[0] += a[i] * b[i];
  return ((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]));
}

/* Drop active constraint k: delete column k of U R, restore the triangle by Givens rotations. */
static void lac_qp_drop(lac_qp_work* wk, int* m, int k) {
  int j, i, col;
  const int n = *m;
  wk->state[wk->act[k]] = 0;
  for (j = k; j < n - 1; ++j) {
    memcpy(wk->R[j], wk->R[j + 1], (size_t) (j + 2) * sizeof(double));
    wk->act[j] = wk->act[j + 1];
    wk->side[j] = wk->side[j + 1];
    wk->u[j] = wk->u[j + 1];
  }
  /* column j (j >= k) now has a subdiagonal entry at row j + 1 */
  for (j = k; j < n - 1; ++j) {
    const double a = wk->R[j][j], b = wk->R[j][j + 1], h = hypot(a, b);
    const double c = h > 0.0 ? a / h : 1.0, s = h > 0.0 ? b / h : 0.0;
    for (col = j; col < n - 1; ++col) {
      const double r1 = wk->R[col][j], r2 = wk->R[col][j + 1];
      wk->R[col][j] = c * r1 + s * r2;
      wk->R[col][j + 1] = -s * r1 + c * r2;
    }
    wk->R[j][j + 1] = 0.0;
    for (i = 0; i < LAC_NV; ++i) {
      const double u1 = wk->U[j][i], u2 = wk->U[j + 1][i];
      wk->U[j][i] = c * u1 + s * u2;
      wk->U[j + 1][i] = -s * u1 + c * u2;
    }
  }
  *m = n - 1;
}

/* r = U'v, w = v - U r for v = wk->v (zero before index from, of norm vn): the part of L^-1 n outside
 * the span of the m active normals, by classical Gram-Schmidt (its m products independent of each
 * other), once more when it cancels ("twice is enough"). Returns w'w. */
static double lac_qp_orthogonalise(lac_qp_work* wk, int m, int from, double vn) {
  double wn2;
  int i, j;
  memcpy(wk->w, wk->v, sizeof(wk->w));
  for (j = 0; j < m; ++j) wk->r[j] = lac_dot(wk->U[j], wk->v, from);
  for (j = 0; j < m; ++j)
    for (i = 0; i < LAC_NV; ++i) wk->w[i] -= wk->r[j] * wk->U[j][i];
  wn2 = lac_dot(wk->w, wk->w, 0);
  if (m && wn2 < LAC_QP_REORTH * vn * vn) {
    for (j = 0; j < m; ++j) {
      const double sj = lac_dot(wk->U[j], wk->w, 0);
      wk->r[j] += sj;
      for (i = 0; i < LAC_NV; ++i) wk->w[i] -= sj * wk->U[j][i];
    }
    wn2 = lac_dot(wk->w, wk->w, 0);
  }
  return wn2;
}

/* Append the orthogonalised w (of norm sqrt(wn2)) to U R as the active row c, side side. */
static void lac_qp_append(lac_qp_work* wk, int* m, double wn2, int c, int side) {
  const double wn = sqrt(wn2), inv = 1.0 / wn;
  int i;
  for (i = 0; i < LAC_NV; ++i) wk->U[*m][i] = wk->w[i] * inv;
  memcpy(wk->R[*m], wk->r, (size_t) *m * sizeof(double));
  wk->R[*m][*m] = wn;
  wk->act[*m] = c;
  wk->side[*m] = (signed char) side;
  wk->state[c] = (signed char) side;
  ++*m;
}

/* The violation of a row value val against [l, h], scaled by the tolerance (0 when within it);
 * the side in *side. */
static double lac_violation(double val, double l, double h, signed char* side) {
  if (val < l) {
    *side = -1;
    return l - val > LAC_QP_TOL_FEAS * (1.0 + fabs(l)) ? l - val : 0.0;
  }
  if (val > h) {
    *side = 1;
    return val - h > LAC_QP_TOL_FEAS * (1.0 + fabs(h)) ? val - h : 0.0;
  }
  return 0.0;
}

/* b of row c's side in Goldfarb-Idnani form n'x >= b (lower: b = lo; upper: n = -a, b = -hi). */
static double lac_row_bound(int c, int side, const double* lo, const double* hi, const double* vlo, const double* vhi) {
  if (side < 0) return c < LAC_NV ? lo[c] : vlo[c - LAC_NV];
  return -(c < LAC_NV ? hi[c] : vhi[c - LAC_NV]);
}

/* b of row c's side for its normal with the fixed entries dropped (lac_row_solve): the fixed
 * variables' part of n'x, at their fixed values, moves to the bound. */
static double lac_row_bound_free(const lac_qp_work* wk, int c, int side, const double* lo, const double* hi,
                                 const double* vlo, const double* vhi) {
  double b = lac_row_bound(c, side, lo, hi, vlo, vhi);
  if (c >= LAC_NV) {
    const int r = c - LAC_NV;
    const double s = side < 0 ? 1.0 : -1.0;
    if (wk->fixed[r]) b -= s * wk->cf[r];
    if (wk->fixed[r - LAC_NQ]) b += s * wk->cf[r - LAC_NQ];
  }
  return b;
}

/* The slack n'x - b of row c's side (< 0 when violated). */
static double lac_row_slack(const double* x, int c, int side, const double* lo, const double* hi, const double* vlo,
                            const double* vhi) {
  const double val = lac_row_value(x, c);
  return (side < 0 ? val : -val) - lac_row_bound(c, side, lo, hi, vlo, vhi);
}

/* Start from a guessed active set (the previous QP's): its rows as equalities, added to U R without
 * moving x (a forward solve and an orthogonalisation each, no backward solve), then the rows whose
 * multipliers come out negative dropped, most negative first, until the set is dual feasible; x is
 * then the minimiser on that set, L^-T (U t - y0) with t = R^-T b + U'y0, u = R^-1 t. From there the
 * method goes on as from the unconstrained start, usually with nothing or little left to add. Rows
 * that are unbounded, unused, repeated or dependent on those before are skipped. Returns m. */
static int lac_qp_warm_start(lac_qp_work* wk, const double* lo, const double* hi, const double* vlo,
                             const double* vhi, const int* rows, const signed char* sides, int n, int max_iter,
                             double deadline, lac_qp_info* info) {
  int m = 0, q, i, j;
  for (q = 0; q < n && m < LAC_NV && info->iterations < max_iter; ++q) {
    const int c = rows[q], side = sides[q] < 0 ? -1 : 1;
    double vn, wn2;
    int k0, from;
    if (c < 0 || c >= LAC_NC || (c >= LAC_NV && c < LAC_NV + LAC_NQ) || wk->state[c]) continue;
    if (!isfinite(lac_row_bound(c, side, lo, hi, vlo, vhi))) continue;
    if (deadline > 0.0 && lac_clock() > deadline) break; /* the rows so far are a guess too */
    k0 = lac_row_solve(wk, c, side, wk->v);
    from = k0 * LAC_NQ;
    vn = sqrt(lac_dot(wk->v, wk->v, from));
    wn2 = lac_qp_orthogonalise(wk, m, from, vn);
    if (!(sqrt(wn2) > LAC_QP_TOL_DEP * vn)) continue; /* dependent on the rows before */
    ++info->iterations;
    lac_qp_append(wk, &m, wn2, c, side);
  }
  for (;;) { /* the multipliers of the set as equalities; drop the most negative until none is */
    int worst = -1;
    double umin = 0.0;
    for (j = 0; j < m; ++j) { /* t = R^-T b + U'y0 (in rv) */
      double sr = lac_row_bound_free(wk, wk->act[j], wk->side[j], lo, hi, vlo, vhi);
      for (i = 0; i < j; ++i) sr -= wk->R[j][i] * wk->rv[i];
      wk->rv[j] = sr / wk->R[j][j];
    }
    for (j = 0; j < m; ++j) wk->rv[j] += lac_dot(wk->U[j], wk->y0, 0);
    for (j = m - 1; j >= 0; --j) { /* u = R^-1 t */
      double sr = wk->rv[j];
      for (i = j + 1; i < m; ++i) sr -= wk->R[i][j] * wk->u[i];
      wk->u[j] = sr / wk->R[j][j];
      if (wk->u[j] < umin) {
        umin = wk->u[j];
        worst = j;
      }
    }
    if (worst < 0 || info->iterations >= max_iter) break;
    ++info->iterations;
    lac_qp_drop(wk, &m, worst);
  }
  /* x = L^-T (U t - y0) */
  for (i = 0; i < LAC_NV; ++i) wk->z[i] = -wk->y0[i];
  for (j = 0; j < m; ++j)
    for (i = 0; i < LAC_NV; ++i) wk->z[i] += wk->rv[j] * wk->U[j][i];
  lac_band_bwd((const lac_blk(*)[4]) wk->LT, wk->z);
  memcpy(wk->x, wk->z, sizeof(wk->x));
  return m;
}

/* The first stage whose fixed variables differ from those of the factor in wk: the stage a new
 * factor (and HF) must be computed from. 0 when wk holds no factor of this solve; LAC_N when none
 * differs. */
static int lac_qp_changed_from(const lac_qp_work* wk) {
  int i;
  if (!wk->fac_valid) return 0;
  for (i = 0; i < LAC_NV; ++i)
    if (wk->fixed[i] != wk->fac_fixed[i]) return i / LAC_NQ;
  return LAC_N;
}

/* Factorise H (of blocks HB) into wk, set x to the minimiser of 1/2 x'Hx + g'x, and start from the
 * guess (rows, sides) [n] (lac_qp_warm_start). Returns m, or -1 when H is not positive definite. */
static int lac_qp_start(lac_qp_work* wk, const lac_blk HB[LAC_N][4], const double* g, const double* lo,
                        const double* hi, const double* vlo, const double* vhi, const int* rows,
                        const signed char* sides, int n, int max_iter, double deadline, lac_qp_info* info) {
  /* a later start of the same solve refactorises from the first stage whose fixed variables
   * changed: the rows of HB (H, or HF) before it are those of the factor already there */
  int i;
  const int k0 = lac_qp_changed_from(wk);
  wk->fac_valid = 0;
  if (k0 < LAC_N) {
    if (lac_band_factor(wk->L, HB, k0)) return -1;
    ++info->factorizations;
    lac_band_invert_diagonal((const lac_blk(*)[4]) wk->L, wk->Linv, k0);
    lac_band_transpose((const lac_blk(*)[4]) wk->L, (const lac_blk*) wk->Linv, wk->LT, k0);
  }
  wk->fac_valid = 1;
  memcpy(wk->fac_fixed, wk->fixed, sizeof(wk->fac_fixed));
  /* the unconstrained minimiser -L^-T y0, y0 = L^-1 g */
  memcpy(wk->y0, g, sizeof(wk->y0));
  lac_band_fwd((const lac_blk(*)[4]) wk->L, (const lac_blk*) wk->Linv, wk->y0, 0);
  for (i = 0; i < LAC_NV; ++i) wk->x[i] = -wk->y0[i];
  lac_band_bwd((const lac_blk(*)[4]) wk->LT, wk->x);
  return n > 0 ? lac_qp_warm_start(wk, lo, hi, vlo, vhi, rows, sides, n, max_iter, deadline, info) : 0;
}

/* The dual method from wk->x with the m active constraints in wk: the most violated constraint is
 * added until none is. Returns the status; *m is the active count at the end. */
static int lac_qp_iterate(lac_qp_work* wk, const double* lo, const double* hi, const double* vlo, const double* vhi,
                          int max_iter, double deadline, int* m_io, lac_qp_info* info) {
  double* x = wk->x;
  int i, m = *m_io, status = LAC_QP_OPTIMAL;
  for (;;) {
    int p = -1, k0;
    signed char p_side = 0;
    double worst = 0.0, u_p = 0.0, vn, slack;
    /* the most violated constraint, scaled by its normal's length (1 for a box row, sqrt 2 for a rate row) */
    for (i = 0; i < LAC_NV; ++i) {
      signed char sd = 0;
      const double viol = lac_violation(x[i], lo[i], hi[i], &sd);
      if (viol > worst && !wk->state[i]) {
        worst = viol;
        p = i;
        p_side = sd;
      }
    }
    for (i = LAC_NQ; i < LAC_NV; ++i) {
      signed char sd = 0;
      const double viol = 0.70710678118654752 * lac_violation(x[i] - x[i - LAC_NQ], vlo[i], vhi[i], &sd);
      if (viol > worst && !wk->state[LAC_NV + i]) {
        worst = viol;
        p = LAC_NV + i;
        p_side = sd;
      }
    }
    if (p < 0) break; /* every constraint holds: optimal */
    if (deadline > 0.0 && lac_clock() > deadline) { /* work is left and no time for it */
      status = LAC_QP_DEADLINE;
      break;
    }
    k0 = lac_row_solve(wk, p, p_side, wk->v);
    vn = sqrt(lac_dot(wk->v, wk->v, k0 * LAC_NQ));
    slack = lac_row_slack(x, p, p_side, lo, hi, vlo, vhi);
    /* The primal steps taken for p, in the factor's coordinates: x moves by L^-T y, applied once p
     * joins the active set (one backward solve per addition, none per drop); p's slack meanwhile
     * moves by v'y, since n_p' L^-T y = (L^-1 n_p)' y. */
    memset(wk->z, 0, sizeof(wk->z));
    for (;;) { /* steps until p is active */
      double wn2, wn, t1 = INFINITY, t2 = INFINITY, t, rvmax = 0.0;
      int j, drop = -1;
      const int from = k0 * LAC_NQ;
      if (info->iterations >= max_iter) { /* the cap: reported, never taken for an optimum */
        status = LAC_QP_CAP;
        goto out;
      }
      ++info->iterations;
      wn2 = lac_qp_orthogonalise(wk, m, from, vn);
      wn = sqrt(wn2);
      /* rv = R^-1 r: how the active multipliers change per unit of u_p */
      for (j = m - 1; j >= 0; --j) {
        double sr = wk->r[j];
        for (i = j + 1; i < m; ++i) sr -= wk->R[i][j] * wk->rv[i];
        wk->rv[j] = sr / wk->R[j][j];
        if (fabs(wk->rv[j]) > rvmax) rvmax = fabs(wk->rv[j]);
      }
      for (j = 0; j < m; ++j)
        if (wk->rv[j] > 1e-12 * rvmax) {
          const double ratio = wk->u[j] / wk->rv[j];
          if (ratio < t1) {
            t1 = ratio;
            drop = j;
          }
        }
      if (wn > LAC_QP_TOL_DEP * vn) {
        const double sp = slack + lac_dot(wk->v, wk->z, from);
        t2 = sp < 0.0 ? -sp / wn2 : 0.0;
      }
      if (t1 == INFINITY && t2 == INFINITY) {
        status = LAC_QP_INFEASIBLE;
        goto out;
      }
      t = t2 < t1 ? t2 : t1;
      if (t2 < INFINITY)
        for (i = 0; i < LAC_NV; ++i) wk->z[i] += t * wk->w[i];
      for (j = 0; j < m; ++j) wk->u[j] -= t * wk->rv[j];
      u_p += t;
      if (t2 <= t1) { /* full step: p joins the active set */
        wk->u[m] = u_p;
        lac_qp_append(wk, &m, wn2, p, p_side);
        break;
      }
      wk->u[drop] = 0.0; /* partial step: the blocking constraint leaves */
      lac_qp_drop(wk, &m, drop);
    }
    lac_band_bwd((const lac_blk(*)[4]) wk->LT, wk->z);
    for (i = 0; i < LAC_NV; ++i) x[i] += wk->z[i];
  }
out:
  *m_io = m;
  return status;
}

/* The guess as per-row sides in wk->gstate: rows out of range, unused (rate rows of stage 0),
 * unbounded on the guessed side, or repeated are left out. */
static void lac_qp_guess_state(lac_qp_work* wk, const double* lo, const double* hi, const double* vlo,
                               const double* vhi, const int* rows, const signed char* sides, int n) {
  int q;
  memset(wk->gstate, 0, sizeof(wk->gstate));
  for (q = 0; q < n; ++q) {
    const int c = rows[q], side = sides[q] < 0 ? -1 : 1;
    if (c < 0 || c >= LAC_NC || (c >= LAC_NV && c < LAC_NV + LAC_NQ) || wk->gstate[c]) continue;
    if (!isfinite(lac_row_bound(c, side, lo, hi, vlo, vhi))) continue;
    wk->gstate[c] = (signed char) side;
  }
}

/* The guess's rows in their order (rows, sides [n]) that wk->gstate still holds and wk->state does
 * not: into wk->rest, wk->rest_side. Returns their count. */
static int lac_qp_rest(lac_qp_work* wk, const int* rows, const signed char* sides, int n) {
  int q, k = 0;
  for (q = 0; q < n && k < LAC_NV; ++q) {
    const int c = rows[q];
    if (c < 0 || c >= LAC_NC || !wk->gstate[c] || wk->state[c] || wk->gstate[c] != (sides[q] < 0 ? -1 : 1)) continue;
    wk->rest[k] = c;
    wk->rest_side[k++] = wk->gstate[c];
  }
  return k;
}

/* The reduced start. A guessed row fixes a variable when it is the variable's box row, or its rate
 * row from a variable fixed before it in the same joint's chain (the step-1 rate limits are box
 * rows, so a joint moving at its velocity limit from q_0 on is a chain of fixed variables). The QP
 * over the free variables, with each fixed variable's value moved into g, is the QP of HF (H with the
 * fixed rows and columns those of the identity) and gf (g + H c on the free variables, -c on the
 * fixed ones): its minimiser keeps the fixed values exactly, since the factor of HF and the normals
 * (with their fixed entries dropped) are zero there, and the band is that of H. The active rows that
 * fix their variable then cost no working-set change: what the guess guessed right costs one
 * factorisation, as a QP with nothing binding does. Rows all of whose variables are fixed must hold
 * at the fixed values (or there is no reduced start); they are kept out of the dual method (state
 * 2). Sets wk->fixed, fixrow, cf, state, HF and gf; returns the rows that fix a variable (0: the
 * guess fixes nothing, or is inconsistent, and the reduced start is not taken). */
static int lac_qp_fix(lac_qp_work* wk, const lac_blk HB[LAC_N][4], const double* g, const double* lo,
                      const double* hi, const double* vlo, const double* vhi) {
  int i, k, l, c, r, k0, nf = 0;
  memset(wk->state, 0, sizeof(wk->state));
  memset(wk->fixed, 0, sizeof(wk->fixed));
  for (i = 0; i < LAC_NV; ++i) { /* stage by stage: a chain's predecessor comes first */
    wk->fixrow[i] = -1;
    if (wk->gstate[i]) {
      wk->fixrow[i] = i;
      wk->cf[i] = wk->gstate[i] < 0 ? lo[i] : hi[i];
    } else if (i >= LAC_NQ && wk->gstate[LAC_NV + i] && wk->fixed[i - LAC_NQ]) {
      wk->fixrow[i] = LAC_NV + i;
      wk->cf[i] = wk->cf[i - LAC_NQ] + (wk->gstate[LAC_NV + i] < 0 ? vlo[i] : vhi[i]);
    }
    if (wk->fixrow[i] >= 0) {
      if (!isfinite(wk->cf[i])) {
        nf = 0;
        break;
      }
      wk->fixed[i] = 1;
      wk->state[wk->fixrow[i]] = wk->gstate[wk->fixrow[i]];
      ++nf;
    }
  }
  for (i = 0; i < LAC_NV && nf; ++i) { /* the rows of fixed variables only */
    signed char sd = 0;
    if (wk->fixed[i] && wk->fixrow[i] != i) {
      if (lac_violation(wk->cf[i], lo[i], hi[i], &sd) > 0.0) nf = 0;
      wk->state[i] = 2;
    }
    if (nf && i >= LAC_NQ && wk->fixed[i] && wk->fixed[i - LAC_NQ] && wk->fixrow[i] != LAC_NV + i) {
      if (lac_violation(wk->cf[i] - wk->cf[i - LAC_NQ], vlo[i], vhi[i], &sd) > 0.0) nf = 0;
      wk->state[LAC_NV + i] = 2;
    }
  }
  if (!nf) {
    memset(wk->state, 0, sizeof(wk->state));
    memset(wk->fixed, 0, sizeof(wk->fixed));
    return 0;
  }
  /* gf = g + H c on the free variables (c: the fixed values, 0 elsewhere), -c on the fixed ones */
  for (i = 0; i < LAC_NV; ++i) wk->v[i] = wk->fixed[i] ? wk->cf[i] : 0.0;
  lac_band_mv(HB, wk->v, wk->w);
  for (i = 0; i < LAC_NV; ++i) wk->gf[i] = wk->fixed[i] ? -wk->cf[i] : g[i] + wk->w[i];
  /* HF from the first stage whose fixed variables differ from those of the HF already there (a
   * second reduced start of the same solve): block (k, k - l) is H's with the rows of the fixed
   * variables of stage k and the columns of those of stage k - l zeroed, and ones on the diagonal */
  k0 = lac_qp_changed_from(wk);
  if (k0 < LAC_N) memcpy(wk->HF + k0, HB + k0, sizeof(lac_blk) * (size_t) (LAC_N - k0) * 4);
  for (k = k0; k < LAC_N; ++k)
    for (l = 0; l <= 3 && l <= k; ++l) {
      const signed char* fr = wk->fixed + k * LAC_NQ;
      const signed char* fc = wk->fixed + (k - l) * LAC_NQ;
      for (c = 0; c < LAC_NQ; ++c) {
        if (fc[c]) {
          memset(wk->HF[k][l][c], 0, sizeof(wk->HF[k][l][c]));
          continue;
        }
        for (r = 0; r < LAC_NQ; ++r)
          if (fr[r]) wk->HF[k][l][c][r] = 0.0;
      }
      if (l == 0)
        for (r = 0; r < LAC_NQ; ++r)
          if (fr[r]) wk->HF[k][0][r][r] = 1.0;
    }
  return nf;
}

/* The multipliers of the rows that fix a variable, from the stationarity of the whole QP at x:
 * H x + g + lam_box + D' lam_vel = 0, with the m active rows' multipliers known. Along each joint's
 * chain, from its last fixed variable back, a fixed variable's residual is its fixing row's
 * multiplier (with the sign of the normal), which a rate row passes on to its predecessor. Into
 * wk->lf (per fixed variable). A multiplier of the wrong sign beyond the noise floor (1e-10 times the
 * size of the gradient and of H x) marks its row as guessed wrong: it is cleared from wk->gstate.
 * Returns the rows so cleared. */
static int lac_qp_fixed_multipliers(lac_qp_work* wk, const lac_blk HB[LAC_N][4], const double* g, int m) {
  double* rho = wk->w;
  double scale = 1.0;
  int i, j, bad = 0;
  lac_band_mv(HB, wk->x, rho);
  for (i = 0; i < LAC_NV; ++i) {
    const double a = fabs(rho[i]) > fabs(g[i]) ? fabs(rho[i]) : fabs(g[i]);
    if (a > scale) scale = a;
    rho[i] += g[i];
  }
  for (j = 0; j < m; ++j) {
    const double lam = wk->side[j] * wk->u[j];
    const int c = wk->act[j];
    if (c < LAC_NV) rho[c] += lam;
    else {
      rho[c - LAC_NV] += lam;
      rho[c - LAC_NV - LAC_NQ] -= lam;
    }
  }
  for (i = LAC_NV - 1; i >= 0; --i) {
    const int c = wk->fixrow[i];
    double lam;
    if (c < 0) continue;
    lam = -rho[i];
    wk->lf[i] = lam;
    if (c >= LAC_NV) rho[i - LAC_NQ] -= lam;
    if (wk->gstate[c] * lam < -1e-10 * scale) {
      wk->gstate[c] = 0;
      ++bad;
    }
  }
  return bad;
}

/* Solve the QP (see the top of this file). Returns info->status. d, lam_box and lam_vel
 * [LAC_NV] receive the solution and its multipliers (on failure: the last iterate, multipliers 0).
 * max_iter <= 0: the default cap on working-set changes, 4 NV + 20. deadline > 0: a time on
 * lac_clock after which no further constraint is added (status LAC_QP_DEADLINE; the dual iterate
 * left is not feasible, so a caller must not take it as a step); <= 0: none. warm_rows and warm_sides
 * [n_warm] guess the active set (constraint rows as in wk->act, sides +1 upper / -1 lower; the
 * previous QP's, say): any guess gives the same solution, a good one fewer changes. After a solve,
 * wk->act and wk->side [info->n_active] hold the active set found.
 *
 * With a guess, the solve first tries the reduced start (lac_qp_fix): the guessed rows that fix a
 * variable are eliminated, the dual method solves the QP of the other variables, and the fixing
 * rows' multipliers follow from stationarity. When all of them have the right sign the solution is
 * optimal for the whole QP. When some do not, their rows leave the guess and the reduced start is
 * tried once more; then (or when the reduced QP is infeasible) the solve starts over on H itself
 * from what is left of the guess. Each start factorises once (info->factorizations). */
static int lac_qp_solve_warm(lac_qp_work* wk, const lac_blk HB[LAC_N][4], const double* g, const double* lo,
                             const double* hi, const double* vlo, const double* vhi, int max_iter,
                             double deadline, const int* warm_rows, const signed char* warm_sides, int n_warm,
                             double* d, double* lam_box, double* lam_vel, lac_qp_info* info) {
  double* x = wk->x;
  int i, k, l, c, m = 0, nf = 0, n_rest = 0, attempt, status = LAC_QP_OPTIMAL;
  if (max_iter <= 0) max_iter = 4 * LAC_NV + 20;
  info->iterations = info->factorizations = info->n_active = info->fixed = 0;
  memset(lam_box, 0, LAC_NV * sizeof(double));
  memset(lam_vel, 0, LAC_NV * sizeof(double));
  memset(wk->state, 0, sizeof(wk->state));
  memset(wk->fixed, 0, sizeof(wk->fixed));
  wk->fac_valid = 0;
  for (i = 0; i < LAC_NV; ++i) d[i] = 0.0;
  /* the inputs: H and g finite, no NaN bound, every interval non-empty */
  for (k = 0; k < LAC_N; ++k)
    for (l = 0; l <= 3 && l <= k; ++l)
      for (c = 0; c < LAC_NQ; ++c)
        for (i = 0; i < LAC_NQ; ++i)
          if (!isfinite(HB[k][l][c][i])) status = LAC_QP_NONFINITE;
  for (i = 0; i < LAC_NV; ++i) {
    if (!isfinite(g[i]) || lo[i] != lo[i] || hi[i] != hi[i]) status = LAC_QP_NONFINITE;
    if (i >= LAC_NQ && (vlo[i] != vlo[i] || vhi[i] != vhi[i])) status = LAC_QP_NONFINITE;
  }
  if (status == LAC_QP_OPTIMAL)
    for (i = 0; i < LAC_NV; ++i)
      if (lo[i] > hi[i] || (i >= LAC_NQ && vlo[i] > vhi[i])) status = LAC_QP_INFEASIBLE;
  if (status != LAC_QP_OPTIMAL) {
    info->status = status;
    return status;
  }
  if (n_warm > 0) lac_qp_guess_state(wk, lo, hi, vlo, vhi, warm_rows, warm_sides, n_warm);
  for (attempt = 0; LAC_QP_FIX && n_warm > 0 && attempt < 2; ++attempt) {
    nf = lac_qp_fix(wk, HB, g, lo, hi, vlo, vhi);
    if (!nf) break;
    n_rest = lac_qp_rest(wk, warm_rows, warm_sides, n_warm);
    m = lac_qp_start(wk, (const lac_blk(*)[4]) wk->HF, wk->gf, lo, hi, vlo, vhi, wk->rest, wk->rest_side, n_rest,
                     max_iter, deadline, info);
    if (m < 0) break; /* not positive definite: H is not either, which the start on H reports */
    status = lac_qp_iterate(wk, lo, hi, vlo, vhi, max_iter, deadline, &m, info);
    if (status == LAC_QP_CAP || status == LAC_QP_DEADLINE) goto done;
    if (status != LAC_QP_OPTIMAL) break; /* infeasible with these variables fixed: the start on H decides */
    if (!lac_qp_fixed_multipliers(wk, HB, g, m)) {
      for (i = 0; i < LAC_NV; ++i) /* the fixing rows join the active set after the dual method's */
        if (wk->fixrow[i] >= 0) {
          c = wk->fixrow[i];
          wk->act[m] = c;
          wk->side[m] = wk->gstate[c];
          wk->u[m++] = wk->gstate[c] * wk->lf[i];
        }
      info->fixed = nf;
      goto done;
    }
  }
  status = LAC_QP_OPTIMAL;
  /* the start on H itself, from the guess less the rows found wrong */
  memset(wk->state, 0, sizeof(wk->state));
  memset(wk->fixed, 0, sizeof(wk->fixed));
  nf = 0;
  n_rest = n_warm > 0 ? lac_qp_rest(wk, warm_rows, warm_sides, n_warm) : 0;
  m = lac_qp_start(wk, HB, g, lo, hi, vlo, vhi, wk->rest, wk->rest_side, n_rest, max_iter, deadline, info);
  if (m < 0) {
    info->status = LAC_QP_NOT_PD;
    return LAC_QP_NOT_PD;
  }
  status = lac_qp_iterate(wk, lo, hi, vlo, vhi, max_iter, deadline, &m, info);
done:
  info->status = status;
  info->n_active = m;
  for (i = 0; i < LAC_NV; ++i) {
    d[i] = x[i];
    if (!isfinite(x[i]) && status == LAC_QP_OPTIMAL) status = info->status = LAC_QP_NONFINITE;
  }
  if (status == LAC_QP_OPTIMAL)
    for (i = 0; i < m; ++i) {
      const double lam = wk->side[i] * wk->u[i];
      c = wk->act[i];
      if (c < LAC_NV) lam_box[c] = lam;
      else lam_vel[c - LAC_NV] = lam;
    }
  return status;
}

/* The QP from the unconstrained start (no guess of the active set). */
static int lac_qp_solve(lac_qp_work* wk, const lac_blk HB[LAC_N][4], const double* g, const double* lo,
                        const double* hi, const double* vlo, const double* vhi, int max_iter, double deadline,
                        double* d, double* lam_box, double* lam_vel, lac_qp_info* info) {
  return lac_qp_solve_warm(wk, HB, g, lo, hi, vlo, vhi, max_iter, deadline, 0, 0, 0, d, lam_box, lam_vel, info);
}

#endif
