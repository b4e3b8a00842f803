"""The horizon and sequential NLPs: derivatives, solver agreement, behaviour on hard instances, warm starts."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import ELBOWS_2CM, HOME, NEAR_SINGULAR, assert_failed_because, hold_request, mirrored

from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights, circle_targets, rollout

TIGHT = SolverOptions(tol=1e-10, max_iter=500)


def _seeded_requests(problem, n, seed):
    """At rest at a random collision-free configuration, targets shifted up to 2 cm over the horizon."""
    rng = np.random.default_rng(seed)
    robot, N = problem.robot, problem.horizon
    out = []
    while len(out) < n:
        q0 = mirrored(HOME) + rng.normal(scale=0.3, size=robot.nq)
        q0 = np.clip(q0, robot.lower + 0.4, robot.upper - 0.4)
        if np.asarray(problem.sym.capsule_distances(q0)).min() < 0.1:
            continue
        base = hold_request(problem, q0)
        drift = rng.uniform(-0.02, 0.02, (2, 3))
        ramp = np.linspace(0.1, 1, N)[:, None, None]
        out.append(problem.request(q0, q0, base.target_p + ramp * drift, base.target_R))
    return out


# --- derivatives -----------------------------------------------------------------


def test_stage_cost_gradient_matches_finite_differences(problem, rng):
    st = problem.stage
    q = ca.SX.sym("q", problem.nq)
    args = [ca.SX.sym(n, problem.nq) for n in ("q1", "q2", "q3")]
    t, w = ca.SX.sym("t", problem.n_target), ca.SX.sym("w", 5)
    J = st.cost(q, *args, t, w)
    grad = ca.Function("g", [q, *args, t, w], [J, ca.gradient(J, q)])
    h, worst = 1e-6, 0.0
    weights = Weights().as_tuple()
    for _ in range(20):
        q0 = mirrored(HOME) + rng.normal(scale=0.4, size=problem.nq)
        hist = [q0 - 0.01 * rng.normal(size=problem.nq) for _ in range(3)]
        req = hold_request(problem, q0, shift=rng.normal(scale=0.02, size=(2, 3)))
        target = problem.pack_targets(req)[:, 0]
        f0, g = grad(q0, *hist, target, weights)
        fd = np.array(
            [
                (
                    float(grad(q0 + h * e, *hist, target, weights)[0])
                    - float(grad(q0 - h * e, *hist, target, weights)[0])
                )
                / (2 * h)
                for e in np.eye(problem.nq)
            ]
        )
        worst = max(worst, np.abs(np.asarray(g).ravel() - fd).max() / max(1.0, np.abs(fd).max()))
    print(f"stage gradient vs FD: worst relative error {worst:.2e}")
    assert worst < 1e-5


def test_horizon_cost_gradient_matches_finite_differences(problem, rng):
    fns = problem.horizon_functions()
    grad = ca.Function("g", [fns.x, fns.p], [ca.gradient(fns.cost(fns.x, fns.p), fns.x)])
    req = _seeded_requests(problem, 1, 3)[0]
    p = problem.pack_params(req, Weights())
    x = np.tile(req.q_current, problem.horizon) + rng.normal(scale=0.02, size=problem.n_variables)
    g = np.asarray(grad(x, p)).ravel()
    h = 1e-6
    for _ in range(10):  # directional derivatives along random directions
        v = rng.normal(size=problem.n_variables)
        fd = (float(fns.cost(x + h * v, p)) - float(fns.cost(x - h * v, p))) / (2 * h)
        assert g @ v == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_structured_hessians(problem, rng):
    """The banded exact Hessian equals CasADi's; Gauss-Newton is exact for the least-squares terms at zero residual."""
    fns = problem.horizon_functions()
    Hfull = ca.Function("H", [fns.x, fns.p], [ca.hessian(fns.cost(fns.x, fns.p), fns.x)[0]])
    req = _seeded_requests(problem, 1, 4)[0]
    x = np.tile(req.q_current, problem.horizon) + rng.normal(scale=0.05, size=problem.n_variables)
    p = problem.pack_params(req, Weights())
    H_ref = np.asarray(Hfull(x, p))
    H_exact = np.asarray(fns.exact_hessian(x, p, 1.0, np.zeros(problem.n_variables)))
    assert np.abs(H_exact - H_ref).max() <= 1e-9 * np.abs(H_ref).max()
    # At rest on the targets (zero pose and jerk residuals), with only those two terms weighted.
    x0 = np.tile(req.q_current, problem.horizon)
    held = hold_request(problem, req.q_current)
    p0 = problem.pack_params(held, Weights(manipulability=0, joint_limits=0, collision=0))
    H_gn = np.asarray(fns.gn_hessian(x0, p0, 1.0, np.zeros(problem.n_variables)))
    H_ref0 = np.asarray(Hfull(x0, p0))
    assert np.abs(H_gn - H_ref0).max() <= 1e-9 * np.abs(H_ref0).max()
    assert np.linalg.eigvalsh(np.asarray(fns.gn_hessian(x, p, 1.0, np.zeros(problem.n_variables)))).min() > -1e-6


# --- solver agreement -----------------------------------------------------------------


def test_sequential_slsqp_agrees_with_sequential_ipopt(problem):
    slsqp = problem.solver("slsqp", "sequential", SolverOptions(tol=1e-14, max_iter=1000))
    ipopt = problem.solver("ipopt", "sequential", TIGHT)
    worst = 0.0
    for req in _seeded_requests(problem, 3, 11):
        a, b = slsqp.solve(req), ipopt.solve(req)
        assert a.success and b.success, (a.status, b.status)
        assert b.status == "all steps converged", b.status  # every step's Ipopt status was a success
        worst = max(worst, np.abs(a.q_traj - b.q_traj).max())
    print(f"sequential SLSQP vs Ipopt: max |dq| = {worst:.2e} rad")
    assert worst < 1e-4


def test_horizon_ipopt_agrees_with_horizon_sqp(problem):
    ipopt = problem.solver("ipopt", "horizon", SolverOptions(hessian="exact", tol=1e-10, max_iter=500))
    sqp = problem.solver("sqp", "horizon", SolverOptions(tol=1e-9, max_iter=500))
    worst_q, worst_c = 0.0, 0.0
    for req in _seeded_requests(problem, 3, 12):
        a, b = ipopt.solve(req), sqp.solve(req)
        assert a.success and b.success, (a.status, b.status)
        assert a.status == "Solve_Succeeded", a.status  # the reference converged to its tolerance
        worst_q = max(worst_q, np.abs(a.q_traj - b.q_traj).max())
        worst_c = max(worst_c, abs(a.cost - b.cost) / abs(a.cost))
    print(f"horizon Ipopt vs sqpmethod: max |dq| = {worst_q:.2e} rad, relative cost difference {worst_c:.2e}")
    assert worst_q < 1e-4
    assert worst_c < 1e-6


def test_every_solver_keeps_the_bounds(problem):
    """A target that needs joint 4 beyond its limit: every solution stays inside the bounds.

    The target is out of reach, so a converged solve is a best effort; the Gauss-Newton sqpmethod
    converges only linearly at this large residual and ends at its iteration cap instead (Ipopt
    with the exact Hessian converges). Any other reason, a solver error above all, fails the test.
    """
    robot = problem.robot
    q0 = mirrored(HOME)
    q0[3] = robot.lower[3] + 0.02  # elbow folded almost to its -120 deg limit
    q0[10] = robot.lower[10] + 0.02
    base = hold_request(problem, q0)
    toward_base = np.array([[-0.05, 0.0, -0.05], [-0.05, 0.0, -0.05]])  # folding further would reach it
    req = problem.request(q0, q0, base.target_p + toward_base, base.target_R)
    lo, hi = problem.bounds()
    exact = SolverOptions(hessian="exact")
    capped = SolverOptions(max_iter=30)
    for method, formulation, options in [
        ("ipopt", "horizon", exact),
        ("sqp", "horizon", capped),
        ("ipopt", "sequential", exact),
        ("sqp", "sequential", None),
        ("slsqp", "sequential", None),
        ("slsqp-fd", "sequential", None),
    ]:
        res = problem.solver(method, formulation, options).solve(req)
        name = f"{formulation}/{method}"
        if method == "sqp" and formulation == "horizon":
            reasons = assert_failed_because(res, "iteration cap", "best effort")
            assert "best effort" in reasons or res.iterations == capped.max_iter, (name, res.status)
        else:
            assert assert_failed_because(res, "best effort") == ["best effort"], (name, res.status)
        low, high = (res.q_traj - lo).min(), (hi - res.q_traj).min()
        assert low >= -1e-9 and high >= -1e-9, f"{name} leaves the bounds by {min(low, high)}"
        assert res.metrics.joint_margin.min() >= -1e-9
        # the plan is the solver's: it folds the elbow onto its bound, toward the target
        assert res.q_traj[-1, 3] - lo[3] < 0.5 * (q0[3] - lo[3]), (name, res.q_traj[-1, 3] - lo[3])


# --- behaviour on hard instances ---------------------------------------------------


def test_collision_term_pushes_close_elbows_apart(problem):
    """Elbows start 2 cm apart with the flange targets held.

    With w4 > 0 the plan opens the gap to >= 5 cm by the end of the horizon
    (the jerk term spreads the motion over the steps: a 3 cm jump inside one
    10 ms step would be a 0.1 rad step in q_d), rising step by step, while the
    flanges stay within 1 mm of their targets. With w4 = 0 nothing pushes the
    elbows and they stay closer than 5 cm.
    """
    q0 = mirrored(ELBOWS_2CM)
    d0 = float(np.asarray(problem.sym.capsule_distances(q0)).min())
    assert 0.019 < d0 < 0.022
    req = hold_request(problem, q0)
    solver = problem.solver("sqp", "horizon", SolverOptions(max_iter=300))
    on = solver.solve(req, Weights())
    off = solver.solve(req, Weights(collision=0.0))
    print("with w4:", np.round(on.metrics.min_distance, 4), "without:", np.round(off.metrics.min_distance, 4))
    assert on.success and off.success
    assert on.metrics.min_distance[-1] >= 0.05
    assert np.all(np.diff(on.metrics.min_distance[:5]) > 0)
    assert on.metrics.position_error.max() <= 1e-3
    assert off.metrics.min_distance.max() < 0.05


def test_manipulability_term_moves_away_from_the_elbow_singularity(problem):
    q0 = mirrored(NEAR_SINGULAR)
    req = hold_request(problem, q0)
    solver = problem.solver("ipopt", "horizon", SolverOptions(hessian="exact", max_iter=300))
    on = solver.solve(req, Weights())
    off = solver.solve(req, Weights(manipulability=0.0))
    assert on.success and off.success
    mu_on, mu_off = on.metrics.mu.mean(), off.metrics.mu.mean()
    print(f"mean mu with w2: {mu_on:.4f}, without: {mu_off:.4f}")
    assert mu_on > 2 * mu_off


def test_unreachable_target_is_best_effort_not_an_exception(problem):
    """A target 2 m away: a converged solve says best effort; the Gauss-Newton sqpmethod, linear at
    this residual, ends at its iteration cap. Either way the plan is finite and heads for the target."""
    q0 = mirrored(HOME)
    base = hold_request(problem, q0)
    far = problem.request(q0, q0, base.target_p + np.array([2.0, 0.0, 0.0]), base.target_R)
    capped = SolverOptions(max_iter=30)
    for method, formulation, options, expected in [
        ("sqp", "horizon", capped, "iteration cap"),
        ("ipopt", "horizon", SolverOptions(hessian="exact"), "best effort"),
        ("slsqp", "sequential", None, "best effort"),
    ]:
        res = problem.solver(method, formulation, options).solve(far)
        assert assert_failed_because(res, expected) == [expected], (method, formulation, res.status)
        if expected == "iteration cap":
            assert res.iterations == capped.max_iter and not res.best_effort, res.status
        else:
            assert res.best_effort and "position error 1.9" in res.status, res.status
        assert np.all(np.isfinite(res.q_traj))
        assert res.metrics.position_error.min() > 1.0
        # not the start held (2 m from the target): the flanges move toward it, as fast as the limits let them
        assert res.metrics.position_error[-1].max() < 2.0 - 0.05, res.metrics.position_error[-1]


def _capped_kinds():
    """(kind, formulation) of every in-process kind that stops at an iteration cap (rti's cap is its step count)."""
    from lac_casadi.codegen.registry import SOLVER_KINDS

    return [(k, f) for k, info in SOLVER_KINDS.items() if info.in_process and k != "rti" for f in info.formulations]


@pytest.mark.parametrize("kind, formulation", _capped_kinds())
def test_the_iteration_cap_is_named_by_every_kind(sym, kind, formulation):
    """One iteration on a target 5 cm away: no kind converges, and each says it hit its cap."""
    from lac_casadi.codegen.registry import make_solver

    small = LacProblem(sym, ProblemConfig(horizon=3))
    req = hold_request(small, mirrored(HOME), shift=np.array([[0.05, 0.0, 0.0], [0.0, 0.05, 0.0]]))
    res = make_solver(small, kind, formulation, SolverOptions(max_iter=1)).solve(req)
    assert assert_failed_because(res, "iteration cap"), (kind, formulation, res.status)
    assert np.all(np.isfinite(res.q_traj))


# --- warm start -----------------------------------------------------------------------


def test_warm_start_cuts_ipopt_iterations(problem):
    q0 = mirrored(HOME)
    targets = circle_targets(problem, q0, radius=0.05, period=2.0)
    solver = problem.solver("ipopt", "horizon")
    warm = rollout(problem, solver, q0, targets, 50, warm_start=True)
    cold = rollout(problem, solver, q0, targets, 50, warm_start=False)
    print(f"mean Ipopt iterations: warm {warm.iterations.mean():.2f}, cold {cold.iterations.mean():.2f}")
    assert warm.success_rate == 1.0 and cold.success_rate == 1.0
    assert warm.iterations.mean() < cold.iterations.mean()
    assert np.abs(warm.commanded - cold.commanded).max() < 1e-4  # same plans either way


# --- structure --------------------------------------------------------------------------


def test_horizon_is_stage_mapped(sym, tmp_path):
    """The stage code does not depend on N: generated C grows by sparsity data only."""
    sizes, stage_ops = {}, {}
    for n in (5, 20):
        prob = LacProblem(sym, ProblemConfig(horizon=n))
        fns = prob.horizon_functions()
        stage_ops[n] = prob.stage.cost.n_instructions() + prob.stage.hessian.n_instructions()
        gen = ca.CodeGenerator(f"h{n}.c")
        grad = ca.Function("grad", [fns.x, fns.p], [ca.gradient(fns.cost(fns.x, fns.p), fns.x)])
        for f in (fns.cost, grad, fns.gn_hessian):
            gen.add(f)
        sizes[n] = len(gen.dump())
        assert "map" in str(fns.cost) or fns.cost.n_nodes() < 50
    print(f"generated C: N=5 {sizes[5]} chars, N=20 {sizes[20]} chars")
    assert stage_ops[5] == stage_ops[20]
    assert sizes[20] < 1.5 * sizes[5]


def test_a_backend_bug_propagates_and_a_numerical_failure_is_a_failed_solve(problem):
    """Solver.solve turns only a backend's RuntimeError (CasADi's numerical failures) into a failed
    result with its text; any other exception is a programming error and reaches the caller."""
    import numpy as np

    from lac_casadi.nlp import Solver, SolverOptions
    from lac_casadi.nlp.backend import BackendBase

    class Raising(BackendBase):
        def __init__(self, exc: Exception) -> None:
            self.exc = exc

        def solve(self, x0, p, warm=None):
            raise self.exc

    q = mirrored(HOME)
    req = hold_request(problem, q)
    numerical = Solver(problem, "sqp", "horizon", SolverOptions(), backend=Raising(RuntimeError("NaN detected")))
    res = numerical.solve(req)
    assert not res.success and res.status == "solver error: NaN detected"
    assert np.all(np.isfinite(res.q_traj))  # the plan holds the initial guess, never a NaN
    bug = Solver(problem, "sqp", "horizon", SolverOptions(), backend=Raising(TypeError("bad argument")))
    with pytest.raises(TypeError, match="bad argument"):
        bug.solve(req)


@pytest.mark.parametrize(
    "method, formulation", [("ipopt", "horizon"), ("sqp", "horizon"), ("slsqp", "sequential"), ("ipopt", "sequential")]
)
def test_in_process_kinds_report_their_evaluation_time_within_the_call(problem, method, formulation):
    import time

    from lac_casadi.nlp.backend import SolveStats

    solver = problem.solver(method, formulation)
    assert solver.last_stats is None  # nothing measured before the first solve
    req = _seeded_requests(problem, 1, 21)[0]
    t0 = time.perf_counter()
    res = solver.solve(req)
    wall = time.perf_counter() - t0
    assert res.success, res.status
    st = solver.last_stats
    assert isinstance(st, SolveStats), type(st)
    # the solver's own figures lie inside the call timed here by an independent clock
    assert st.t_eval > 0 and st.t_solver >= 0, st
    assert st.t_eval + st.t_solver <= wall + 1e-4, (st, wall)  # CasADi's clocks, not this one: 0.1 ms slack


def test_a_lifted_method_refuses_the_sequential_formulation_when_built_directly(problem):
    from lac_casadi.errors import InputError
    from lac_casadi.nlp import Solver

    with pytest.raises(InputError, match="horizon formulation only"):
        Solver(problem, "fatrop", "sequential", SolverOptions())
