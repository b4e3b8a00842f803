"""Bad input to the NLP raises LacError before any solve; the result types hold what they promise."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import HOME, coal_pair_distances, hold_request, mirrored, pinocchio_manipulability

from lac_casadi import LacError
from lac_casadi.errors import InputError
from lac_casadi.nlp import Backend, NlpBackend, PlanRequest, Solver, SolverOptions, Weights


@pytest.fixture(scope="module")
def base(problem):
    return hold_request(problem, mirrored(HOME))


@pytest.mark.parametrize("field", ["q_current", "q_commanded", "target_p", "target_R"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises_before_solving(problem, base, field, bad):
    args = {f: getattr(base, f).copy() for f in ("q_current", "q_commanded", "target_p", "target_R")}
    args[field].flat[3] = bad
    with pytest.raises(InputError, match=f"{field} contains NaN or inf"):
        problem.request(**args)
    # A PlanRequest built by hand is checked again inside solve(), before the solver runs.
    solver = problem.solver("sqp", "horizon")
    with pytest.raises(InputError, match=f"{field} contains NaN or inf"):
        solver.solve(PlanRequest(**args))


@pytest.mark.parametrize(
    "field, shape",
    [("q_current", (13,)), ("q_commanded", (2, 14)), ("target_p", (10, 2, 4)), ("target_R", (9, 2, 3, 3))],
)
def test_wrong_shape_shows_both_shapes(problem, base, field, shape):
    args = {f: getattr(base, f) for f in ("q_current", "q_commanded", "target_p", "target_R")}
    args[field] = np.zeros(shape)
    with pytest.raises(InputError, match=re.escape(f"{field} has shape {shape}, expected (")):
        problem.request(**args)


def test_quaternion_targets(problem, base):
    from lac_casadi.nlp.problem import matrix_to_quat

    quat = np.array([[matrix_to_quat(R) for R in step] for step in base.target_R])
    req = problem.request(base.q_current, base.q_commanded, base.target_p, target_quat=quat)
    assert np.allclose(req.target_R, base.target_R, atol=1e-12)
    with pytest.raises(InputError, match="unit quaternions"):
        problem.request(base.q_current, base.q_commanded, base.target_p, target_quat=2 * quat)
    with pytest.raises(InputError, match="exactly one of target_R"):
        problem.request(base.q_current, base.q_commanded, base.target_p)


def test_not_a_rotation(problem, base):
    R = base.target_R.copy()
    R[0, 0] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(InputError, match="rotation matrices"):
        problem.request(base.q_current, base.q_commanded, base.target_p, R)


def test_held_targets_and_rest_history_broadcast(problem, base):
    req = problem.request(base.q_current, base.q_current, base.target_p[0], base.target_R[0])
    assert req.q_commanded.shape == (3, 14) and req.target_p.shape == (problem.horizon, 2, 3)


def test_bad_solver_names(problem):
    with pytest.raises(InputError, match="unknown solver method 'snopt'; valid methods are: ipopt, sqp, rti, slsqp"):
        problem.solver("snopt")
    with pytest.raises(InputError, match="unknown formulation 'tree'"):
        problem.solver("ipopt", "tree")


def test_input_errors_are_lac_errors():
    """Existing ``except LacError`` handlers keep catching invalid input."""
    assert issubclass(InputError, LacError) and issubclass(InputError, ValueError)


def test_backends_implement_the_protocol(problem):
    for method, formulation in (("ipopt", "horizon"), ("sqp", "horizon"), ("slsqp", "sequential")):
        backend = problem.solver(method, formulation).backend
        assert isinstance(backend, NlpBackend) and isinstance(backend, Backend)
        assert backend.params is None and backend.last_stats is None and backend.position_errors(None) is None
    assert problem.solver("sqp").backend.uses_step_multipliers and problem.solver("sqp").last_stats is None


def test_a_backend_without_the_protocol_is_refused(problem):
    class Bare:
        def solve(self, x0, p, warm=None):
            return None

    with pytest.raises(InputError, match="Bare does not implement lac_casadi.nlp.backend.Backend"):
        Solver(problem, "sqp", "horizon", SolverOptions(), backend=Bare())


def test_solve_rejects_raw_arrays_and_bad_weights(problem, base):
    solver = problem.solver("sqp", "horizon")
    with pytest.raises(InputError, match="PlanRequest"):
        solver.solve(base.q_current)
    with pytest.raises(InputError, match="Weights"):
        solver.solve(base, weights=(1, 1, 1, 1, 1))


def test_result_is_typed_and_complete(problem, base):
    res = problem.solver("sqp", "horizon").solve(base, Weights())
    N = problem.horizon
    assert res.q_traj.shape == (N, 14)
    assert res.success and isinstance(res.status, str) and res.iterations >= 0 and res.wall_time > 0
    assert set(res.terms) == set(res.paper_terms) == {"pose", "manipulability", "joint_limits", "collision", "jerk"}
    # the reported cost is the objective the NLP minimised, evaluated through the horizon functions
    fns = problem.horizon_functions()
    nlp_cost = float(fns.cost(res.q_traj.reshape(-1), problem.pack_params(base, Weights())))
    assert res.cost == pytest.approx(nlp_cost, rel=1e-10)
    m = res.metrics
    assert m.mu.shape == (N, 2) and m.min_distance.shape == (N,) and m.joint_margin.shape == (N,)
    assert m.position_error.shape == (N, 2) and m.orientation_error.shape == (N, 2)
    # the metrics and the method's manipulability term against Pinocchio's Jacobian and coal
    mu = np.array([pinocchio_manipulability(problem.robot, q) for q in res.q_traj])
    np.testing.assert_allclose(m.mu, mu, rtol=1e-9)
    assert res.paper_terms["manipulability"] == pytest.approx(np.sum(1 / mu**2), rel=1e-9)
    d = np.array([coal_pair_distances(problem.robot, q).min() for q in res.q_traj])
    np.testing.assert_allclose(m.min_distance, d, rtol=0, atol=1e-9)
    assert "horizon/sqp" in res.summary()


def test_params_packed_in_place_equal_the_reference_layout(problem, base):
    """The hot path's in-place packing gives exactly the documented layout: history, targets (per arm
    position then column-major rotation, stage by stage), weights and their square roots."""
    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(problem.horizon, problem.n_arms, 3, 3)))[0]
    req = problem.request(base.q_current, base.q_commanded, base.target_p + 0.01, R)
    w = problem.pack_weights(Weights())
    expected = np.concatenate([req.q_commanded.ravel(), problem.pack_targets(req).T.ravel(), w])
    buf = np.full(problem.n_params, np.nan)
    out = problem.pack_params_with(req, w, buf)
    assert out is buf and np.array_equal(buf, expected)
    assert np.array_equal(problem.pack_params(req, Weights()), expected)
