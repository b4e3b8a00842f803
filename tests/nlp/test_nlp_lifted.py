"""The library peers (fatrop, sqpmethod + HPIPM) on the state-lifted form reach the horizon NLP's optimum,
and the sequential formulation's stable smoothing term."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HOME, hold_request, mirrored

from lac_casadi import LacError
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights
from lac_casadi.nlp.lifted import lift, unlift

N = 3


@pytest.fixture(scope="module")
def small(sym):
    return LacProblem(sym, ProblemConfig(horizon=N))


def test_lift_and_unlift_round_trip(rng):
    hist, plan = rng.normal(size=(3, 14)), rng.normal(size=(N, 14))
    z = lift(hist, plan)
    assert z.shape == ((N + 1) * 3 * 14 + N * 14,)
    assert np.array_equal(unlift(z, 14, N), plan)
    assert np.array_equal(z[: 3 * 14], np.concatenate([hist[2], hist[1], hist[0]]))  # x_0 = (q_0, q_-1, q_-2)


@pytest.mark.parametrize("method", ["sqp-hpipm", "fatrop"])
def test_library_peers_reach_ipopts_optimum(small, method):
    """From the same start, each peer ends at the cost tight Ipopt reaches (Ipopt's status checked), on an
    instance where nothing binds and one where the velocity limits bind; the plans keep the limits."""
    ipopt = small.solver("ipopt", options=SolverOptions(tol=1e-10, max_iter=500))
    peer = small.solver(method, options=SolverOptions(tol=1e-10, max_iter=200))
    fns = small.horizon_functions()
    for shift in ([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]], [[0.1, 0.0, -0.05], [0.0, -0.1, 0.05]]):
        req = hold_request(small, mirrored(HOME), shift=np.array(shift))
        ref = ipopt.solve(req)
        assert ref.status.split(";")[0] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"), ref.status
        res = peer.solve(req)
        assert not res.status.startswith("solver error"), res.status
        p = small.pack_params(req, Weights())
        f_ref, f_peer = float(fns.cost(ref.q_traj.ravel(), p)), float(fns.cost(res.q_traj.ravel(), p))
        assert abs(f_peer - f_ref) <= 1e-6 * abs(f_ref), (method, f_peer, f_ref, res.status)
        steps = np.abs(np.diff(np.vstack([req.q_commanded[-1], res.q_traj]), axis=0)) / small.max_step()
        assert steps.max() <= 1 + 1e-6


def test_library_peers_solve_the_horizon_formulation_only(small):
    with pytest.raises(LacError, match="horizon formulation only"):
        small.solver("fatrop", "sequential")


def test_sequential_step_cost_is_the_acceleration_term(sym, rng):
    """The one-step NLP with the default smoothing: its cost is the stage cost without f5 plus
    w5 / dt^2 ||(q - 2 q1 + q2) / dt^2||^2; with 'jerk' it is the stage cost with f5."""
    weights = Weights()
    costs = {}
    q_hist = mirrored(HOME) + rng.normal(scale=0.01, size=(3, 14))
    x = q_hist[-1] + rng.normal(scale=0.01, size=14)
    for smoothing in ("acceleration", "jerk"):
        prob = LacProblem(sym, ProblemConfig(horizon=1, sequential_smoothing=smoothing))
        req = prob.request(q_hist[-1], q_hist, *_targets(prob, q_hist[-1]))
        p = np.concatenate([q_hist.ravel(), prob.pack_targets(req)[:, 0], prob.pack_weights(weights)])
        costs[smoothing] = float(prob.sequential_functions().cost(x, p))
        terms = np.asarray(prob.stage.terms(x, q_hist[2], q_hist[1], q_hist[0], prob.pack_targets(req)[:, 0])).ravel()
    dt, w = 0.01, np.asarray(weights.as_tuple())
    acc = (x - 2 * q_hist[2] + q_hist[1]) / dt**2
    jerk = (x - 3 * q_hist[2] + 3 * q_hist[1] - q_hist[0]) / dt**3
    assert np.isclose(terms[4], jerk @ jerk, rtol=1e-12)  # the stage's f5 is the third difference
    rest = float(w[:4] @ terms[:4])
    assert costs["jerk"] == pytest.approx(rest + w[4] * (jerk @ jerk), rel=1e-12)
    assert costs["acceleration"] == pytest.approx(rest + w[4] / dt**2 * (acc @ acc), rel=1e-12)


def _targets(prob, q):
    p, R = [], []
    for arm in prob.robot.arms:
        pa, Ra = prob.sym.fk(arm.flange_frame)(q)
        p.append(np.asarray(pa).ravel())
        R.append(np.asarray(Ra))
    return np.array(p), np.array(R)


def test_greedy_recursion_roots():
    """docs/nlp.md's table: stepped greedily, the jerk recursion has a complex pair outside the unit circle
    and the acceleration recursion none, for the alphas listed."""
    for alpha in (1e-4, 1e-3, 1e-2, 1e-1):
        jerk = np.roots(np.polyadd([1, 0, 0, 0], -(1 - alpha) * np.array([0, 3, -3, 1])))
        acc = np.roots(np.polyadd([1, 0, 0], -(1 - alpha) * np.array([0, 2, -1])))
        assert np.sum(np.abs(jerk) > 1) == 2 and np.all(np.abs(acc) < 1)
        assert np.allclose(np.abs(acc), np.sqrt(1 - alpha))
