/* Timing harness of gn_qp.h for benchmarks/qp_active_set.py: `reps` solves of one QP, timed in C
 * around each whole lac_qp_solve call (factorisation, working-set changes, multipliers). */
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

/* H dense row-major [NV * NV]; times [reps] receives each solve's seconds; info [4]: status, iterations,
 * factorizations, n_active of the last solve. Returns -1 if out of memory. */
int qp_time(const double* H, const double* g, const double* lo, const double* hi, const double* vlo, const double* vhi,
            int reps, double* d, double* times, int* info) {
  lac_blk(*HB)[4] = malloc(sizeof(lac_blk) * LAC_N * 4);
  lac_qp_work* w = malloc(sizeof(lac_qp_work));
  double* lb = malloc(sizeof(double) * LAC_NV);
  double* lv = malloc(sizeof(double) * LAC_NV);
  lac_qp_info qi;
  int k, l, c, r, rep;
  if (!HB || !w || !lb || !lv) return -1;
  for (k = 0; k < LAC_N; ++k)
    for (l = 0; l < 4; ++l)
      for (c = 0; c < LAC_NQ; ++c)
        for (r = 0; r < LAC_NQ; ++r)
          HB[k][l][c][r] = l <= k ? H[(k * LAC_NQ + r) * LAC_NV + (k - l) * LAC_NQ + c] : 0.0;
  for (rep = 0; rep < reps; ++rep) {
    const double t0 = now();
    lac_qp_solve(w, (const lac_blk(*)[4]) HB, g, lo, hi, vlo, vhi, 0, 0.0, d, lb, lv, &qi);
    times[rep] = now() - t0;
  }
  info[0] = qi.status;
  info[1] = qi.iterations;
  info[2] = qi.factorizations;
  info[3] = qi.n_active;
  free(HB);
  free(w);
  free(lb);
  free(lv);
  return 0;
}
