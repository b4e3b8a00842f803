"""The generated gn solver's guarantees: per-instance state, statuses, non-finite values, rate limits.

Two instances of one library on two threads against one instance alone (bit for bit); every
SQP status reached, each with its reason; non-finite values and bad weights refused; the
interface struct checked against the library's own layout; no mutable static data in the
generated C; planned joint speeds within the limits.
"""

from __future__ import annotations

import ctypes
import re
import threading

import numpy as np
import pytest
from conftest import HOME, failure_reasons, hold_request, mirrored

from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.codegen.solver_lib import LacStats, check_stats_layout
from lac_casadi.nlp import LacProblem, ProblemConfig, Solver, SolverOptions, Weights
from lac_casadi.nlp.backend import BackendBase

N = 5


@pytest.fixture(scope="module")
def small(sym):
    return LacProblem(sym, ProblemConfig(horizon=N))


@pytest.fixture(scope="module")
def cache(generated_cache):
    """The session's shared cache: test_gn and the fuzz reuse these builds."""
    return generated_cache


def _load(problem, cache, kind="gn", options=None, extra_flags=()):
    flags = (*NATIVE_FLAGS, *extra_flags) if extra_flags else None
    return load_solver(problem, kind, options or SolverOptions(), out=cache, flags=flags, progress=False, log=False)


@pytest.fixture(scope="module")
def gn(small, cache):
    return _load(small, cache)


def _moving_requests(problem, n, seed):
    """n requests along a random sweep of both flanges, fast enough that the rate limits bind at times."""
    rng = np.random.default_rng(seed)
    q0 = mirrored(HOME)
    reqs = []
    for k in range(n):
        shift = 0.08 * np.sin(0.3 * k + rng.uniform(0, 0.2, size=(2, 3)))
        reqs.append(hold_request(problem, q0, shift=shift))
    return reqs


def _closed_loop(solver, requests):
    """Plans of a warm-started sequence whose history follows the plans' first steps (as the loop runs)."""
    q0 = requests[0].q_current
    history = [q0.copy(), q0.copy(), q0.copy()]
    last, plans = None, []
    problem = solver.problem
    for req in requests:
        req = problem.request(req.q_current, np.array(history), req.target_p, req.target_R)
        res = solver.solve(req, Weights(), warm=last, skip_checks=True, evaluate=False)
        if not res.success:  # a failure names a reason of the solver's, never a solver error
            assert "solver error" not in failure_reasons(res.status), res.status
        plans.append(res.q_traj.copy())
        if res.success or res.best_effort:
            last = res
            history = history[1:] + [res.q_traj[0].copy()]
    return np.array(plans)


def _on_two_threads(a, b, requests):
    """The closed-loop plans of solvers a and b, run at the same time on two threads."""
    out = {}
    start = threading.Barrier(2)

    def run(name, solver):
        start.wait()
        out[name] = _closed_loop(solver, requests)

    threads = [threading.Thread(target=run, args=(n, s)) for n, s in (("a", a), ("b", b))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out["a"], out["b"]


def test_two_instances_on_two_threads_match_one_instance_alone(small, cache):
    """The bug this guards: instances shared the library's static work memory, and ctypes releases the GIL."""
    requests = _moving_requests(small, 150, 1)
    alone = _closed_loop(_load(small, cache), requests)
    a, b = _load(small, cache), _load(small, cache)
    assert a._backend._handle.value != b._backend._handle.value, "each backend owns its own C instance"
    for plans in _on_two_threads(a, b, requests):
        assert np.array_equal(plans, alone)


def test_generated_sqp_instances_on_two_threads_match_one_alone(small, cache):
    requests = _moving_requests(small, 12, 2)
    alone = _closed_loop(_load(small, cache, "sqp"), requests)
    a, b = _load(small, cache, "sqp"), _load(small, cache, "sqp")
    for name, plans in zip("ab", _on_two_threads(a, b, requests)):
        diff = np.argwhere(np.any(plans != alone, axis=(1, 2)))
        assert diff.size == 0, (name, diff.ravel()[:5], np.abs(plans - alone).max())


def test_the_stats_mirror_matches_the_library_layout(gn, cache, small):
    lib = gn._backend._lib
    check_stats_layout(lib, gn.build.so_path)  # raises on any difference

    class Short(ctypes.Structure):
        _fields_ = LacStats._fields_[:-1]

    fn = lib.lac_stats_layout
    fn.restype = ctypes.c_int
    assert fn(None) == ctypes.sizeof(LacStats) != ctypes.sizeof(Short)


_STATIC_DATA = re.compile(r"^\s*static\s+(?!const\b)(?!inline\b)[^(]*[;=]", re.M)


@pytest.mark.parametrize("kind", ["gn", "gn-rti"])
def test_generated_gn_code_has_no_mutable_static_data(small, cache, kind):
    solver = _load(small, cache, kind)
    sources = [solver.build.c_path, solver.build.directory / "gn_qp.h", solver.build.header_path]
    offenders = [m.group(0).strip() for path in sources for m in _STATIC_DATA.finditer(path.read_text())]
    assert offenders == [], offenders[:5]
    # the check finds what it looks for
    assert _STATIC_DATA.search("static double lac_x[10];\n") and not _STATIC_DATA.search(
        "static const int a[2] = {1, 2};"
    )


def test_planned_joint_speeds_stay_within_the_limits(small, gn, cache):
    """A target 10 cm away: unconstrained, the first steps would run far above the limits."""
    fast = LacProblem(small.sym, ProblemConfig(horizon=N, velocity_fraction=1e3))
    unlimited = _load(fast, cache)
    q0 = mirrored(HOME)
    req = hold_request(small, q0, shift=np.array([[0.1, 0.0, -0.05], [0.0, -0.1, 0.05]]))
    step = small.max_step()
    free_plan = unlimited.solve(req).q_traj
    assert (np.abs(np.diff(np.vstack([q0, free_plan]), axis=0)) / step).max() > 2.0, "the instance must need the limits"
    for kind in ("gn", "gn-rti"):
        solver = gn if kind == "gn" else _load(small, cache, kind)
        res = solver.solve(req)
        ratio = np.abs(np.diff(np.vstack([q0, res.q_traj]), axis=0)) / step
        assert ratio.max() <= 1.0 + 1e-9, (kind, ratio.max())
        assert solver.last_stats.qp_active > 0 and solver.last_stats.vel_inf <= 1e-9 * step.max()
        assert "violated" not in res.status, res.status


def _status_of(solver, req, weights=None):
    res = solver.solve(req, weights or Weights())
    return res, solver.last_stats.status


def test_converged_statuses_are_successes(small, gn):
    res, status = _status_of(gn, hold_request(small, mirrored(HOME)))
    assert status in (0, 1) and res.success, res.status
    res, status = _status_of(gn, hold_request(small, mirrored(HOME), shift=np.array([[0.01, 0, 0], [0, 0.01, 0]])))
    assert status in (0, 1) and res.success, res.status


def test_both_convergence_statuses_are_reached(small, gn):
    seen = set()
    for req in _moving_requests(small, 40, 3):
        seen.add(_status_of(gn, req)[1])
    assert {0, 1} <= seen, seen


def test_iteration_cap_is_status_2_and_not_a_success(small, cache):
    capped = _load(small, cache, options=SolverOptions(max_iter=1))
    res, status = _status_of(capped, hold_request(small, mirrored(HOME), shift=np.array([[0.05, 0, 0], [0, 0, 0]])))
    assert status == 2 and not res.success and res.status.startswith("Maximum_Iterations_Exceeded"), res.status


def test_an_unreachable_far_target_is_a_non_finite_failure(small, gn):
    """A target at 1e307 m: the cost overflows to inf. It used to come back as status 0, cost inf."""
    req = hold_request(small, mirrored(HOME))
    req = small.request(req.q_current, req.q_commanded, np.full_like(req.target_p, 1e307), req.target_R)
    res, status = _status_of(gn, req)
    assert status == 3 and not res.success and res.status.startswith("Non_Finite_Evaluation"), res.status
    assert np.all(np.isfinite(res.q_traj))


def test_line_search_failure_is_status_4(small, cache):
    """The line search disabled at build time (no trial step taken): every step is refused."""
    broken = _load(small, cache, extra_flags=("-DLAC_MAX_LS=-1",))
    res, status = _status_of(broken, hold_request(small, mirrored(HOME), shift=np.array([[0.02, 0, 0], [0, 0, 0]])))
    assert status == 4 and not res.success and res.status.startswith("Line_Search_Failed"), res.status


def test_qp_cap_is_status_5_with_the_qp_status(small, cache):
    """A QP cap of one working-set change on an update where the rate limits bind."""
    capped = _load(small, cache, extra_flags=("-DLAC_QP_MAX_ITER=1",))
    req = hold_request(small, mirrored(HOME), shift=np.array([[0.1, 0.0, -0.05], [0.0, -0.1, 0.05]]))
    res, status = _status_of(capped, req)
    assert status == 5 and capped.last_stats.qp_status == 1, (status, capped.last_stats.qp_status)
    assert not res.success and res.status.startswith("QP_Failed (iteration cap)"), res.status


def test_a_command_far_outside_the_bounds_is_infeasible(small, gn):
    q = mirrored(HOME)
    req = hold_request(small, q)
    bad = req.q_commanded.copy()
    bad[:, 0] = small.robot.upper[0] + 5 * small.max_step()[0]  # five steps' reach outside the upper bound
    req = small.request(q, bad, req.target_p, req.target_R)
    # Solver.solve finds it before any backend call, and names the joint
    res = gn.solve(req)
    assert not res.success and res.status.startswith("infeasible") and "left_joint_1" in res.status, res.status
    # the C solver finds it too, on its own
    out = gn.backend.solve(np.tile(q, N), small.pack_params(req, Weights()))
    assert gn.last_stats.status == 6 and out.stats.status == 6, "the result carries a copy of the statistics"
    assert not out.success and out.status == "Infeasible" and np.all(np.isfinite(out.x)), out.status


def test_invalid_packed_inputs_are_refused_before_any_evaluation(small, gn):
    """NaN in the parameters, or a negative weight, reach the C solver only through its packed API."""
    backend = gn.backend
    req = hold_request(small, mirrored(HOME))
    p = small.pack_params(req, Weights())
    x0 = np.tile(req.q_current, N)
    for broken in ("nan_target", "negative_weight", "nan_weight", "inf_history"):
        q = p.copy()
        if broken == "nan_target":
            q[3 * small.nq + 1] = np.nan
        elif broken == "negative_weight":
            q[-10 + 1] = -1.0
        elif broken == "nan_weight":
            q[-10 + 3] = np.nan
        else:
            q[0] = np.inf
        out = backend.solve(x0, q)
        assert not out.success and out.status == "Invalid_Input", (broken, out.status)
        assert backend.last_stats.evaluations == 0, broken
        assert np.all(np.isfinite(out.x)), broken  # the plan returned holds q_0


def test_lac_plan_refuses_bad_weights(small, gn):
    """The C entry point lac_plan: a NaN or negative weight gives a non-zero return, never a clamped solve."""
    lib = gn._backend._lib
    dbl = ctypes.POINTER(ctypes.c_double)
    fn = lib.lac_plan
    fn.argtypes = [ctypes.c_void_p, dbl, dbl, dbl, dbl, dbl, ctypes.POINTER(LacStats)]
    fn.restype = ctypes.c_int
    req = hold_request(small, mirrored(HOME))
    q_cmd = np.ascontiguousarray(req.q_commanded.ravel())
    targets = np.ascontiguousarray(small.pack_targets(req).T.ravel())
    out = np.zeros(small.n_variables)
    stats = LacStats()
    for weights, expect in (
        (np.array(Weights().as_tuple()), 0),
        (np.array([1000.0, 1e-3, -1.0, 1.0, 1e-8]), 7),
        (np.array([1000.0, np.nan, 1.0, 1.0, 1e-8]), 7),
    ):
        rc = fn(gn._backend._handle, q_cmd.ctypes.data_as(dbl), targets.ctypes.data_as(dbl),
                weights.ctypes.data_as(dbl), None, out.ctypes.data_as(dbl), ctypes.byref(stats))  # fmt: skip
        assert stats.status == expect and (rc != 0) == (expect != 0), (weights, stats.status, rc)


def _paired_loop(solver, reference, requests):
    """The closed loop of ``solver`` (its plans' first steps enter the history), with ``reference``
    warm-started from its own plans on the same requests: per update, the request, both results
    and both SQP iteration counts."""
    q0 = requests[0].q_current
    history = [q0.copy(), q0.copy(), q0.copy()]
    last = last_ref = None
    rows = []
    for req in requests:
        req = solver.problem.request(req.q_current, np.array(history), req.target_p, req.target_R)
        res = solver.solve(req, Weights(), warm=last, skip_checks=True, evaluate=False)
        it = solver.last_stats.iterations
        ref = reference.solve(req, Weights(), warm=last_ref, skip_checks=True, evaluate=False)
        rows.append((req, res, ref, it, reference.last_stats.iterations))
        # the sweep outruns the flanges at times: a best-effort plan is still the optimum
        assert (res.success or res.best_effort) and (ref.success or ref.best_effort), (res.status, ref.status)
        last, last_ref = res, ref
        history = history[1:] + [res.q_traj[0].copy()]
    return rows


def test_the_secant_correction_changes_the_iterations_not_the_optimum(small, gn, cache):
    """gn's default model (the stage blocks' secant correction, carried from update to update)
    against the plain Gauss-Newton model of a build with -DLAC_SECANT=0, the slow reference, on
    the same requests: the same optimum to the solvers' tolerance, along other iterates."""
    plain = _load(small, cache, extra_flags=("-DLAC_SECANT=0",))
    rows = _paired_loop(gn, plain, _moving_requests(small, 60, 4))
    w = Weights()
    gaps, flange = [], []
    for req, res, ref, _, _ in rows:
        cost, cost_ref = small.evaluate(res.q_traj, req, w)[0], small.evaluate(ref.q_traj, req, w)[0]
        gaps.append(abs(cost - cost_ref) / (1.0 + abs(cost_ref)))
        err, err_ref = small.position_errors(res.q_traj, req.target_p), small.position_errors(ref.q_traj, req.target_p)
        flange.append(np.abs(err - err_ref).max())
    # both stop on a predicted decrease below 1e-6 (1 + |f|) relative (GN_TOL_FINAL): within it.
    # The cost is flat along the self-motion, so the joint plans may differ there by milliradians;
    # the flanges, which the pose term holds, may not.
    assert max(gaps) <= 1e-6, max(gaps)
    assert max(flange) <= 1e-4, max(flange)
    iters, iters_ref = np.array([r[3] for r in rows]), np.array([r[4] for r in rows])
    assert not np.array_equal(iters, iters_ref), "the correction changed no iterate: is it applied at all?"


def test_a_cold_solve_does_not_depend_on_what_the_instance_solved_before(small, cache):
    """The secant correction is carried only into a solve that continues the previous plan."""
    used, fresh = _load(small, cache), _load(small, cache)
    _closed_loop(used, _moving_requests(small, 30, 6))
    req = hold_request(small, mirrored(HOME), shift=np.array([[0.008, 0.0, 0.0], [0.0, 0.006, 0.0]]))
    a, b = used.solve(req), fresh.solve(req)
    assert a.success and b.success, (a.status, b.status)
    # the QP's active-set guess is carried too, which may change rounding, nothing more
    assert np.abs(a.q_traj - b.q_traj).max() <= 1e-9, np.abs(a.q_traj - b.q_traj).max()


def test_a_deadline_past_before_the_first_qp_returns_the_start_as_status_8(small, cache):
    """A deadline that has passed before the first QP: no step is taken, and the plan returned is the
    (feasible) start, bit for bit, reported as usable (status 8, lac_solve_packed returns 0)."""
    late = _load(small, cache, options=SolverOptions(deadline=1e-9))
    assert late.build.directory == _load(small, cache).build.directory, "a deadline must not change the build"
    q = mirrored(HOME)
    res, status = _status_of(late, hold_request(small, q, shift=np.array([[0.004, 0.0, 0.0], [0.0, 0.0, 0.003]])))
    assert status == 8 and late.last_stats.iterations == 0 and late.last_stats.qp_iterations == 0
    assert res.success and res.status.startswith("Deadline_Reached (0 iterations, 1e-09 s)"), res.status
    assert res.deadline_cut  # the result says so in its own field, not only in the text
    assert np.array_equal(res.q_traj, np.tile(q, (N, 1)))  # the cold start: q_current held
    assert np.isfinite(late.last_stats.cost)


def test_a_deadline_cut_solve_keeps_the_limits_and_lowers_the_cost(small, cache):
    """Deadlines that cut updates at whatever iteration the machine reaches: every plan keeps the
    bounds and velocity limits, costs no more than its start, and no more than its cut allows."""
    w = Weights()
    for deadline in (5e-5, 1e-4, 2e-4):
        cut = _load(small, cache, options=SolverOptions(deadline=deadline))
        ref = _load(small, cache)
        seen, late = set(), []
        for req in _moving_requests(small, 12, 8):
            res = cut.solve(req, w)
            st = cut.last_stats
            seen.add(st.status)
            assert st.status in (0, 1, 8) and (res.success or res.best_effort), res.status
            assert res.deadline_cut == (st.status == 8), (res.deadline_cut, st.status)
            assert st.pr_inf <= 1e-12 and st.vel_inf <= 1e-12, (st.pr_inf, st.vel_inf)
            start = small.feasible_plan(np.tile(req.q_current, (N, 1)), req.q_commanded[-1])
            cost, cost_start = small.evaluate(res.q_traj, req, w)[0], small.evaluate(start, req, w)[0]
            assert cost <= cost_start * (1 + 1e-12), (deadline, cost, cost_start)
            best = small.evaluate(ref.solve(req, w).q_traj, req, w)[0]
            assert cost >= best - 1e-6 * (1 + abs(best)), (cost, best)
            if st.status == 8:  # at most one stage evaluation late (an evaluation here takes < 1 ms)
                late += [st.t_total] if st.t_total > deadline + 1e-3 else []
        assert 8 in seen, f"deadline {deadline} s never cut a cold solve: {seen}"
        # the deadline is on the wall clock: one solve of the 12 may meet a stall of this machine
        assert len(late) <= 1, (deadline, late)


def test_a_deadline_that_never_arrives_changes_nothing(small, cache):
    """Bit for bit the plans of the solver without a deadline, along a warm-started loop."""
    requests = _moving_requests(small, 40, 9)
    free = _closed_loop(_load(small, cache), requests)
    generous = _closed_loop(_load(small, cache, options=SolverOptions(deadline=60.0)), requests)
    assert np.array_equal(free, generous)


def test_the_pose_curvature_changes_the_iterations_not_the_optimum(small, gn, cache):
    """The opt-in model (-DLAC_POSE_CURV=1: the stage blocks with the pose term's second-order part)
    against gn's default Gauss-Newton blocks, on the same closed-loop requests: the same optimum to
    the solvers' tolerance, along other iterates."""
    curvature = _load(small, cache, extra_flags=("-DLAC_POSE_CURV=1",))
    rows = _paired_loop(curvature, gn, _moving_requests(small, 60, 5))
    w = Weights()
    for req, res, ref, _, _ in rows:
        cost, cost_ref = small.evaluate(res.q_traj, req, w)[0], small.evaluate(ref.q_traj, req, w)[0]
        assert abs(cost - cost_ref) <= 1e-6 * (1.0 + abs(cost_ref)), (cost, cost_ref)
        err, err_ref = small.position_errors(res.q_traj, req.target_p), small.position_errors(ref.q_traj, req.target_p)
        assert np.abs(err - err_ref).max() <= 1e-4
    iters, iters_ref = np.array([r[3] for r in rows]), np.array([r[4] for r in rows])
    assert not np.array_equal(iters, iters_ref), "the pose curvature changed no iterate: is it in the model?"


def test_an_indefinite_pose_curvature_is_dropped_and_the_solve_goes_on(small, cache):
    """With the opt-in pose curvature (-DLAC_POSE_CURV=1): targets out of reach leave large pose
    residuals, whose second-order part makes the model indefinite: the QP says so, the solve drops
    the pose curvature and converges to the optimum of
    the Gauss-Newton blocks alone (the default build). Near the targets it is kept."""
    hooked = _load(small, cache, extra_flags=("-DLAC_POSE_CURV=1", "-DLAC_TEST_HOOKS"))
    no_curvature = _load(small, cache)
    drops = hooked._backend._lib.lac_test_pose_curvature_drops
    drops.argtypes, drops.restype = [ctypes.c_void_p], ctypes.c_int
    handle, w, q0 = hooked._backend._handle, Weights(), mirrored(HOME)
    near = hold_request(small, q0, shift=np.full((2, 3), 1e-3))
    hooked.solve(near, w)
    assert hooked.last_stats.status in (0, 1) and drops(handle) == 0
    for offset in ([0.1, 0.0, 0.0], [0.0, 0.0, 0.1]):
        req = hold_request(small, q0, shift=np.array([offset, offset]))
        before = drops(handle)
        res, ref = hooked.solve(req, w), no_curvature.solve(req, w)
        assert drops(handle) == before + 1, offset
        assert hooked.last_stats.status in (0, 1), res.status  # converged, not QP_Failed
        cost, ref_cost = small.evaluate(res.q_traj, req, w)[0], small.evaluate(ref.q_traj, req, w)[0]
        assert abs(cost - ref_cost) <= 1e-8 * (1 + abs(ref_cost)), (cost, ref_cost)


def test_a_deadline_is_refused_where_it_means_nothing(small, cache):
    from lac_casadi.errors import InputError, LacError

    for bad in (0.0, -1e-3, float("nan"), float("inf"), True, "1 ms"):
        with pytest.raises(LacError, match="SolverOptions.deadline"):
            SolverOptions(deadline=bad)
    with pytest.raises(InputError, match="generated gn kinds"):
        _load(small, cache, "sqp", options=SolverOptions(deadline=1e-3))
    with pytest.raises(InputError, match="generated gn kinds"):
        small.solver("ipopt", options=SolverOptions(deadline=1e-3))


def test_an_indefinite_correction_is_dropped_and_the_solve_goes_on(small, cache):
    """A secant correction that makes the QP's Hessian indefinite (planted with a test-hook build:
    -1e6 I in every stage block, used from the first QP of the next, warm-started solve) is
    dropped, and the solve converges to the plan of a solver without it."""
    hooked = _load(small, cache, extra_flags=("-DLAC_TEST_HOOKS",))
    lib, handle = hooked._backend._lib, hooked._backend._handle
    plant, drops = lib.lac_test_plant_correction, lib.lac_test_correction_drops
    plant.argtypes, plant.restype = [ctypes.c_void_p, ctypes.c_double], None
    drops.argtypes, drops.restype = [ctypes.c_void_p], ctypes.c_int
    plain = _load(small, cache)
    requests, w = _moving_requests(small, 3, 12), Weights()
    first = hooked.solve(requests[0], w)
    assert hooked.last_stats.status in (0, 1) and drops(handle) == 0, first.status
    plant(handle, -1e6)
    res = hooked.solve(requests[1], w, warm=first)
    # the planted correction is dropped at the first QP; corrections learnt later in this solve, used
    # from then on at every QP (the plain model counts as poor here), may be dropped again
    assert drops(handle) >= 1, (hooked.last_stats.status, hooked.last_stats.qp_status)
    assert hooked.last_stats.status in (0, 1), res.status  # converged, not QP_Failed
    ref = plain.solve(requests[1], w, warm=plain.solve(requests[0], w))
    cost, ref_cost = small.evaluate(res.q_traj, requests[1], w)[0], small.evaluate(ref.q_traj, requests[1], w)[0]
    assert abs(cost - ref_cost) <= 1e-6 * (1 + abs(ref_cost)), (cost, ref_cost)
    assert np.abs(res.q_traj - ref.q_traj).max() <= 1e-4


def test_one_slow_measurement_does_not_stop_every_later_solve(small, cache):
    """The deadline's reserves come from measured times. One slow measurement (a preempted thread)
    may cut the next solves before their first QP, which measure nothing; the reserves must still
    shrink back, so that the solves iterate and converge again within a few updates."""
    hooked = _load(small, cache, options=SolverOptions(deadline=2e-2), extra_flags=("-DLAC_TEST_HOOKS",))
    set_reserves = hooked._backend._lib.lac_test_set_reserves
    set_reserves.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double]
    set_reserves.restype = None
    requests = _moving_requests(small, 30, 11)
    w, last = Weights(), None
    for req in requests[:5]:
        last = hooked.solve(req, w, warm=last)
    set_reserves(hooked._backend._handle, 0.5, 0.5, 0.5)  # 0.5 s each, against a 20 ms deadline
    statuses, iterations = [], []
    for req in requests[5:]:
        last = hooked.solve(req, w, warm=last)
        statuses.append(hooked.last_stats.status)
        iterations.append(hooked.last_stats.iterations)
        assert last.success or last.best_effort, last.status  # a cut plan: usable, maybe short of the target
    assert statuses[0] == 8 and iterations[0] == 0, (statuses, iterations)  # the reserves were taken
    # halved at each solve that cannot measure them, they fit the deadline after log2(500 / 20) ~ 5
    # solves: from then on the solves iterate again (one may be cut early by a real stall of this
    # machine, which the wall clock counts), and most converge
    assert sum(it == 0 for it in iterations[8:]) <= 1, f"{statuses} {iterations}"
    assert sum(s in (0, 1) for s in statuses[8:]) > len(statuses[8:]) / 2, f"{statuses} {iterations}"


# --- the limits checked in C: the Solver's fast path against its own reference --------------


class _ReferenceChecks(BackendBase):
    """A gn backend with Backend.checks_limits off: Solver.solve projects each guess and reduces
    the plan's limits in numpy, as it does for every in-process kind."""

    uses_multipliers = False
    checks_limits = False

    def __init__(self, inner):
        self.inner, self.params = inner, inner.params

    @property
    def last_stats(self):
        return self.inner.last_stats

    def solve(self, x0, p, warm=None):
        return self.inner.solve(x0, p, warm)

    def position_errors(self, x):
        return self.inner.position_errors(x)


def _awkward_requests(problem, seed):
    """Warm updates that bind the rate limits, cold starts far from the last command, a start just
    outside a bound (the first step clips it back), one no step can bring back, and warm updates after it."""
    reqs = _moving_requests(problem, 60, seed)
    lo, _ = problem.bounds()
    s = problem.max_step()
    q = mirrored(HOME)
    base = hold_request(problem, q)
    j = problem.robot.joint_names.index("right_joint_2")
    far = problem.request(q + 4 * s, q, base.target_p, base.target_R)
    near = q.copy()
    near[j] = lo[j] - 0.5 * s[j]
    outside = q.copy()
    outside[j] = lo[j] - 5 * s[j]
    extra = [far, problem.request(near, near, base.target_p, base.target_R)]
    extra += [problem.request(outside, outside, base.target_p, base.target_R), far]
    return reqs[:30] + extra + reqs[30:]


def _fast_and_reference(small, cache, requests):
    """Each request solved by two instances of one library, one through each path, warm-started on its own plans."""
    fast = _load(small, cache)
    reference = Solver(small, "gn", "horizon", SolverOptions(), backend=_ReferenceChecks(_load(small, cache).backend))
    projections = {"fast": 0, "reference": 0}
    lo, hi = small.bounds()
    s = small.max_step()
    out = []
    warm = {"fast": None, "reference": None}
    for req in requests:
        pair = {}
        for name, solver in (("fast", fast), ("reference", reference)):
            calls = []
            original = small.feasible_plan
            small.feasible_plan = lambda *a, _c=calls, _f=original: _c.append(1) or _f(*a)
            try:
                res = solver.solve(req, Weights(), warm=warm[name], skip_checks=True, evaluate=False)
            finally:
                del small.feasible_plan
            projections[name] += len(calls)
            pair[name] = res
            warm[name] = res if res.success or res.best_effort else warm[name]
            if name == "fast" and not res.status.startswith("infeasible"):
                # the excess the C solve reports is the numpy reduction of the plan it returned
                q, st = res.q_traj, solver.last_stats
                bounds = max(0.0, float(np.max(np.maximum(lo - q, q - hi))))
                steps = np.abs(np.diff(q, axis=0, prepend=req.q_commanded[-1][None]))
                assert st.pr_inf == bounds and st.vel_inf == max(0.0, float(np.max(steps - s))), req
        out.append(pair)
    return out, projections


def test_limits_checked_in_c_give_the_plans_and_statuses_of_the_numpy_checks(small, cache):
    pairs, projections = _fast_and_reference(small, cache, _awkward_requests(small, 7))
    statuses = [p["fast"].status for p in pairs]
    for p in pairs:
        f, r = p["fast"], p["reference"]
        assert np.array_equal(f.q_traj, r.q_traj), (f.status, r.status)
        assert (f.status, f.success, f.best_effort, f.iterations) == (r.status, r.success, r.best_effort, r.iterations)
    # the sequence reached what it is for, and the two paths differ where they should
    assert any(s.startswith("infeasible") for s in statuses) and any("Solve_Succeeded" in s for s in statuses)
    assert projections["reference"] == len(pairs), "the reference path projects every guess"
    infeasible = sum(s.startswith("infeasible") for s in statuses)
    assert projections["fast"] == infeasible, "the fast path projects only where no C solve runs"
