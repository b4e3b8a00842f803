"""The gn solver against fatrop, casadi's structure-exploiting interior-point solver, as a tight reference.

fatrop solves the same NLP in its state-lifted form, x_k = (q_k, q_{k-1}, q_{k-2}) and u_k = q_{k+1},
with the exact Hessian (gn uses the Gauss-Newton model) and tolerance 1e-10, from gn's plan: both must
end at the same local optimum, the joint bounds and the velocity limits included.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import HOME, hold_request, mirrored

from lac_casadi.codegen import load_solver
from lac_casadi.nlp import LacProblem, ProblemConfig, Weights

N = 5


@pytest.fixture(scope="module")
def small(sym):
    return LacProblem(sym, ProblemConfig(horizon=N))


@pytest.fixture(scope="module")
def gn(small, tmp_path_factory):
    return load_solver(small, "gn", out=tmp_path_factory.mktemp("gn_fatrop"), progress=False, log=False)


def fatrop_plan(problem: LacProblem, request, weights: Weights, q_init: np.ndarray):
    """The lifted-form NLP solved by fatrop from the plan q_init: (plan (N, nq), stats)."""
    nq, st = problem.nq, problem.stage
    w = ca.DM(weights.as_tuple())
    targets = problem.pack_targets(request)
    hist = request.q_commanded
    lo, hi = problem.bounds()
    s = problem.max_step()
    opti = ca.Opti()
    X, U = [], []
    for _ in range(N):  # fatrop's structure detection reads the stages in this order: x_0, u_0, x_1, ...
        X.append(opti.variable(3 * nq))
        U.append(opti.variable(nq))
    X.append(opti.variable(3 * nq))
    cost = 0
    for k in range(N):
        q, q1, q2 = X[k][:nq], X[k][nq : 2 * nq], X[k][2 * nq :]
        opti.subject_to(X[k + 1] == ca.vertcat(U[k], q, q1))
        if k == 0:
            opti.subject_to(X[0] == ca.DM(np.concatenate([hist[2], hist[1], hist[0]])))
        opti.subject_to(opti.bounded(lo, U[k], hi))
        opti.subject_to(opti.bounded(-s, U[k] - q, s))
        cost += st.cost(U[k], q, q1, q2, targets[:, k], w)
    opti.minimize(cost)
    path = np.vstack([hist, q_init])  # q_{-2} .. q_N
    for k in range(N):
        opti.set_initial(U[k], q_init[k])
    for k in range(N + 1):
        opti.set_initial(X[k], np.concatenate([path[k + 2], path[k + 1], path[k]]))
    options = {"fatrop": {"print_level": 0, "tol": 1e-10, "max_iter": 500}}
    opti.solver("fatrop", {"structure_detection": "auto", "expand": True, "print_time": False, **options})
    sol = opti.solve_limited()
    return np.array([sol.value(U[k]) for k in range(N)]), opti.stats()


@pytest.mark.parametrize(
    "shift",
    [
        [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],  # nothing binds
        [[0.1, 0.0, -0.05], [0.0, -0.1, 0.05]],  # the velocity limits bind
        [[0.0, 0.06, 0.04], [0.05, 0.0, -0.03]],
    ],
)
def test_gn_reaches_fatrops_optimum(small, gn, shift):
    req = hold_request(small, mirrored(HOME), shift=np.array(shift))
    res = gn.solve(req)
    assert res.success or res.best_effort, res.status
    ref, stats = fatrop_plan(small, req, Weights(), res.q_traj)
    assert stats["success"], stats["return_status"]
    fns, p = small.horizon_functions(), small.pack_params(req, Weights())
    f_gn, f_ref = float(fns.cost(res.q_traj.ravel(), p)), float(fns.cost(ref.ravel(), p))
    assert abs(f_gn - f_ref) <= 1e-6 * abs(f_ref), (f_gn, f_ref)
    steps = np.abs(np.diff(np.vstack([req.q_commanded[-1], ref]), axis=0)) / small.max_step()
    assert steps.max() <= 1 + 1e-6
    if shift[0][0] == 0.1:
        assert steps.max() > 1 - 1e-6, "this instance must bind the velocity limits"
