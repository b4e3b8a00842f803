"""Joint velocity limits as hard constraints: |q_k - q_{k-1}| <= velocity_fraction * v_max * dt, k = 1..N.

q_0 is the last command (``PlanRequest.q_commanded[-1]``). Every in-process kind
must keep the limits on an instance whose unconstrained plan breaks them; the
initial guess is projected onto them; a start no plan can leave within the
limits is reported, not solved; a plan that breaks them is not a success.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from conftest import HOME, hold_request, mirrored

from lac_casadi import LacError
from lac_casadi.nlp import (
    BackendBase,
    BackendResult,
    LacProblem,
    ProblemConfig,
    Solver,
    SolverOptions,
    Weights,
    rollout,
)

N = 5
# The targets jump 5 cm (mirrored in y): more than the velocity limits let the flanges
# move in the first steps. A position error above pose_tolerance would turn a converged
# solve into "best effort"; 0.1 m keeps success meaning converged and feasible here.
SHIFT = np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]])
POSE_TOLERANCE = 0.1  # [m]
STEP_TOL = 1e-6  # relative excess over max_step a solution may have (the requirement's 1 + 1e-6)


@pytest.fixture(scope="module")
def limited(sym):
    return LacProblem(sym, ProblemConfig(horizon=N, pose_tolerance=POSE_TOLERANCE))


@pytest.fixture(scope="module")
def free(sym):
    """The same NLP with limits 1000 times the robot's: inactive on this instance."""
    return LacProblem(sym, ProblemConfig(horizon=N, pose_tolerance=POSE_TOLERANCE, velocity_fraction=1e3))


@pytest.fixture(scope="module")
def fast(limited):
    return hold_request(limited, mirrored(HOME), SHIFT)


def step_ratio(q_traj, q_last, max_step) -> float:
    """max_k,j |q_k - q_{k-1}|_j / s_j, k = 1..N with q_0 = q_last."""
    q = np.vstack([q_last, q_traj])
    return float(np.max(np.abs(q[1:] - q[:-1]) / max_step))


def assert_not_a_crash(res):
    # Solver.solve turns a RuntimeError of CasADi inside the solve into a failed result whose status
    # starts "solver error" (any other exception propagates): none is expected on these instances
    assert "solver error" not in res.status, res.status


# --- the instance ------------------------------------------------------------------


def test_the_unconstrained_plan_breaks_the_limits(free, limited, fast):
    """Without the limits the optimum moves faster than they allow: the tests below check something."""
    res = free.solver("ipopt", "horizon").solve(fast)
    assert res.success and res.status == "Solve_Succeeded", res.status
    ratio = step_ratio(res.q_traj, fast.q_commanded[-1], limited.max_step())
    print(f"unconstrained plan: largest step {ratio:.3f} x the limit")
    assert ratio > 1.5


def test_max_step_comes_from_the_model_velocity_limits(limited, robot):
    v = robot.velocity_limit
    assert np.all(np.isfinite(v) & (v > 0)), "the bundled robot limits every joint"
    assert np.allclose(limited.max_step(), v * limited.config.dt)  # velocity_fraction = 1
    lbg, ubg = limited.step_constraint_bounds()
    assert lbg.shape == ubg.shape == (N * robot.nq,)
    assert np.array_equal(ubg.reshape(N, robot.nq), np.tile(limited.max_step(), (N, 1)))
    assert np.array_equal(lbg, -ubg)


def test_step_function_is_the_joint_steps_from_the_last_command(limited, fast, rng):
    """g(x, p) = vec(q_k - q_{k-1}), step by step like x, with q_0 the history's last row."""
    fns = limited.horizon_functions()
    nq = limited.nq
    q_cmd = fast.q_commanded + rng.normal(scale=0.1, size=fast.q_commanded.shape)  # three distinct rows
    req = limited.request(fast.q_current, q_cmd, fast.target_p, fast.target_R)
    p = limited.pack_params(req, Weights())
    q = rng.normal(size=(N, nq))
    g = np.asarray(fns.g(q.reshape(-1), p)).ravel()
    expected = np.diff(np.vstack([q_cmd[-1], q]), axis=0).reshape(-1)
    assert np.abs(g - expected).max() < 1e-14
    # nlpsol passes hess_lag one multiplier per constraint
    for hess in (fns.gn_hessian, fns.exact_hessian):
        assert hess.name_in(3) == "lam_g" and hess.size_in(3) == (N * nq, 1)


# --- every in-process kind keeps the limits ---------------------------------------


@pytest.mark.parametrize(
    "method, formulation",
    [
        ("ipopt", "horizon"),
        ("sqp", "horizon"),
        ("slsqp", "horizon"),
        ("ipopt", "sequential"),
        ("sqp", "sequential"),
        ("slsqp", "sequential"),
    ],
)
def test_every_kind_keeps_the_velocity_limits(limited, fast, method, formulation):
    res = limited.solver(method, formulation).solve(fast)
    assert_not_a_crash(res)
    assert res.success, f"{formulation}/{method}: {res.status}"
    ratio = step_ratio(res.q_traj, fast.q_commanded[-1], limited.max_step())
    print(f"{formulation}/{method}: largest step {ratio:.9f} x the limit, {res.iterations} it")
    assert ratio <= 1 + STEP_TOL
    # the free plan moves 1.5x faster: the constrained optimum lies on the limit
    assert ratio >= 1 - 1e-3
    lo, hi = limited.bounds()
    assert np.all(res.q_traj >= lo) and np.all(res.q_traj <= hi)


def test_ipopt_and_sqp_agree_under_the_limits(limited, fast):
    """The same NLP: the same optimum, with the velocity limits active."""
    a = limited.solver("ipopt", "horizon").solve(fast)
    b = limited.solver("sqp", "horizon").solve(fast)
    assert a.success and a.status == "Solve_Succeeded", a.status
    assert b.success, b.status
    rel = abs(a.cost - b.cost) / abs(a.cost)
    print(f"ipopt {a.cost:.10g}, sqp {b.cost:.10g}: relative difference {rel:.2e}")
    assert rel < 1e-6
    assert np.abs(a.q_traj - b.q_traj).max() < 1e-4


def test_ipopt_returns_the_multipliers_of_the_limits(limited, fast):
    """lam_g satisfies stationarity grad f + D^T lam_g + lam_x = 0 and has the sign of the active side."""
    res = limited.solver("ipopt", "horizon", SolverOptions(tol=1e-10, max_iter=500)).solve(fast)
    assert res.success and res.status == "Solve_Succeeded", res.status
    nq, s = limited.nq, limited.max_step()
    assert res.lam_g is not None and res.lam_g.shape == (N, nq)
    fns = limited.horizon_functions()
    p = limited.pack_params(fast, Weights())
    x = res.q_traj.reshape(-1)
    grad = np.asarray(ca.Function("grad", [fns.x, fns.p], [ca.gradient(fns.cost(fns.x, fns.p), fns.x)])(x, p))
    grad = grad.ravel()
    # D: the step rows, written from the definition (identity on q_k, minus identity on q_{k-1})
    D = np.eye(N * nq) - np.eye(N * nq, k=-nq)
    residual = grad + D.T @ res.lam_g.reshape(-1) + res.lam_x.reshape(-1)
    print(f"stationarity residual {np.abs(residual).max():.2e}, |grad f| {np.abs(grad).max():.2e}")
    assert np.abs(residual).max() <= 1e-6 * np.abs(grad).max()
    steps = np.diff(np.vstack([fast.q_commanded[-1], res.q_traj]), axis=0)
    upper, lower = steps > s * (1 - 1e-7), steps < -s * (1 - 1e-7)
    assert upper.any() and lower.any(), "the limits are active on both sides on this instance"
    scale = np.abs(res.lam_g).max()
    assert scale > 0
    assert np.all(res.lam_g[upper] > 0) and np.all(res.lam_g[lower] < 0)
    assert np.abs(res.lam_g[~(upper | lower)]).max() <= 1e-6 * scale


def test_warm_started_updates_keep_the_limits_across_plan_switches(limited):
    """A rollout toward the jumped targets: each plan starts from the last command within the limits,
    whichever start (warm with Ipopt's shifted multipliers, or cold), and both reach the same plans."""
    q0 = mirrored(HOME)
    base = hold_request(limited, q0, SHIFT)

    def targets(t):
        return base.target_p[0], base.target_R[0]

    solver = limited.solver("ipopt", "horizon")
    s = limited.max_step()
    runs = {}
    for warm in (True, False):
        run = rollout(limited, solver, q0, targets, 8, warm_start=warm)
        for u, res in enumerate(run.results):
            assert_not_a_crash(res)
            assert res.success, (warm, u, res.status)
        commanded = np.vstack([q0, run.commanded])
        ratio = float(np.max(np.abs(np.diff(commanded, axis=0)) / s))
        assert ratio <= 1 + STEP_TOL, (warm, ratio)
        for u, res in enumerate(run.results):
            assert step_ratio(res.q_traj, commanded[u], s) <= 1 + STEP_TOL, (warm, u)
        runs[warm] = run
    assert all(r.lam_g is not None for r in runs[True].results)
    print(f"mean Ipopt iterations: warm {runs[True].iterations.mean():.1f}, cold {runs[False].iterations.mean():.1f}")
    assert np.abs(runs[True].commanded - runs[False].commanded).max() < 1e-4


# --- the feasible start ----------------------------------------------------------------


def _check_feasible(problem, plan, q_last):
    lo, hi = problem.bounds()
    s = problem.max_step()
    assert plan.shape == (problem.horizon, problem.nq)
    assert np.all(plan >= lo) and np.all(plan <= hi)
    previous = np.vstack([q_last, plan[:-1]])
    assert np.all(np.abs(plan - previous) <= s * (1 + 1e-12))


def test_feasible_plan_projects_random_plans(limited, rng):
    lo, hi = limited.bounds()
    s = limited.max_step()
    changed = 0
    for _ in range(200):
        q_last = rng.uniform(lo, hi)
        # random walks at up to 4x the limit, some beyond the bounds
        plan = q_last + np.cumsum(rng.uniform(-4, 4, size=(N, limited.nq)) * s, axis=0)
        plan[rng.random(plan.shape) < 0.05] += rng.choice([-5.0, 5.0])
        before = plan.copy()
        out = limited.feasible_plan(plan, q_last)
        assert np.array_equal(plan, before), "the input is not changed"
        _check_feasible(limited, out, q_last)
        changed += not np.array_equal(out, plan)
    assert changed > 150, "most random plans need the projection"


def test_feasible_plan_keeps_a_feasible_plan(limited, rng):
    lo, hi = limited.bounds()
    s = limited.max_step()
    for _ in range(50):
        q_last = rng.uniform(lo + N * s, hi - N * s)
        plan = q_last + np.cumsum(rng.uniform(-0.99, 0.99, size=(N, limited.nq)) * s, axis=0)
        assert np.array_equal(limited.feasible_plan(plan, q_last), plan)


def test_feasible_plan_recovers_a_last_command_just_outside_the_bounds(limited, fast):
    lo, _ = limited.bounds()
    s = limited.max_step()
    q_last = fast.q_commanded[-1].copy()
    q_last[3] = lo[3] - 0.5 * s[3]  # the first step can reach the bound
    assert limited.start_infeasibility(q_last) is None
    out = limited.feasible_plan(np.tile(q_last, (N, 1)), q_last)
    _check_feasible(limited, out, q_last)
    assert out[0, 3] == lo[3]


class _RecordingBackend(BackendBase):
    """Stands in for a solver: records the initial guesses and returns a fixed plan."""

    def __init__(self, plan):
        self.plan, self.guesses = plan, []

    def solve(self, x0, p, warm=None):
        self.guesses.append(np.array(x0).reshape(N, -1))
        return BackendResult(self.plan.reshape(-1).copy(), None, None, 1, "Solve_Succeeded", True)


def test_the_solver_starts_from_a_feasible_guess(limited):
    """Cold: the measured q lies 3 steps' worth from the last command. Warm: the previous plan
    speeds up, so its shifted copy's extrapolated last step breaks the limit."""
    s = limited.max_step()
    q_last = mirrored(HOME)
    base = hold_request(limited, q_last)
    plan = q_last + np.cumsum(0.2 * np.arange(1, N + 1))[:, None] * s  # steps 0.2 s, 0.4 s, ..., 1.0 s
    backend = _RecordingBackend(plan)
    solver = Solver(limited, "sqp", "horizon", SolverOptions(), backend=backend)
    cold = limited.request(q_last + 3 * s, q_last, base.target_p, base.target_R)
    previous = solver.solve(cold)
    assert previous.success, previous.status
    _check_feasible(limited, backend.guesses[-1], q_last)
    # the next update: plan[0] was commanded
    history = np.vstack([q_last, q_last, plan[0]])
    solver.solve(limited.request(plan[0], history, base.target_p, base.target_R), warm=previous)
    shifted = np.vstack([plan[1:], 2 * plan[-1] - plan[-2] + 0.2 * s])  # the zero-jerk extrapolation
    assert np.all(np.abs(shifted[-1] - shifted[-2]) > 1.1 * s), "the shifted plan breaks the limit"
    guess = backend.guesses[-1]
    _check_feasible(limited, guess, plan[0])
    assert np.array_equal(guess[:-1], plan[1:]), "the feasible steps are kept"


# --- an infeasible start ------------------------------------------------------------


class _CountingBackend(BackendBase):
    """Stands in for a solver; counts its calls and returns the guess."""

    def __init__(self):
        self.calls = 0

    def solve(self, x0, p, warm=None):
        self.calls += 1
        return BackendResult(np.array(x0), None, None, 1, "Solve_Succeeded", True)


def _outside_request(problem, excess):
    """At rest with left_joint_4 ``excess`` rad below its lower bound."""
    lo, _ = problem.bounds()
    q = mirrored(HOME)
    j = problem.robot.joint_names.index("left_joint_4")
    q[j] = lo[j] - excess
    base = hold_request(problem, q)
    return problem.request(q, q, base.target_p, base.target_R)


@pytest.mark.parametrize("method, formulation", [("ipopt", "horizon"), ("sqp", "horizon"), ("slsqp", "sequential")])
def test_infeasible_start_is_reported_not_solved(limited, method, formulation):
    req = _outside_request(limited, 0.1)  # 0.1 rad > the 0.013 rad the limit allows per step
    res = limited.solver(method, formulation).solve(req)
    assert_not_a_crash(res)
    assert not res.success and not res.best_effort
    assert res.status.startswith(
        "infeasible: the last command lies outside the joint bounds by 0.1 rad at joint left_joint_4"
    ), res.status
    assert res.iterations == 0
    lo, hi = limited.bounds()
    assert np.all(np.isfinite(res.q_traj)) and np.all(res.q_traj >= lo) and np.all(res.q_traj <= hi)


def test_infeasible_start_runs_no_solver(limited):
    backend = _CountingBackend()
    solver = Solver(limited, "sqp", "horizon", SolverOptions(), backend=backend)
    res = solver.solve(_outside_request(limited, 0.1))
    assert backend.calls == 0
    assert not res.success and res.status.startswith("infeasible:"), res.status
    # a start the first step can bring back is solved
    ok = solver.solve(_outside_request(limited, 0.5 * limited.max_step()[3]))
    assert backend.calls == 1 and ok.success, ok.status


def test_a_start_just_outside_the_bounds_is_solved_within_the_limits(limited):
    req = _outside_request(limited, 0.5 * limited.max_step()[3])
    res = limited.solver("sqp", "horizon").solve(req)
    assert res.success, res.status
    assert step_ratio(res.q_traj, req.q_commanded[-1], limited.max_step()) <= 1 + STEP_TOL
    lo, hi = limited.bounds()
    assert np.all(res.q_traj >= lo) and np.all(res.q_traj <= hi)


# --- the post-solve check -----------------------------------------------------------


class _PlanBackend(BackendBase):
    """Returns a fixed plan as a converged solve."""

    def __init__(self, plan):
        self.plan = plan

    def solve(self, x0, p, warm=None):
        return BackendResult(self.plan.reshape(-1).copy(), None, None, 1, "Solve_Succeeded", True)


@pytest.mark.parametrize("step", [0, 3])
def test_a_plan_that_breaks_the_limits_is_not_a_success(limited, step):
    """The check's threshold: a step more than 1e-8 rad beyond max_step fails, one within it passes."""
    q0 = mirrored(HOME)
    req = hold_request(limited, q0)
    s = limited.max_step()
    j = 5
    for excess, success in [(2e-8, False), (0.5e-8, True)]:
        plan = np.tile(q0, (N, 1))
        plan[step:, j] += s[j] + excess  # one step of s + excess at joint j, then held
        res = Solver(limited, "sqp", "horizon", SolverOptions(), backend=_PlanBackend(plan)).solve(req)
        assert res.success is success, (excess, res.status)
        if not success:
            assert "; joint velocity limits violated by 2e-08 rad per step" in res.status, res.status


# --- configuration ----------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0, 0.0, -0.5, math.nan, math.inf, True, "1"])
def test_velocity_fraction_must_be_positive_and_finite(fraction):
    with pytest.raises(LacError, match="ProblemConfig.velocity_fraction"):
        ProblemConfig(velocity_fraction=fraction)


# --- a backend that checks the limits itself (Backend.checks_limits) ----------------------


class _SelfCheckingBackend(BackendBase):
    """Declares checks_limits: records its guesses, returns a fixed plan and the excess it is told to report."""

    checks_limits = True

    def __init__(self, plan, excess):
        self.plan, self.excess, self.guesses = plan, excess, []

    def solve(self, x0, p, warm=None):
        self.guesses.append(np.array(x0).reshape(N, -1))
        x = self.plan.reshape(-1).copy()
        return BackendResult(x, None, None, 1, "Solve_Succeeded", True, None, self.excess)


def test_a_backend_that_checks_the_limits_gets_the_raw_guess_and_is_judged_by_its_excess(limited):
    s = limited.max_step()
    q_last = mirrored(HOME)
    base = hold_request(limited, q_last)
    cold = limited.request(q_last + 3 * s, q_last, base.target_p, base.target_R)  # 3 steps from the last command
    plan = np.tile(q_last, (N, 1))
    # within the tolerance: a success, and the guess reached the backend unprojected
    backend = _SelfCheckingBackend(plan, (0.0, 0.5e-8))
    res = Solver(limited, "sqp", "horizon", SolverOptions(), backend=backend).solve(cold)
    assert res.success, res.status
    assert np.array_equal(backend.guesses[-1], np.tile(q_last + 3 * s, (N, 1))), "no projection by the Solver"
    # the reported excess decides, not a reduction of the Solver's own (this plan keeps every limit)
    for excess, text in [
        ((0.0, 2e-8), "; joint velocity limits violated by 2e-08 rad per step"),
        ((3e-6, 0.0), "; joint bounds violated by 3e-06 rad"),
    ]:
        res = Solver(limited, "sqp", "horizon", SolverOptions(), backend=_SelfCheckingBackend(plan, excess)).solve(cold)
        assert not res.success and text in res.status, res.status


def test_a_non_finite_plan_of_a_self_checking_backend_falls_back_to_the_projected_guess(limited):
    s = limited.max_step()
    q_last = mirrored(HOME)
    base = hold_request(limited, q_last)
    cold = limited.request(q_last + 3 * s, q_last, base.target_p, base.target_R)
    plan = np.tile(q_last, (N, 1))
    plan[2, 4] = np.nan
    res = Solver(limited, "sqp", "horizon", SolverOptions(), backend=_SelfCheckingBackend(plan, (0.0, 0.0))).solve(cold)
    assert not res.success and "non-finite solution discarded" in res.status, res.status
    _check_feasible(limited, res.q_traj, q_last)
    assert np.array_equal(res.q_traj, limited.feasible_plan(np.tile(q_last + 3 * s, (N, 1)), q_last))


def test_an_infeasible_start_reaches_no_self_checking_backend(limited):
    backend = _SelfCheckingBackend(np.zeros((N, limited.nq)), (0.0, 0.0))
    res = Solver(limited, "sqp", "horizon", SolverOptions(), backend=backend).solve(_outside_request(limited, 0.1))
    assert not backend.guesses and res.status.startswith("infeasible:"), res.status
    lo, hi = limited.bounds()
    assert np.all(res.q_traj >= lo) and np.all(res.q_traj <= hi)
