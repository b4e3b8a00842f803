"""The look-ahead nullspace NLP: objectives, horizon formulations, solvers.

Build a :class:`LacProblem` once, ask it for a solver, then solve requests::

    problem = LacProblem(load_robot(), ProblemConfig(horizon=10, dt=0.01))
    solver = problem.solver("sqp", formulation="horizon")
    request = problem.request(q, q_commanded, target_p, target_R)
    result = solver.solve(request, Weights())
"""

from .backend import Backend, BackendBase, BackendResult, WarmStart
from .config import ProblemConfig, SolverOptions, Weights
from .nlp_backend import NlpBackend
from .objectives import TERM_NAMES, StageFunctions
from .problem import LacProblem
from .request import PlanRequest
from .result import LacResult, StepMetrics
from .rollout import RolloutResult, circle_targets, interpolated_targets, rollout
from .solvers import Solver, shift_plan

__all__ = [
    "TERM_NAMES",
    "Backend",
    "BackendBase",
    "BackendResult",
    "LacProblem",
    "LacResult",
    "NlpBackend",
    "PlanRequest",
    "RolloutResult",
    "ProblemConfig",
    "Solver",
    "SolverOptions",
    "StageFunctions",
    "StepMetrics",
    "WarmStart",
    "Weights",
    "circle_targets",
    "interpolated_targets",
    "rollout",
    "shift_plan",
]
