/* plan_once: call a generated look-ahead solver once from C and print the plan.
 *
 * This is the integration point for a real-time loop (ros2_control, FRI): link
 * the generated library, fill the last three commands and the targets, call
 * lac_plan() once per look-ahead update on a solver instance from lac_create().
 *
 * Build against a generated solver folder DIR (from `lac-casadi generate`, e.g. the gn kind, N = 10:
 * DIR=$(ls -d generated/lac_gn_n10-*), or under $LAC_CASADI_CACHE when it is set):
 *     cc -O2 -I DIR examples/c/plan_once.c DIR/lac_gn_n10.so -Wl,-rpath,DIR -lm -o plan_once
 *
 * Run:
 *     ./plan_once            # sample input from the header: both arms at rest at the home pose
 *     ./plan_once INPUT      # whitespace-separated numbers: q_commanded (3 x LAC_NQ, oldest first),
 *                            # targets (LAC_N x LAC_NT), weights (5), then optionally q_init (LAC_N x LAC_NQ)
 *
 * Output: a status line, then LAC_N lines of LAC_NQ joint angles [rad] (%.17g).
 */
#include <stdio.h>
#include <stdlib.h>

#include "lac_plan.h"

static int read_numbers(FILE* fh, double* dst, int n) {
  int k;
  for (k = 0; k < n; ++k)
    if (fscanf(fh, "%lf", &dst[k]) != 1) return k;
  return n;
}

int main(int argc, char** argv) {
  static double q_cmd[3 * LAC_NQ], targets[LAC_N * LAC_NT], q_init[LAC_N * LAC_NQ], q_traj[LAC_N * LAC_NQ];
  double weights[5] = LAC_DEFAULT_WEIGHTS;
  int use_init = 0, k, j, rc;
  lac_stats st;
  lac_solver* solver;

  if (argc > 1) {
    FILE* fh = fopen(argv[1], "r");
    if (!fh) {
      fprintf(stderr, "plan_once: cannot open %s\n", argv[1]);
      return 2;
    }
    if (read_numbers(fh, q_cmd, 3 * LAC_NQ) != 3 * LAC_NQ || read_numbers(fh, targets, LAC_N * LAC_NT) != LAC_N * LAC_NT ||
        read_numbers(fh, weights, 5) != 5) {
      fprintf(stderr, "plan_once: %s must hold %d + %d + 5 numbers (q_commanded, targets, weights)\n", argv[1],
              3 * LAC_NQ, LAC_N * LAC_NT);
      fclose(fh);
      return 2;
    }
    use_init = read_numbers(fh, q_init, LAC_N * LAC_NQ) == LAC_N * LAC_NQ;
    fclose(fh);
  } else {
    for (k = 0; k < 3; ++k)
      for (j = 0; j < LAC_NQ; ++j) q_cmd[k * LAC_NQ + j] = lac_sample_q[j];
    for (k = 0; k < LAC_N * LAC_NT; ++k) targets[k] = lac_sample_targets[k];
  }

  solver = lac_create();
  if (!solver) {
    fprintf(stderr, "plan_once: lac_create failed (out of memory)\n");
    return 2;
  }
  rc = lac_plan(solver, q_cmd, targets, weights, use_init ? q_init : NULL, q_traj, &st);
  lac_free(solver);
  printf("status %d iterations %d cost %.17g return %d\n", st.status, st.iterations, st.cost, rc);
  for (k = 0; k < LAC_N; ++k) {
    for (j = 0; j < LAC_NQ; ++j) printf(j ? " %.17g" : "%.17g", q_traj[k * LAC_NQ + j]);
    printf("\n");
  }
  return rc;
}
