"""Generated solvers behind the :class:`~lac_casadi.nlp.backend.Backend` interface of the in-process ones.

:func:`open_backend` loads a cache entry (:class:`~lac_casadi.codegen.build.BuildInfo`) after
re-checking it: the gn kinds and the generated sqpmethod kinds through ctypes, one C instance
per backend; the generated ipopt kind through ``casadi.external``. Solvers of every kind come
from :func:`lac_casadi.codegen.registry.make_solver`.
"""

from __future__ import annotations

import ctypes
import weakref
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import BuildError
from ..nlp import LacProblem, SolverOptions
from ..nlp.backend import Backend, BackendBase, BackendResult, WarmStart
from ..nlp.nlp_backend import ipopt_options, run_nlpsol
from ..symbolic.threads import casadi_locked
from .build import BuildInfo
from .cache import validate_entry
from .emit import GN_KINDS

__all__ = [
    "GN_QP_STATUS",
    "GN_STATUS",
    "GnBackend",
    "GnStats",
    "IpoptBackend",
    "LacStats",
    "SqpBackend",
    "check_stats_layout",
    "open_backend",
]

# The statuses the generated sqpmethod kinds report (0-2 of LAC_STATUS_*, named as CasADi's sqpmethod does).
_SQP_STATUS = {0: "Solve_Succeeded", 1: "Search_Direction_Becomes_Too_Small", 2: "Maximum_Iterations_Exceeded"}
# The statuses of templates/lac_plan.h (LAC_STATUS_*), and of its QP (lac_stats.qp_status).
GN_STATUS = {
    0: "Solve_Succeeded",
    1: "Solved_To_Decrease_Tolerance",
    2: "Maximum_Iterations_Exceeded",
    3: "Non_Finite_Evaluation",
    4: "Line_Search_Failed",
    5: "QP_Failed",
    6: "Infeasible",
    7: "Invalid_Input",
    8: "Deadline_Reached",
}
GN_QP_STATUS = {
    0: "optimal",
    1: "iteration cap",
    2: "Hessian not positive definite",
    3: "infeasible",
    4: "non-finite input",
    5: "deadline",
}


class LacStats(ctypes.Structure):
    """Mirror of the C ``lac_stats`` struct of ``templates/lac_plan.h`` (every generated kind).

    Checked against the library's own layout (``lac_stats_layout``) whenever a library is loaded.
    """

    _fields_ = [
        ("status", ctypes.c_int),
        ("iterations", ctypes.c_int),
        ("pr_inf", ctypes.c_double),
        ("du_inf", ctypes.c_double),
        ("step_inf", ctypes.c_double),
        ("cost", ctypes.c_double),
        ("return_code", ctypes.c_int),
        ("qp_iterations", ctypes.c_int),
        ("evaluations", ctypes.c_int),
        ("cost_evaluations", ctypes.c_int),
        ("t_eval", ctypes.c_double),
        ("t_qp", ctypes.c_double),
        ("t_total", ctypes.c_double),
        ("stage_reuses", ctypes.c_int),
        ("qp_active", ctypes.c_int),
        ("qp_status", ctypes.c_int),
        ("vel_inf", ctypes.c_double),
    ]


GnStats = LacStats  # the name the gn kinds' statistics had; one struct serves every kind


def check_stats_layout(lib: ctypes.CDLL, path: Path) -> None:
    """Compare :class:`LacStats` with the library's ``lac_stats`` (``lac_stats_layout``): size and every offset.

    Raises:
        BuildError: on any difference (the library was built from another ``lac_plan.h``).
    """
    fn = lib.lac_stats_layout
    fn.argtypes = [ctypes.POINTER(ctypes.c_int)]
    fn.restype = ctypes.c_int
    offsets = (ctypes.c_int * len(LacStats._fields_))()
    size = fn(offsets)
    want = [getattr(LacStats, name).offset for name, _ in LacStats._fields_]
    if size != ctypes.sizeof(LacStats) or list(offsets) != want:
        raise BuildError(
            f"{path}: its lac_stats (size {size}, offsets {list(offsets)}) does not match lac_casadi's mirror "
            f"(size {ctypes.sizeof(LacStats)}, offsets {want}); delete the cache entry to rebuild it"
        )


class _Instance:
    """A library's ``lac_solver`` instance: created on construction, freed once with its owner."""

    def __init__(self, owner: object, lib: ctypes.CDLL, path: Path):
        check_stats_layout(lib, path)
        create, free = lib.lac_create, lib.lac_free
        create.restype, create.argtypes = ctypes.c_void_p, []
        free.restype, free.argtypes = None, [ctypes.c_void_p]
        handle = create()
        if not handle:
            raise BuildError(
                f"lac_create of {path} returned NULL (out of memory, or more than the library's instances)"
            )
        self.handle = ctypes.c_void_p(handle)
        weakref.finalize(owner, free, self.handle)


def _checked_library(build: BuildInfo) -> Path:
    """The .so of a cache entry, after re-checking every file against meta.json."""
    meta, why = validate_entry(build.directory, build.meta.get("hash"))
    if meta is None:
        raise BuildError(f"refusing to load {build.so_path}: {why}; run `lac-casadi generate` to rebuild it")
    return build.so_path


def _stats_copy(stats: LacStats) -> LacStats:
    """A snapshot of the struct the C library writes into (the next solve overwrites the original)."""
    return LacStats.from_buffer_copy(stats)


class SqpBackend(BackendBase):
    """Calls ``lac_solve_packed`` of a generated sqp/rti library through ctypes (no CasADi in the call).

    Each backend owns a solver instance of the library, as :class:`GnBackend` does.

    Attributes:
        last_stats: The :class:`LacStats` of the last solve (iterations and final residuals).
    """

    uses_multipliers = True

    def __init__(self, build: BuildInfo, problem: LacProblem) -> None:
        self.build, self.kind = build, build.kind
        so = _checked_library(build)
        self._lib = ctypes.CDLL(str(so))
        self._handle = _Instance(self, self._lib, so).handle
        fn = self._lib.lac_solve_packed
        dbl = ctypes.POINTER(ctypes.c_double)
        fn.argtypes = [ctypes.c_void_p, dbl, dbl, dbl, dbl, dbl, ctypes.POINTER(LacStats)]
        fn.restype = ctypes.c_int
        self._fn = fn
        n = problem.n_variables
        self._x = np.zeros(n)
        self._lam = np.zeros(n)
        self.last_stats = LacStats()

    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One call of the generated sqpmethod; ``warm.lam_x`` seeds its bound multipliers."""
        x0 = np.ascontiguousarray(x0, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        dbl = ctypes.POINTER(ctypes.c_double)
        lam_x0 = None if warm is None else warm.lam_x
        lam_ptr = None if lam_x0 is None else np.ascontiguousarray(lam_x0, dtype=float).ctypes.data_as(dbl)
        self._fn(
            self._handle,
            x0.ctypes.data_as(dbl),
            p.ctypes.data_as(dbl),
            lam_ptr,
            self._x.ctypes.data_as(dbl),
            self._lam.ctypes.data_as(dbl),
            ctypes.byref(self.last_stats),
        )
        st = self.last_stats
        status = _SQP_STATUS.get(st.status, f"error (return code {st.return_code})")
        if st.status == 7:
            status = GN_STATUS[7]
        ok = st.status not in (3, 7) if self.kind == "rti" else st.status in (0, 1)
        return BackendResult(self._x.copy(), self._lam.copy(), None, int(st.iterations), status, ok, _stats_copy(st))


class GnBackend(BackendBase):
    """Calls ``lac_solve_packed`` of a generated ``gn`` / ``gn-rti`` library: one C call per update.

    Each backend owns a solver instance of the library (``lac_create``; freed with the backend),
    so backends loaded from the same file share no memory and may solve on separate threads.
    The argument pointers are bound once; a solve copies x0 into a preallocated array and the
    parameters are packed straight into :attr:`params`, so the call allocates nothing but the
    returned copies.

    Attributes:
        last_stats: The :class:`LacStats` of the last solve (iterations, QP iterations and active
            constraints, evaluations, and the time split measured inside C).
        params: The parameter buffer a solve reads (:meth:`Solver.solve` packs into it).
    """

    uses_multipliers = False  # lam_x0 is not used: the dual QP starts from the unconstrained step
    # the C solve projects x0 as LacProblem.feasible_plan does and measures the plan's excess over
    # the limits (lac_stats.pr_inf, vel_inf), so Solver.solve need not
    checks_limits = True

    def __init__(self, build: BuildInfo, problem: LacProblem, deadline: float | None = None) -> None:
        self.build, self.kind = build, build.kind
        so = _checked_library(build)
        self._lib = ctypes.CDLL(str(so))
        self._handle = _Instance(self, self._lib, so).handle
        vp, dbl = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)
        fn = self._lib.lac_solve_packed
        fn.argtypes = [vp, dbl, dbl, dbl, dbl, dbl, ctypes.POINTER(LacStats)]
        fn.restype = ctypes.c_int
        n = problem.n_variables
        self._x0, self._p = np.zeros(n), np.zeros(problem.n_params)
        self._x, self._lam = np.zeros(n), np.zeros(n)
        self.last_stats = LacStats()
        ptr = [a.ctypes.data_as(dbl) for a in (self._x0, self._p, self._x, self._lam)]
        stats = ctypes.byref(self.last_stats)
        self._call = lambda: fn(self._handle, ptr[0], ptr[1], None, ptr[2], ptr[3], stats)
        pe = self._lib.lac_position_errors
        pe.argtypes = [vp, dbl, dbl, dbl]
        pe.restype = ctypes.c_int
        self._pos_err = np.zeros((problem.horizon, problem.n_arms))
        self._pe_call = lambda: pe(self._handle, ptr[2], ptr[1], self._pos_err.ctypes.data_as(dbl))
        # Every solve also writes the position errors of its plan here (a few microseconds in C).
        self._last_pos_err = np.full((problem.horizon, problem.n_arms), np.nan)
        set_out = self._lib.lac_set_position_error_output
        set_out.argtypes, set_out.restype = [vp, dbl], None
        set_out(self._handle, self._last_pos_err.ctypes.data_as(dbl))
        self.params = self._p
        set_deadline = self._lib.lac_set_deadline
        set_deadline.argtypes, set_deadline.restype = [vp, ctypes.c_double], ctypes.c_int
        if set_deadline(self._handle, 0.0 if deadline is None else float(deadline)):
            raise BuildError(f"{so}: lac_set_deadline refused {deadline!r} s")
        self.deadline = deadline

    def position_errors(self, x: np.ndarray) -> np.ndarray:
        """(N, n_arms) flange position errors of plan ``x`` against the targets of the last solve [m]."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if np.array_equal(x, self._x):  # the plan the last solve returned: computed in that call
            return self._last_pos_err.copy()
        self._x[:] = x
        if self._pe_call():
            return np.full_like(self._pos_err, np.nan)
        return self._pos_err.copy()

    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One call of the banded Gauss-Newton SQP from ``x0``, which it makes feasible (see
        :attr:`checks_limits`; ``warm`` is not used: see :attr:`uses_multipliers`)."""
        self._x0[:] = x0
        if p is not self._p:
            self._p[:] = p
        self._call()
        st = self.last_stats
        status = GN_STATUS.get(st.status, f"unknown status {st.status}")
        if st.status == 3 and st.return_code > 0:
            status += f" (stage function code {st.return_code})"
        if st.status == 5:
            status += f" ({GN_QP_STATUS.get(st.qp_status, st.qp_status)})"
        if st.status == 8:
            status += f" ({st.iterations} iterations, {self.deadline:g} s)"
        # a deadline's plan is the last accepted iterate: feasible and no worse than the start
        ok = st.status in ((0, 8) if self.kind == "gn-rti" else (0, 1, 8))
        return BackendResult(
            self._x.copy(),
            self._lam.copy(),
            None,
            int(st.iterations),
            status,
            ok,
            _stats_copy(st),
            (st.pr_inf, st.vel_inf),
            st.status == 8,
        )


class IpoptBackend(BackendBase):
    """In-process Ipopt calling the generated cost, gradient and Hessian through ``casadi.external``."""

    uses_step_multipliers = True  # the rate-limit multipliers warm-start Ipopt like the bound ones

    @casadi_locked
    def __init__(self, build: BuildInfo, problem: LacProblem, options: SolverOptions) -> None:
        so = str(_checked_library(build))
        name = build.name
        f = ca.external(f"{name}_f", so)
        grad = ca.external(f"{name}_grad_f", so)
        hess = ca.external(f"{name}_hess_l", so)
        x = ca.MX.sym("x", problem.n_variables)
        p = ca.MX.sym("p", problem.n_params)
        # the rate-limit constraints are linear: built in-process, no generated code needed
        nlp = {"x": x, "p": p, "f": f(x, p), "g": problem.horizon_functions().g(x, p)}
        extra = {"grad_f": grad, "calc_lam_p": False, "calc_lam_x": False}
        self.cold = ca.nlpsol(f"{name}_cold", "ipopt", nlp, {**ipopt_options(options, hess, warm=False), **extra})
        self.warm = ca.nlpsol(f"{name}_warm", "ipopt", nlp, {**ipopt_options(options, hess, warm=True), **extra})
        lo, hi = problem.bounds()
        self.lbx, self.ubx = np.tile(lo, problem.horizon), np.tile(hi, problem.horizon)
        self.lbg, self.ubg = problem.step_constraint_bounds()
        self.options = options

    @casadi_locked
    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One Ipopt solve; ``warm`` (bound and step multipliers) selects Ipopt's warm start."""
        result = run_nlpsol(
            self.cold,
            self.warm,
            "ipopt",
            self.options,
            x0,
            p,
            self.lbx,
            self.ubx,
            None if warm is None else warm.lam_x,
            lbg=self.lbg,
            ubg=self.ubg,
            lam_g0=None if warm is None else warm.lam_g,
        )
        self.last_stats = result.stats
        return result


def open_backend(build: BuildInfo, problem: LacProblem, options: SolverOptions) -> Backend:
    """The backend of a built cache entry, by its kind (the entry is re-checked before it is loaded).

    Raises:
        BuildError: the entry fails its SHA-256 check, or its library does not match ``lac_plan.h``.
    """
    if build.kind == "ipopt":
        return IpoptBackend(build, problem, options)
    if build.kind in GN_KINDS:
        return GnBackend(build, problem, options.deadline)
    return SqpBackend(build, problem)
