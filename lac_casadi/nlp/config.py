"""Weights, problem settings and solver options of the look-ahead NLP (frozen dataclasses)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from ..errors import InputError, LacError

__all__ = ["ProblemConfig", "SolverOptions", "Weights", "deadline_refused"]


def _check_nonneg(obj, names):
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise LacError(f"{type(obj).__name__}.{name} = {value!r}; it must be a finite number >= 0")


@dataclass(frozen=True)
class Weights:
    """The weights w_i of the scalarised objective J = sum_k sum_i w_i f_i(q_k).

    They are runtime parameters of the NLP: changing them needs no rebuild.
    Set one to 0 to switch its objective off. The defaults work on the bundled
    dual iiwa 14 at a 100 Hz look-ahead rate.

    Attributes:
        pose: w1 on f1, the flange pose error (per arm: squared position error
            over ``ProblemConfig.pose_length`` [1/m^2 * m], plus the quaternion
            distance 1 - (q_d . q)^2 [-]). High priority: q_d must stay on the
            targets' self-motion manifold.
        manipulability: w2 on f2, the manipulability surrogate tr(JJ^T) tr((JJ^T)^-1)
            per arm (>= 1/mu^2, see :mod:`lac_casadi.nlp.objectives`) [-].
        joint_limits: w3 on f3, the epsilon-band joint-limit penalty [-].
        collision: w4 on f4, the inter-arm collision cost K / sum (min d)^2 [1/m^2 * m^2].
        jerk: w5 on f5, the squared joint jerk [s^6/rad^2].
    """

    pose: float = 1000.0
    manipulability: float = 1e-3
    joint_limits: float = 1.0
    collision: float = 1.0
    jerk: float = 1e-8

    def __post_init__(self):
        _check_nonneg(self, [f.name for f in fields(self)])

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        """(w1, w2, w3, w4, w5) in objective order."""
        return (self.pose, self.manipulability, self.joint_limits, self.collision, self.jerk)


@dataclass(frozen=True)
class ProblemConfig:
    """Build-time settings of the NLP: changing one changes the generated code.

    Attributes:
        horizon: N, the number of future steps optimised [-].
        dt: Horizon step [s]; equals the look-ahead period.
        epsilon: Width of the joint-limit band of eq. 9 [rad].
        collision_k: K of eq. 10 [m^2].
        collision_form: ``"per-capsule"`` (default): sum_i K / c_i^2, each
            capsule's clearance c_i to the other arm; or ``"paper"``: eq. 10
            as printed, K / sum_i c_i^2. See :mod:`lac_casadi.nlp.objectives`
            for why the default differs.
        collision_range: Distances are saturated at this value before they
            enter eq. 10, so that capsules farther apart than this exert no
            pull on the nullspace [m]. ``math.inf`` keeps eq. 10 unsaturated.
        softmin_beta: Sharpness of the soft-min over the other arm's capsules
            [1/m]; the soft-min lies at most ln(n)/beta below the true min.
        distance_floor: Softness of the positive floor on distances [m]:
            penetration (d <= 0) maps to a small positive clearance, so that
            deeper penetration always costs more and the cost stays finite.
        pose_length: Length scale of the squared position error [m]: the
            optimised f1 uses ||e||^2 / pose_length, equal to the method's
            ||e|| at ||e|| = pose_length and smooth at 0.
        jacobian_damping: Added to J J^T before it is inverted [m^2], which
            bounds the manipulability surrogate at exact singularities.
        pose_tolerance: A solution whose position error exceeds this is
            flagged best-effort (not successful) [m].
        velocity_fraction: The planned motion's joint speed limit, as a
            fraction of the robot model's velocity limits [-]: every kind
            enforces |q_k - q_{k-1}| <= velocity_fraction * v_max * dt for
            k = 1..N, q_0 being the last command, as hard constraints.
        sequential_smoothing: The smoothing term of the sequential formulation's
            one-step NLPs (Algorithm 1). ``"acceleration"`` (default):
            w5 / dt^2 ||(q_k - 2 q_{k-1} + q_{k-2}) / dt^2||^2, stable when stepped greedily;
            ``"jerk"``: the method's f5 as printed, w5 ||(q_k - 3 q_{k-1} + 3 q_{k-2} -
            q_{k-3}) / dt^3||^2, whose greedy recursion has two roots outside the unit
            circle and diverges (docs/nlp.md derives both). Both have the same Hessian
            2 w5 / dt^6 I. The horizon formulation always uses f5.
    """

    horizon: int = 10
    dt: float = 0.01
    epsilon: float = math.radians(10.0)
    collision_k: float = 1e-3
    collision_form: str = "per-capsule"
    collision_range: float = 0.15
    softmin_beta: float = 200.0
    distance_floor: float = 0.005
    pose_length: float = 0.01
    jacobian_damping: float = 1e-6
    pose_tolerance: float = 0.01
    velocity_fraction: float = 1.0
    sequential_smoothing: str = "acceleration"

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise LacError(f"ProblemConfig.horizon = {self.horizon!r}; it must be an integer >= 1")
        for name in (
            "dt",
            "epsilon",
            "collision_k",
            "softmin_beta",
            "distance_floor",
            "pose_length",
            "jacobian_damping",
            "pose_tolerance",
            "velocity_fraction",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise LacError(f"ProblemConfig.{name} = {value!r}; it must be a finite number > 0")
        if self.sequential_smoothing not in ("acceleration", "jerk"):
            raise LacError(
                f"ProblemConfig.sequential_smoothing = {self.sequential_smoothing!r}; use 'acceleration' or 'jerk'"
            )
        if self.collision_form not in ("per-capsule", "paper"):
            raise LacError(f"ProblemConfig.collision_form = {self.collision_form!r}; use 'per-capsule' or 'paper'")
        if not (isinstance(self.collision_range, (int, float)) and self.collision_range > 0):
            raise LacError(f"ProblemConfig.collision_range = {self.collision_range!r}; it must be > 0 (or math.inf)")


@dataclass(frozen=True)
class SolverOptions:
    """Options shared by the solvers.

    Attributes:
        hessian: ``"gauss-newton"`` (from the least-squares residuals) or
            ``"exact"`` (Ipopt only; sqpmethod diverges with it).
        max_iter: Iteration cap per solve [-].
        tol: Convergence tolerance [-] (Ipopt ``tol``, sqpmethod ``tol_du``/``tol_pr``,
            SLSQP ``ftol``).
        warm_start: Use Ipopt's warm-start options when an initial guess from
            a previous plan is given.
        rti_steps: SQP steps per update of the ``rti`` method (a real-time
            iteration takes one full Gauss-Newton step from the shifted plan).
        deadline: The generated gn kinds only: seconds a solve may run before it returns its
            last accepted iterate (status ``Deadline_Reached``: within the bounds and velocity
            limits, its cost no higher than the start's, not converged). ``None``: no limit.
            Timed in C from the solve's start; a solve overruns it by at most one evaluation
            of the horizon. A setting of the solver instance, not of the generated code: it
            does not change the cache entry. With a deadline, a solve's result depends on
            the machine's speed (runs are no longer repeatable bit for bit).
    """

    hessian: str = "gauss-newton"
    max_iter: int = 100
    tol: float = 1e-8
    warm_start: bool = True
    rti_steps: int = 1
    deadline: float | None = None

    def __post_init__(self):
        if self.hessian not in ("gauss-newton", "exact"):
            raise LacError(f"SolverOptions.hessian = {self.hessian!r}; use 'gauss-newton' or 'exact'")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise LacError(f"SolverOptions.max_iter = {self.max_iter!r}; it must be an integer >= 1")
        if isinstance(self.rti_steps, bool) or not isinstance(self.rti_steps, int) or self.rti_steps < 1:
            raise LacError(f"SolverOptions.rti_steps = {self.rti_steps!r}; it must be an integer >= 1")
        if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
            raise LacError(f"SolverOptions.tol = {self.tol!r}; it must be a finite number > 0")
        d = self.deadline
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0):
            raise LacError(f"SolverOptions.deadline = {d!r}; it must be None (no limit) or a finite time > 0 [s]")


def deadline_refused(owner: str) -> InputError:
    """The error for ``SolverOptions.deadline`` given to ``owner`` (a solver kind that has none)."""
    return InputError(
        f"SolverOptions.deadline is a setting of the generated gn kinds (gn, gn-rti); {owner} has none "
        "(leave it None, or bound the work with max_iter)"
    )
