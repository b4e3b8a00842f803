"""CasADi on threads: its objects are not thread-safe and its calls release the GIL, so the
library's CasADi work takes turns on one lock (``lac_casadi.symbolic.CASADI_LOCK``). Problems built
at once on two threads, and in-process solvers driven from two threads, behave as on one."""

from __future__ import annotations

import threading

import numpy as np
from conftest import HOME, hold_request, mirrored

from lac_casadi.nlp import LacProblem, ProblemConfig, Weights


def _on_threads(work, n: int = 2) -> list:
    """``work(i)`` on n threads started together; their results, or the first error raised."""
    out, errors, start = [None] * n, [], threading.Barrier(n)

    def run(i):
        try:
            start.wait()
            out[i] = work(i)
        except BaseException as exc:  # re-raised below: a thread's failure fails the test
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    return out


def _requests(problem, n=6):
    q0 = mirrored(HOME)
    phases = np.arange(6.0).reshape(2, 3)
    return [hold_request(problem, q0, shift=0.03 * np.sin(0.5 * k + phases)) for k in range(n)]


def _plans(solver, requests):
    last, plans = None, []
    for req in requests:
        last = solver.solve(req, Weights(), warm=last)
        assert last.success or last.best_effort, last.status
        plans.append(last.q_traj.copy())
    return np.array(plans)


def test_problems_built_on_two_threads_at_once_equal_one_built_alone(sym):
    config = ProblemConfig(horizon=3)
    alone = LacProblem(sym, config)
    built = _on_threads(lambda i: LacProblem(sym, config))
    q = np.tile(mirrored(HOME), (3, 1)) + 0.01
    req = hold_request(alone, mirrored(HOME))
    expected = alone.evaluate(q, req, Weights())[0]
    for problem in built:
        assert problem.evaluate(q, req, Weights())[0] == expected
        assert problem.n_variables == alone.n_variables and problem.n_params == alone.n_params


def test_in_process_solvers_on_two_threads_give_the_plans_of_one_alone(sym):
    problem = LacProblem(sym, ProblemConfig(horizon=3))
    requests = _requests(problem)
    alone = _plans(problem.solver("sqp"), requests)
    solvers = [problem.solver("sqp"), problem.solver("sqp")]
    for plans in _on_threads(lambda i: _plans(solvers[i], requests)):
        assert np.array_equal(plans, alone)


def test_the_casadi_builders_and_solves_take_the_lock(robot, sym):
    """Each entry point waits while another thread holds CASADI_LOCK, and runs once it is free."""
    import time

    from lac_casadi.symbolic import CASADI_LOCK, SymbolicModel, controller_function

    problem = LacProblem(sym, ProblemConfig(horizon=3))
    solver = problem.solver("sqp")
    req = hold_request(problem, mirrored(HOME))
    entries = {
        "SymbolicModel": lambda: SymbolicModel(robot),
        "LacProblem": lambda: LacProblem(sym, ProblemConfig(horizon=3)),
        "controller_function": lambda: controller_function(robot),
        "in-process solve": lambda: solver.solve(req),
        "evaluate": lambda: problem.evaluate(np.tile(mirrored(HOME), (3, 1)), req, Weights()),
    }
    for name, entry in entries.items():
        done = threading.Event()
        with CASADI_LOCK:
            worker = threading.Thread(target=lambda e=entry, d=done: (e(), d.set()))
            worker.start()
            time.sleep(0.2)
            assert not done.is_set(), f"{name} ran while another thread held CASADI_LOCK"
        worker.join(timeout=120)
        assert done.is_set(), f"{name} did not finish once the lock was free"
