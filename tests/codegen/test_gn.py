"""The generated banded Gauss-Newton SQP (kinds gn and gn-rti) against the slow references.

The fused stage function against the MX stage functions and CasADi's automatic
derivatives; the converged solver against Ipopt (same local optimum); the
active-set QP with bounds that bind; one gn-rti step against one step of
CasADi's sqpmethod with DAQP; and the failure contract (never an exception).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import ELBOWS_2CM, HOME, NEAR_SINGULAR, hold_request, mirrored

from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import PORTABLE_FLAGS
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights
from lac_casadi.nlp.solvers import horizon_reference

N = 5


@pytest.fixture(scope="module")
def small(sym):
    return LacProblem(sym, ProblemConfig(horizon=N))


@pytest.fixture(scope="module")
def gn_cache(generated_cache):
    """The session's shared cache: the fuzz and the hardening tests reuse these builds."""
    return generated_cache


@pytest.fixture(scope="module")
def gn(small, gn_cache):
    return load_solver(small, "gn", SolverOptions(), out=gn_cache, progress=False, log=False)


@pytest.fixture(scope="module")
def gn_rti(small, gn_cache):
    return load_solver(small, "gn-rti", SolverOptions(), out=gn_cache, progress=False, log=False)


def _configs(problem, rng, n):
    """Configurations near the home pose, near contact and near the elbow singularity."""
    robot = problem.robot
    base = [mirrored(HOME), mirrored(ELBOWS_2CM), mirrored(NEAR_SINGULAR)]
    while len(base) < n:
        q = mirrored(HOME) + rng.normal(scale=0.5, size=robot.nq)
        base.append(np.clip(q, robot.lower + 0.05, robot.upper - 0.05))
    return base[:n]


@pytest.mark.parametrize("form", ["per-capsule", "paper"])
def test_fused_stage_equals_the_mx_stage_and_its_derivatives(sym, rng, form):
    problem = LacProblem(sym, ProblemConfig(horizon=2, collision_form=form))
    fused, stage = problem.fused_stage(), problem.stage
    qs = ca.MX.sym("q", problem.nq)
    w = np.array([1000.0, 1e-3, 1.0, 1.0, 0.0])
    sw = np.sqrt(w)
    checked_collision = False
    for q in _configs(problem, rng, 8):
        req = hold_request(problem, q + rng.normal(scale=0.05, size=problem.nq))
        target = problem.pack_targets(req)[:, 0]
        f, g, H = (np.asarray(v) for v in fused.evaluate(q, target, w, sw))
        ref_f = float(stage.cost(q, q, q, q, target, w))  # q1 = q2 = q3 = q: no jerk
        ref_g = np.asarray(ca.Function("g", [qs], [ca.gradient(stage.cost(qs, q, q, q, target, w), qs)])(q))
        ref_H = np.tril(np.asarray(stage.hessian(q, target, sw)))
        assert abs(f.item() - ref_f) <= 1e-12 * max(1.0, abs(ref_f))
        assert float(fused.value(q, target, w)) == pytest.approx(ref_f, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(g.ravel(), ref_g.ravel(), rtol=1e-8, atol=1e-9 * np.abs(ref_g).max())
        np.testing.assert_allclose(H, ref_H, rtol=1e-8, atol=1e-10 * np.abs(ref_H).max())
        # the closed-form distance gradients carry the collision term: check where it pulls
        w4 = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        g4 = np.asarray(fused.evaluate(q, target, w4, np.sqrt(w4))[1]).ravel()
        ref_g4 = np.asarray(ca.Function("g", [qs], [ca.gradient(stage.cost(qs, q, q, q, target, w4), qs)])(q)).ravel()
        if np.abs(ref_g4).max() > 1e-6:
            checked_collision = True
            np.testing.assert_allclose(g4, ref_g4, rtol=1e-7, atol=1e-9 * np.abs(ref_g4).max())
    assert checked_collision, "no configuration exercised the collision gradient"


def test_pose_curvature_is_the_exact_hessian_of_the_pose_term_less_its_gauss_newton_block(sym, rng):
    problem = LacProblem(sym, ProblemConfig(horizon=2))
    fused, stage = problem.fused_stage(), problem.stage
    largest = 0.0
    for w1 in (1000.0, 3.0):
        w = np.array([w1, 1e-3, 1.0, 1.0, 1e-8])  # the other weights must not enter S
        only_pose = np.array([w1, 0.0, 0.0, 0.0, 0.0])
        for q in _configs(problem, rng, 6):
            req = hold_request(problem, q + rng.normal(scale=0.3, size=problem.nq))  # targets out of reach
            target = problem.pack_targets(req)[:, 0]
            S = np.asarray(fused.pose_curvature(q, target, w))
            exact = np.asarray(stage.exact_hessian(q, target, only_pose))
            gn = np.asarray(stage.hessian(q, target, np.sqrt(only_pose)))
            ref = np.tril(exact - gn)
            assert np.array_equal(S, np.tril(S)), "only the lower triangle is written"
            np.testing.assert_allclose(S, ref, rtol=1e-8, atol=1e-10 * np.abs(exact).max())
            largest = max(largest, float(np.abs(ref).max() / np.abs(np.tril(gn)).max()))
    # the second-order part is not negligible at these residuals, so the comparison says something
    assert largest > 1e-2


def test_pose_curvature_covers_only_the_arms_whose_pose_error_is_beyond_the_gate(sym, rng):
    """An arm within POSE_CURVATURE_GATE of its target adds nothing to S; an arm beyond it adds its
    whole second-order part. Reference: the exact Hessian less the Gauss-Newton block, with the
    gated arm's target moved onto its flange (a zero residual has no second-order part)."""
    from lac_casadi.nlp.stages import POSE_CURVATURE_GATE as gate

    problem = LacProblem(sym, ProblemConfig(horizon=2))
    fused, stage = problem.fused_stage(), problem.stage
    w = np.array([1000.0, 1e-3, 1.0, 1.0, 1e-8])
    only_pose = np.array([1000.0, 0.0, 0.0, 0.0, 0.0])
    direction = np.array([0.6, -0.48, 0.64])  # a unit vector

    def second_order(q, shift):
        target = problem.pack_targets(hold_request(problem, q, shift=shift))[:, 0]
        exact = np.asarray(stage.exact_hessian(q, target, only_pose))
        return np.tril(exact - np.asarray(stage.hessian(q, target, np.sqrt(only_pose)))), exact, target

    for q in _configs(problem, rng, 4):
        far, near, beyond = 0.05 * direction, 0.4 * gate * direction, 1.5 * gate * direction
        S_none = np.asarray(fused.pose_curvature(q, second_order(q, [near, -near])[2], w))
        assert not S_none.any(), "both arms within the gate: no second-order part"
        for shifts, gated in (([far, near], [far, 0 * near]), ([near, far], [0 * near, far]), ([beyond, far], None)):
            ungated, exact, target = second_order(q, shifts)
            ref = ungated if gated is None else second_order(q, gated)[0]
            S = np.asarray(fused.pose_curvature(q, target, w))
            np.testing.assert_allclose(S, ref, rtol=1e-8, atol=1e-10 * np.abs(exact).max())
            if gated is not None:  # the near arm's own part is there to leave out
                assert np.abs(ungated - ref).max() > 1e-6 * np.abs(ref).max()
        # an orientation error counts too: ||R - R_d||_F^2 / 8 = (1 - cos a) / 2 for a rotation by a,
        # against the gate's gate^2 / pose_length, i.e. a above about 2 gate / sqrt(pose_length)
        threshold = 2 * gate / np.sqrt(problem.config.pose_length)
        for angle, open_ in ((0.4 * threshold, False), (3.0 * threshold, True)):
            req = hold_request(problem, q)
            c, s_ = np.cos(angle), np.sin(angle)
            turn = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])
            R = np.array(req.target_R)
            R[:, 0] = R[:, 0] @ turn  # the first arm's targets turned, the second's on its flange
            target = problem.pack_targets(problem.request(q, q, req.target_p, R))[:, 0]
            S = np.asarray(fused.pose_curvature(q, target, w))
            exact = np.asarray(stage.exact_hessian(q, target, only_pose))
            ref = np.tril(exact - np.asarray(stage.hessian(q, target, np.sqrt(only_pose))))
            if open_:
                assert np.abs(ref).max() > 0
                np.testing.assert_allclose(S, ref, rtol=1e-8, atol=1e-10 * np.abs(exact).max())
            else:
                assert not S.any(), angle


def _rollout_requests(problem, n, seed):
    """Requests with moving targets and a moving history, and shifted initial guesses."""
    rng = np.random.default_rng(seed)
    robot = problem.robot
    out = []
    while len(out) < n:
        q0 = np.clip(mirrored(HOME) + rng.normal(scale=0.3, size=robot.nq), robot.lower + 0.4, robot.upper - 0.4)
        if np.asarray(problem.sym.capsule_distances(q0)).min() < 0.05:
            continue
        v = rng.normal(scale=0.2, size=robot.nq) * problem.config.dt
        hist = np.array([q0 - k * v for k in (2, 1, 0)])
        base = hold_request(problem, q0)
        ramp = np.linspace(1, problem.horizon, problem.horizon)[:, None, None] / problem.horizon
        drift = base.target_p + ramp * rng.uniform(-0.02, 0.02, (2, 3))
        out.append(problem.request(q0, hist, drift, base.target_R))
    return out


def _ipopt_reference(problem):
    """In-process Ipopt with the exact Hessian: with the Gauss-Newton one it converges only linearly
    and, on the N = 30 rollout, ended at its iteration cap short of gn's optimum."""
    options = SolverOptions(hessian="exact", tol=1e-9, max_iter=500, warm_start=False)
    return horizon_reference(problem, options, "test_ref")


def test_gn_reaches_the_ipopt_optimum(small, gn):
    fns, ref = small.horizon_functions(), _ipopt_reference(small)
    worst = 0.0
    for req in _rollout_requests(small, 8, 3):
        p = small.pack_params(req, Weights())
        x0 = np.tile(req.q_current, N)
        res = gn.solve(req, Weights())
        assert res.success, res.status
        ref_out = ref.solve(x0, p)
        x_ref = ref_out.x
        assert ref_out.success and ref_out.status == "Solve_Succeeded", ref_out.status
        f_gn, f_ref = float(fns.cost(res.q_traj.reshape(-1), p)), float(fns.cost(x_ref, p))
        worst = max(worst, abs(f_gn - f_ref) / abs(f_ref))
        assert np.abs(res.q_traj.reshape(-1) - x_ref).max() < 1e-3
    assert worst < 1e-6, worst


def test_gn_active_set_with_binding_joint_limits(small, gn, robot):
    """The targets need the elbows beyond their limits: the optimum lies on the bounds, as Ipopt's does."""
    q_star = mirrored(HOME)
    elbows = [robot.joint_names.index(n) for n in robot.joint_names if n.endswith("joint_4")]
    assert elbows, robot.joint_names
    for j in elbows:
        q_star[j] = robot.lower[j] - 0.15
    req = hold_request(small, q_star)
    q0 = np.clip(q_star, robot.lower, robot.upper)
    req = small.request(q0, q0, req.target_p, req.target_R)
    weights = Weights(joint_limits=0.0)
    res = gn.solve(req, weights)
    lo, _ = small.bounds()
    at_bound = np.isclose(res.q_traj[:, elbows], lo[elbows], atol=1e-12)
    assert at_bound.all(), res.q_traj[:, elbows] - lo[elbows]
    assert res.lam_x is not None and np.all(res.lam_x[:, elbows] < 0), "lower-bound multipliers are negative"
    p = small.pack_params(req, weights)
    fns, ref = small.horizon_functions(), _ipopt_reference(small)
    ref_out = ref.solve(np.tile(q0, N), p)
    x_ref = ref_out.x
    assert ref_out.success and ref_out.status == "Solve_Succeeded", ref_out.status
    f_gn, f_ref = float(fns.cost(res.q_traj.reshape(-1), p)), float(fns.cost(x_ref, p))
    assert abs(f_gn - f_ref) / abs(f_ref) < 1e-6, (f_gn, f_ref)


def test_gn_rti_step_equals_one_sqpmethod_step(small, gn_rti):
    """One gn-rti update is the Gauss-Newton QP step of CasADi's sqpmethod + DAQP (no line search)."""
    ref = small.solver("rti", "horizon", SolverOptions())
    for req in _rollout_requests(small, 4, 11):
        a, b = gn_rti.solve(req), ref.solve(req)
        assert a.success and b.success, (a.status, b.status)
        assert a.iterations == b.iterations == 1
        step = np.abs(b.q_traj - req.q_current).max()
        # the same QP step up to DAQP's tolerances and gn's 1e-10 relative diagonal shift
        assert np.abs(a.q_traj - b.q_traj).max() <= 1e-6 * step, (np.abs(a.q_traj - b.q_traj).max(), step)


def test_gn_stats_split_the_time(small, gn):
    req = _rollout_requests(small, 1, 5)[0]
    gn.solve(req)
    st = gn.last_stats
    assert st.iterations >= 1 and st.qp_iterations >= st.iterations and st.evaluations >= 1
    assert 0 < st.t_eval < st.t_total and 0 < st.t_qp < st.t_total
    assert st.t_eval + st.t_qp <= st.t_total


def test_gn_never_raises_on_bad_numbers(small, gn, gn_rti):
    """NaN inside the C solver (a corrupted parameter vector): refused as invalid input, no NaN returned."""
    req = _rollout_requests(small, 1, 7)[0]
    for solver in (gn, gn_rti):
        x0 = np.tile(req.q_current, N)
        p = small.pack_params(req, Weights())
        p[3 * small.nq + 2] = np.nan
        out = solver.backend.solve(x0, p)
        assert not out.success and out.status == "Invalid_Input" and np.all(np.isfinite(out.x)), out.status
        res = solver.solve(req)  # and the next good call works
        assert res.success, res.status


def test_portable_and_native_builds_agree(small, gn, gn_cache):
    portable = load_solver(small, "gn", SolverOptions(), out=gn_cache, flags=PORTABLE_FLAGS, log=False, progress=False)
    assert portable.build.directory != gn.build.directory
    assert "-march=native" in gn.build.meta["flags"] and "cpu" in gn.build.meta["settings"]
    for req in _rollout_requests(small, 3, 13):
        a, b = gn.solve(req), portable.solve(req)
        np.testing.assert_allclose(a.q_traj, b.q_traj, atol=1e-7)


def test_c_program_prints_the_gn_plan(small, gn, tmp_path):
    """examples/c/plan_once.c against the gn library's lac_plan.h: the plan Python gets."""
    import shutil
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    cc = shutil.which("cc") or shutil.which("gcc")
    d = gn.build.directory
    exe = tmp_path / "plan_once"
    subprocess.run(
        [cc, "-O2", "-Wall", "-I", str(d), str(root / "examples" / "c" / "plan_once.c"), str(gn.build.so_path)]
        + [f"-Wl,-rpath,{d}", "-lm", "-o", str(exe)],
        check=True,
        capture_output=True,
        text=True,
    )
    weights = Weights(collision=2.0, jerk=2e-8)
    for req in _rollout_requests(small, 2, 24):
        expected = gn.solve(req, weights)
        numbers = np.concatenate(
            [req.q_commanded.ravel(), small.pack_targets(req).T.ravel(), weights.as_tuple(), np.tile(req.q_current, N)]
        )
        inp = tmp_path / "input.txt"
        inp.write_text(" ".join(repr(float(v)) for v in numbers))
        out = subprocess.run([str(exe), str(inp)], capture_output=True, text=True, check=True, timeout=60)
        lines = out.stdout.strip().splitlines()
        assert lines[0].startswith("status 0") or lines[0].startswith("status 1"), lines[0]
        plan = np.array([[float(v) for v in line.split()] for line in lines[1:]])
        np.testing.assert_allclose(plan, expected.q_traj, atol=1e-12)


def test_gn_converges_on_a_long_horizon_with_warm_starts(sym, gn_cache):
    """N = 30: the self-motion of the late stages is nearly flat for the Gauss-Newton model; the damped
    solver still converges, warm-started update after update, to the optimum of a converged Ipopt."""
    from lac_casadi.experiments.bench import bench_start_and_targets
    from lac_casadi.nlp import rollout

    problem = LacProblem(sym, ProblemConfig(horizon=30))
    solver = load_solver(problem, "gn", out=gn_cache, progress=False, log=False)
    calls = []
    backend_solve = solver.backend.solve

    def recording(x0, p, warm=None):
        out = backend_solve(x0, p, warm)
        calls.append((np.array(x0), np.array(p), out.x.copy(), out.stats.status))
        return out

    solver.backend.solve = recording
    q0, targets = bench_start_and_targets(problem)
    run = rollout(problem, solver, q0, targets, 12)
    assert run.success_rate == 1.0
    fns, ref = problem.horizon_functions(), _ipopt_reference(problem)
    for x0, p, x_gn, status in calls[4::4]:
        assert status in (0, 1)
        ref_out = ref.solve(x0, p)
        assert ref_out.success and ref_out.status == "Solve_Succeeded", ref_out.status
        x_ref = ref_out.x
        f_gn, f_ref = float(fns.cost(x_gn, p)), float(fns.cost(x_ref, p))
        assert abs(f_gn - f_ref) / abs(f_ref) < 1e-6, (f_gn, f_ref)


def test_shift_plan_continues_with_zero_jerk():
    from lac_casadi.nlp import shift_plan

    k = np.arange(6.0)[:, None]
    quadratic = 0.3 + 0.1 * k - 0.02 * k**2 + np.zeros((1, 2))  # third differences vanish
    shifted = shift_plan(quadratic[:5])
    np.testing.assert_allclose(shifted, quadratic[1:6], atol=1e-14)
    np.testing.assert_array_equal(shift_plan(quadratic[:5], extrapolate=False)[-1], quadratic[4])
    np.testing.assert_allclose(shift_plan(quadratic[:2])[-1], 2 * quadratic[1] - quadratic[0])
    np.testing.assert_array_equal(shift_plan(quadratic[:1]), quadratic[:1])
