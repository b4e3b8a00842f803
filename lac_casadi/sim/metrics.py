"""The metrics of a run (metrics.json's keys), accumulated alike from the Python and the compiled loop."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["LOG_COLUMNS", "SAMPLE_COLUMNS", "MetricsAccumulator", "manipulability"]

# The time-series log: one row every `log_every` control steps, the same columns from either loop.
LOG_COLUMNS = ("t", "q", "q_d", "tau", "tau_null", "pos_err", "rot_err")
# The distance and manipulability samples kept in the log (as sample_<column>).
SAMPLE_COLUMNS = ("t", "min_distance", "mu")
# A joint beyond its limit by more than this counts as a violation [rad].
LIMIT_TOLERANCE = 1e-9


def manipulability(J: np.ndarray) -> np.ndarray:
    """sigma_min / sigma_max of a 6 x n Jacobian, or of each of a stack (..., 6, n) [-]."""
    s = np.linalg.svd(J, compute_uv=False)
    return s[..., -1] / s[..., 0]


@dataclass
class MetricsAccumulator:
    """Running totals of a run over every control step, every distance sample and every solve.

    The Python loop adds each step (:meth:`add_step`, :meth:`add_sample`); the compiled loop
    accumulates the same totals in C and its loop hands them over at the end. :meth:`metrics`
    turns them into metrics.json's keys.

    Attributes:
        n_arms: Number of arms.
        steps: Control steps run.
        torque_clip_steps: Steps in which the controller clipped a torque.
        limit_violations: Steps with a joint beyond its limit.
        rate_limited_steps: Steps in which the q_d rate limit changed q_d.
        min_limit_margin: Smallest distance of a joint to its nearer limit [rad].
        orientation_max: Largest flange orientation error [rad].
        position_max: (n_arms,) largest flange position error of each arm [m].
        position_sq_sum: (n_arms,) sum over the steps of each arm's squared position error [m^2].
        min_distance: Smallest capsule pair distance sampled [m].
        min_mu: Smallest manipulability sampled [-].
        solve_ms: Wall time of every planner solve [ms].
        failures: ``(t [s], status)`` of every discarded solve.
        best_effort_solves: Best-effort plans applied.
        deadline_cut_solves: Plans applied that the solve deadline cut (the last accepted iterate).
        velocity_ratio_max: Fastest planned joint speed over its limit, over every accepted plan [-].
        velocity_jump_max: Largest change of the applied dq_d between two control steps, any
            joint [rad/s] (dq_d: the applied q_d's finite difference; zero before the first step).
    """

    n_arms: int
    steps: int = 0
    torque_clip_steps: int = 0
    limit_violations: int = 0
    rate_limited_steps: int = 0
    min_limit_margin: float = np.inf
    orientation_max: float = 0.0
    position_max: np.ndarray = field(init=False)
    position_sq_sum: np.ndarray = field(init=False)
    min_distance: float = np.inf
    min_mu: float = np.inf
    solve_ms: list[float] = field(default_factory=list)
    failures: list[tuple[float, str]] = field(default_factory=list)
    best_effort_solves: int = 0
    deadline_cut_solves: int = 0
    velocity_ratio_max: float = 0.0
    velocity_jump_max: float = 0.0

    def __post_init__(self) -> None:
        self.position_max = np.zeros(self.n_arms)
        self.position_sq_sum = np.zeros(self.n_arms)

    def add_step(
        self,
        q: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        clipped: bool,
        position_error: np.ndarray,
        orientation_error: np.ndarray,
    ) -> None:
        """One control step: the measured q (nq,) [rad] against the limits, and the flange errors
        (n_arms,) [m] and [rad] the controller reports."""
        self.torque_clip_steps += clipped
        self.limit_violations += bool(np.any(q < lower - LIMIT_TOLERANCE) or np.any(q > upper + LIMIT_TOLERANCE))
        self.min_limit_margin = min(self.min_limit_margin, float(np.min(np.minimum(q - lower, upper - q))))
        self.position_max = np.maximum(self.position_max, position_error)
        self.position_sq_sum += np.square(position_error)
        self.orientation_max = max(self.orientation_max, float(np.max(orientation_error)))
        self.steps += 1

    def add_velocity_jump(self, jump: float) -> None:
        """One control step's largest |dq_d_i - dq_d_(i-1)| over the joints [rad/s]."""
        if jump > self.velocity_jump_max:
            self.velocity_jump_max = jump

    def add_sample(self, distance: float, mus: list[float]) -> None:
        """One distance sample [m] and each arm's manipulability [-]."""
        self.min_distance, self.min_mu = min(self.min_distance, distance), min(self.min_mu, min(mus))

    def add_solve(self, wall_time: float) -> None:
        """A planner solve took ``wall_time`` [s]."""
        self.solve_ms.append(1e3 * wall_time)

    def add_failure(self, t: float, status: str) -> None:
        """The solve of the update at ``t`` [s] was discarded, for ``status``."""
        self.failures.append((t, status))

    def metrics(self, dt: float, wall: float) -> dict[str, float | int]:
        """metrics.json's ``metrics``, for control steps of ``dt`` [s] run in ``wall`` seconds."""
        n, nan, solve_ms = self.steps, float("nan"), self.solve_ms
        return {
            "min_distance_m": float(self.min_distance) if np.isfinite(self.min_distance) else nan,
            "position_rms_m": float(np.max(np.sqrt(self.position_sq_sum / n))) if n else nan,
            "position_max_m": float(self.position_max.max()) if n else nan,
            "orientation_max_rad": float(self.orientation_max) if n else nan,
            "min_mu": float(self.min_mu) if np.isfinite(self.min_mu) else nan,
            "min_limit_margin_rad": float(self.min_limit_margin),
            "limit_violations": int(self.limit_violations),
            "torque_clip_steps": int(self.torque_clip_steps),
            "solve_ms_median": float(np.median(solve_ms)) if solve_ms else 0.0,
            "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms else 0.0,
            "failed_solves": len(self.failures),
            "best_effort_solves": int(self.best_effort_solves),
            "deadline_cut_solves": int(self.deadline_cut_solves),
            # The fastest planned joint speed over velocity_fraction * v_max, over every plan accepted
            # (applied, or pending with realtime); <= 1 when the planner met its limits.
            "qd_velocity_ratio_max": float(self.velocity_ratio_max),
            # Control steps in which the rate limit changed q_d (a jump at a plan switch, say).
            "qd_rate_limited_steps": int(self.rate_limited_steps),
            # The largest step of the applied dq_d between two control steps [rad/s]: with piecewise-
            # linear plans, the kinks at plan switches (what D_null * feedforward turns into torque steps).
            "qd_velocity_jump_max": float(self.velocity_jump_max),
            "real_time_factor": float(n * dt / wall) if wall > 0 else float("inf"),
        }
