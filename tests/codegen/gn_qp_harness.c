/* Test harness of gn_qp.h: the box-and-rate-constrained QP solver on a dense, row-major H.
 *
 * tests/test_gn_qp.py compiles this file once per size with
 *   cc -DLAC_N=<n> -DLAC_NQ=<nq> -O2 -fPIC -shared -I <folder of gn_qp.h> gn_qp_harness.c -lm
 * and calls qp_dense through ctypes. The harness only changes the storage of H: it copies the
 * lower blocks of the dense matrix into the header's banded layout and leaves every decision to
 * lac_qp_solve, so that what the tests check is the header's own behaviour.
 */
#include <math.h>
#include <string.h>
#include <stdlib.h>

#include "gn_qp.h"

#define HARNESS_NV (LAC_N * LAC_NQ)

/* The lower blocks of the dense H in the header's banded layout: HB[k][l][c][r] = H[k*NQ + r][(k-l)*NQ + c]
 * for l = 0..min(k, 3); blocks with l > k stay as the caller cleared them. */
static void copy_blocks(const double* H, lac_blk (*HB)[4]) {
  int k, l, c, r;
  for (k = 0; k < LAC_N; ++k)
    for (l = 0; l < 4 && l <= k; ++l)
      for (c = 0; c < LAC_NQ; ++c)
        for (r = 0; r < LAC_NQ; ++r)
          HB[k][l][c][r] = H[(size_t)(k * LAC_NQ + r) * HARNESS_NV + (size_t)((k - l) * LAC_NQ + c)];
}

/* Solve  min 1/2 d'Hd + g'd  s.t. lo <= d <= hi, vlo <= D d <= vhi  (rows k = 0 of D ignored), from the
 * guess (rows, sides) [n_guess] of the active set (none: n_guess = 0, lac_qp_solve's start).
 *
 * H is NV x NV, row-major and symmetric; only its lower blocks within the band are read (copy_blocks).
 * info receives [status, iterations, factorizations, n_active, fixed]; act and sides_out [NV] (may be NULL)
 * the active set found. Returns the solver's value, or -1 when the work memory cannot be allocated
 * (then info is untouched).
 */
static int solve(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
                 const double* vhi, int max_iter, double deadline, const int* rows, const signed char* sides,
                 int n_guess, double* d, double* lam_box, double* lam_vel, int* info, int* act,
                 signed char* sides_out) {
  lac_blk(*HB)[4] = calloc(LAC_N, sizeof *HB);
  lac_qp_work* w = malloc(sizeof *w);
  lac_qp_info qi;
  int k, ret;
  if (!HB || !w) {
    free(HB);
    free(w);
    return -1;
  }
  /* The caller owns the work memory and need not clear it: a solver that reads it before writing
   * it would see these bytes (NaN as doubles, -1 as ints) and fail the tests loudly. */
  memset(w, 0xff, sizeof *w);
  copy_blocks(H, HB);
  memset(&qi, 0xff, sizeof qi);
  ret = n_guess ? lac_qp_solve_warm(w, (const lac_blk(*)[4]) HB, g, lo, hi, vlo, vhi, max_iter, deadline, rows, sides,
                                    n_guess, d, lam_box, lam_vel, &qi)
                : lac_qp_solve(w, (const lac_blk(*)[4]) HB, g, lo, hi, vlo, vhi, max_iter, deadline, d, lam_box, lam_vel,
                               &qi);
  info[0] = qi.status;
  info[1] = qi.iterations;
  info[2] = qi.factorizations;
  info[3] = qi.n_active;
  info[4] = qi.fixed;
  for (k = 0; act && k < qi.n_active && k < HARNESS_NV; ++k) {
    act[k] = w->act[k];
    sides_out[k] = w->side[k];
  }
  free(w);
  free(HB);
  return ret;
}

/* The cold solve, max_iter working-set changes at most (<= 0: the default cap). */
int qp_dense(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
             const double* vhi, int max_iter, double* d, double* lam_box, double* lam_vel, int* info) {
  return solve(H, g, lo, hi, vlo, vhi, max_iter, 0.0, 0, 0, 0, d, lam_box, lam_vel, info, 0, 0);
}

/* The cold solve with a deadline on lac_clock (seconds of CLOCK_MONOTONIC; <= 0: none). */
int qp_dense_deadline(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
                      const double* vhi, double deadline, double* d, double* lam_box, double* lam_vel, int* info) {
  return solve(H, g, lo, hi, vlo, vhi, 0, deadline, 0, 0, 0, d, lam_box, lam_vel, info, 0, 0);
}

/* lac_clock: the deadline's clock. */
double qp_clock(void) { return lac_clock(); }

/* The solve from a guess (lac_qp_solve_warm): rows and sides [n_guess] as the header numbers them
 * (box rows 0..NV-1, rate rows NV..2NV-1; sides +1 upper, -1 lower). */
int qp_dense_warm(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
                  const double* vhi, const int* rows, const signed char* sides, int n_guess, double* d,
                  double* lam_box, double* lam_vel, int* info, int* act, signed char* sides_out) {
  return solve(H, g, lo, hi, vlo, vhi, 0, 0.0, rows, sides, n_guess, d, lam_box, lam_vel, info, act, sides_out);
}

/* The solve from a guess with a cap on working-set changes (<= 0: the default) and a deadline on
 * lac_clock (<= 0: none). */
int qp_dense_warm_limits(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
                         const double* vhi, const int* rows, const signed char* sides, int n_guess, int max_iter,
                         double deadline, double* d, double* lam_box, double* lam_vel, int* info) {
  return solve(H, g, lo, hi, vlo, vhi, max_iter, deadline, rows, sides, n_guess, d, lam_box, lam_vel, info, 0, 0);
}
