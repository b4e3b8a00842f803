/* Timing harness of gn_qp.h for benchmarks/qp_active_set.py: `reps` solves of one QP, timed in C
 * around each whole lac_qp_solve_warm call (factorisation, guessed rows, working-set changes,
 * multipliers). */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "gn_qp.h"

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double) ts.tv_sec + 1e-9 * (double) ts.tv_nsec;
}

/* The blocks HB of a dense row-major H [NV * NV]; NULL if out of memory (free() it). */
static lac_blk (*bands(const double* H))[4] {
  lac_blk(*HB)[4] = malloc(sizeof(lac_blk) * LAC_N * 4);
  int k, l, c, r;
  if (!HB) return NULL;
  for (k = 0; k < LAC_N; ++k)
    for (l = 0; l < 4; ++l)
      for (c = 0; c < LAC_NQ; ++c)
        for (r = 0; r < LAC_NQ; ++r)
          HB[k][l][c][r] = l <= k ? H[(k * LAC_NQ + r) * LAC_NV + (k - l) * LAC_NQ + c] : 0.0;
  return HB;
}

/* `reps` solves, each from the guessed active set rows / sides [n_guess] (n_guess 0: the unconstrained
 * start); times [reps] receives each solve's seconds, info [5] status, iterations, factorizations,
 * n_active and fixed of the last, and rows_out / sides_out [NV] (if not NULL) its active set. Returns -1 if out
 * of memory. */
int qp_time_warm(const double* H, const double* g, const double* lo, const double* hi, const double* vlo,
                 const double* vhi, const int* rows, const signed char* sides, int n_guess, int reps, double* d,
                 double* times, int* info, int* rows_out, signed char* sides_out) {
  lac_blk(*HB)[4] = bands(H);
  lac_qp_work* w = malloc(sizeof(lac_qp_work));
  double* lb = malloc(sizeof(double) * LAC_NV);
  double* lv = malloc(sizeof(double) * LAC_NV);
  lac_qp_info qi;
  int rep;
  if (!HB || !w || !lb || !lv) return -1;
  for (rep = 0; rep < reps; ++rep) {
    const double t0 = now();
    lac_qp_solve_warm(w, (const lac_blk(*)[4]) HB, g, lo, hi, vlo, vhi, 0, 0.0, rows, sides, n_guess, d, lb, lv, &qi);
    times[rep] = now() - t0;
  }
  info[0] = qi.status;
  info[1] = qi.iterations;
  info[2] = qi.factorizations;
  info[3] = qi.n_active;
  info[4] = qi.fixed;
  if (rows_out) memcpy(rows_out, w->act, sizeof(int) * (size_t) qi.n_active);
  if (sides_out) memcpy(sides_out, w->side, (size_t) qi.n_active);
  free(HB);
  free(w);
  free(lb);
  free(lv);
  return 0;
}

/* qp_time_warm from the unconstrained start, without the active set. */
int qp_time(const double* H, const double* g, const double* lo, const double* hi, const double* vlo, const double* vhi,
            int reps, double* d, double* times, int* info) {
  return qp_time_warm(H, g, lo, hi, vlo, vhi, NULL, NULL, 0, reps, d, times, info, NULL, NULL);
}
