/* lac_plan.h: C API of a generated look-ahead nullspace solver (lac_casadi, kind '@KIND@').
 * (Written from lac_casadi/codegen/templates/lac_plan.h, the same for every generated kind.)
 *
 * Joint order: @JOINTS@.
 * Units: rad, m. Arrays are row-major and contiguous.
 *
 * This header is the one definition of the interface: the generated solver includes it, so the
 * compiler checks the implementation against it. lac_casadi's ctypes mirror of lac_stats is
 * checked against lac_stats_layout() when a library is loaded.
 *
 * Thread safety: every solver instance owns its memory (lac_create / lac_free), and nothing in
 * the library is mutable static data. Separate instances may be used concurrently from separate
 * threads; one instance must be used by one thread at a time.
 */
#ifndef LAC_PLAN_H
#define LAC_PLAN_H
#ifdef __cplusplus
extern "C" {
#endif

#define LAC_N @N@          /* horizon steps */
#define LAC_NQ @NQ@        /* joints of both arms */
#define LAC_NT @NT@        /* target values per step: per arm position (3) and column-major rotation (9) */
#define LAC_NP @NP@  /* packed parameters */
#define LAC_DT @DT@ /* horizon step [s] */
/* The default weights of lac_casadi.nlp.Weights, in the order of the weights argument. */
#define LAC_DEFAULT_WEIGHTS {@DEFAULT_WEIGHTS@}

/* Solve statuses (lac_stats.status). A plan is usable for status 0 or 1 (kinds 'gn' and 'sqp'), or
 * 0 (kind 'gn-rti': its steps were taken; kind 'rti': 0, 1 or 2), and for status 8 (the gn kinds).
 * Everything else is a failure, and the return value of lac_plan / lac_solve_packed is then non-zero.
 * The sqpmethod kinds ('sqp', 'rti') report 0-3 and 7; statuses 4-6, 8 and the QP fields are the gn
 * kinds'. */
#define LAC_STATUS_CONVERGED 0        /* the step fell below the step tolerance */
#define LAC_STATUS_CONVERGED_DECREASE 1 /* no decrease left (predicted or achieved below tolerance) */
#define LAC_STATUS_ITERATION_CAP 2    /* the SQP iteration cap was reached */
#define LAC_STATUS_NONFINITE 3        /* an evaluation failed or gave NaN / inf (cost, gradient, Hessian, plan) */
#define LAC_STATUS_LINE_SEARCH 4      /* no step decreased the cost */
#define LAC_STATUS_QP_FAILED 5        /* the QP hit its iteration cap or lost positive definiteness (qp_status) */
#define LAC_STATUS_INFEASIBLE 6       /* no plan meets the joint bounds and rate limits (q_0 far outside the bounds) */
#define LAC_STATUS_INVALID_INPUT 7    /* NaN or inf in the inputs, or a negative weight: nothing was solved */
#define LAC_STATUS_DEADLINE 8         /* the deadline (lac_set_deadline) passed: the plan is the last accepted
                                         iterate, within the bounds and rate limits, its cost no higher than
                                         the (feasible) start's; not converged */

typedef struct {
  int status;           /* LAC_STATUS_* */
  int iterations;       /* SQP iterations (QP solves) */
  double pr_inf;        /* joint-bound violation of the returned plan [rad] */
  double du_inf;        /* inf-norm of the Lagrangian gradient at the last linearisation point, with the last
                           QP's multipliers */
  double step_inf;      /* inf-norm of the last step [rad] */
  double cost;          /* objective at the returned plan (gn-rti: the QP model's prediction) */
  int return_code;      /* 0, or the failing evaluation's code (-1: a non-finite value) */
  int qp_iterations;    /* QP work, all QPs: one per QP plus one per working-set change */
  int evaluations;      /* full stage evaluations of the horizon */
  int cost_evaluations; /* cost-only evaluations of the horizon (backtracking) */
  double t_eval;        /* seconds in stage evaluations */
  double t_qp;          /* seconds in the QPs */
  double t_total;       /* seconds in lac_solve_packed */
  int stage_reuses;     /* stage evaluations copied from the previous solve's (bitwise the same inputs) */
  int qp_active;        /* active constraints (joint bounds and rate limits) at the last QP's solution */
  int qp_status;        /* the last QP's status: 0 optimal, 1 iteration cap, 2 not positive definite,
                           3 infeasible, 4 non-finite input, 5 deadline */
  double vel_inf;       /* rate-limit violation of the returned plan, max_k |q_k - q_{k-1}| - s [rad] */
} lac_stats;

/* The fields of lac_stats in declaration order (what lac_stats_layout reports). */
#define LAC_STATS_FIELDS(X) \
  X(status) X(iterations) X(pr_inf) X(du_inf) X(step_inf) X(cost) X(return_code) X(qp_iterations) \
  X(evaluations) X(cost_evaluations) X(t_eval) X(t_qp) X(t_total) X(stage_reuses) X(qp_active) X(qp_status) \
  X(vel_inf)

/* One solver instance: its work memory and the evaluation it keeps for the next solve. */
typedef struct lac_solver lac_solver;

/* A new instance (NULL if out of memory), and its release. */
lac_solver* lac_create(void);
void lac_free(lac_solver* solver);

/* Plan q_{t+1..t+N}.
 *   q_commanded  [3 * LAC_NQ]      the last three commanded configurations, oldest first
 *   targets      [LAC_N * LAC_NT]  desired flange poses at steps t+1..t+N
 *   weights      [5]               w_pose, w_manipulability, w_joint_limits, w_collision, w_jerk (finite, >= 0;
 *                                  anything else is refused with LAC_STATUS_INVALID_INPUT)
 *   q_init       [LAC_N * LAC_NQ]  initial guess (the previous plan shifted), or NULL to start from q_commanded[2]
 *   q_traj       [LAC_N * LAC_NQ]  output plan (on a refused input: q_commanded[2] held)
 *   stats        may be NULL
 * The plan meets q_min <= q_k <= q_max and |q_k - q_{k-1}| <= velocity_fraction v_max dt, q_0 = q_commanded[2].
 * Returns 0 when the plan is usable (see LAC_STATUS_*), non-zero otherwise. */
int lac_plan(lac_solver* solver, const double* q_commanded, const double* targets, const double* weights,
             const double* q_init, double* q_traj, lac_stats* stats);

/* The same on the packed NLP vectors x [LAC_N * LAC_NQ] and p [LAC_NP] (what lac_casadi's Python side uses).
 * lam_x0 is ignored; lam_x [LAC_N * LAC_NQ] (may be NULL) receives the last QP's bound multipliers. */
int lac_solve_packed(lac_solver* solver, const double* x0, const double* p, const double* lam_x0,
                     double* x, double* lam_x, lac_stats* stats);

/* Flange position errors ||x_d - x|| [m] of a plan x [LAC_N * LAC_NQ] against the targets in p [LAC_NP]:
 * err [LAC_N * (LAC_NT / 12)], per step then per arm. Returns 0, or the failing function's code. */
int lac_position_errors(lac_solver* solver, const double* x, const double* p, double* err);
/* From now on this instance's lac_solve_packed also writes the position errors of the plan it returns
 * to err (as lac_position_errors does; NaN if they cannot be computed); NULL stops it. */
void lac_set_position_error_output(lac_solver* solver, double* err);

/* The gn kinds: from now on each solve of this instance returns by `seconds` after it starts (0: no
 * limit, the default) with status LAC_STATUS_DEADLINE and its last accepted iterate. The time is
 * checked before each QP, at each constraint a QP adds and before each backtracking evaluation, so a
 * solve overruns it by at most one stage evaluation of the horizon. Returns 0, or 1 (nothing changed)
 * for a negative or non-finite value. The sqpmethod kinds have no deadline: always 1. */
int lac_set_deadline(lac_solver* solver, double seconds);

/* sizeof(lac_stats); offsets (may be NULL) receives each field's offset, in declaration order. */
int lac_stats_layout(int* offsets);

/* A sample input: both arms at the home pose, targets held at its flange poses. */
extern const double lac_sample_q[LAC_NQ];
extern const double lac_sample_targets[LAC_N * LAC_NT];

#ifdef LAC_PLAN_IMPLEMENTATION /* defined by the generated solver before it includes this header */
#include <stddef.h>
int lac_stats_layout(int* offsets) {
  int k = 0;
#define LAC_STATS_OFFSET(field) if (offsets) offsets[k] = (int) offsetof(lac_stats, field); ++k;
  LAC_STATS_FIELDS(LAC_STATS_OFFSET)
#undef LAC_STATS_OFFSET
  return (int) sizeof(lac_stats);
}
#endif

#ifdef __cplusplus
}
#endif
#endif
