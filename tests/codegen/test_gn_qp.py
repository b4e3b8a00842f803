"""The box-and-rate-constrained QP solver lac_casadi/codegen/templates/gn_qp.h against daqp and its own KKT conditions.

The QP, with d = (d_0, ..., d_{N-1}) ordered stage by stage, d_k in R^NQ:

    minimise 1/2 d'Hd + g'd  s.t.  lo <= d <= hi,
                                   vlo[k*NQ+j] <= d_k[j] - d_{k-1}[j] <= vhi[k*NQ+j]  (k = 1..N-1),

H symmetric positive definite with block (k, m) zero for |k - m| > 3. The multipliers follow
CasADi's convention: H d + g + lam_box + D' lam_vel = 0, lam >= 0 where the upper side is
active, <= 0 where the lower side is, 0 where neither.

Every solve of the C solver (through tests/gn_qp_harness.c, one library per size) is checked
twice: against daqp on the dense form (objective and minimiser: H is positive definite, so the
minimiser is unique) and by a KKT check that needs no reference. Instances built from chosen
KKT conditions also have a known minimiser. Then the degenerate families, one test each, and
the failure statuses, each reached with its reason checked.

LAC_GN_QP_DIR names the folder holding gn_qp.h (default: lac_casadi/codegen/templates of this checkout).
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import subprocess
import threading
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import daqp
import numpy as np
import pytest

from lac_casadi.codegen.build import find_compiler

ROOT = Path(__file__).resolve().parents[2]
GN_QP_DIR = Path(os.environ.get("LAC_GN_QP_DIR", ROOT / "lac_casadi" / "codegen" / "templates")).resolve()
HEADER = GN_QP_DIR / "gn_qp.h"
HARNESS = Path(__file__).resolve().parent / "gn_qp_harness.c"

# Temporary, until gn_qp.h lands on main: then delete this one line.

OPTIMAL, CAP, NOT_PD, INFEASIBLE, NONFINITE, DEADLINE = 0, 1, 2, 3, 4, 5
SIZES = [(1, 1), (3, 2), (5, 3), (10, 14)]  # (N, NQ); (10, 14) is the dual-arm problem's size
BAND = 3  # blocks (k, m) with |k - m| > BAND are zero

# Tolerances, from the solver's requirement.
FEAS_TOL = 1e-9  # primal feasibility, times 1 + ||d||_inf
KKT_TOL = 1e-8  # stationarity, times 1 + ||g||_inf + ||H||_inf ||d||_inf; also a multiplier's noise floor
OBJ_TOL = 1e-9  # objective against the reference, relative (floor 1)
D_TOL = 1e-6  # minimiser against the reference, times 1 + ||d_ref||_inf


# --- instances ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class QP:
    """One instance. ``known`` is the minimiser when the instance was built from its KKT conditions."""

    n: int
    nq: int
    H: np.ndarray
    g: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    vlo: np.ndarray
    vhi: np.ndarray
    known: np.ndarray | None = None

    @property
    def nv(self) -> int:
        return self.n * self.nq


def difference_matrix(n: int, nq: int) -> np.ndarray:
    """D with (D d)[k*nq+j] = d_k[j] - d_{k-1}[j] for k >= 1; the rows k = 0 are zero."""
    D = np.zeros((n * nq, n * nq))
    for i in range(nq, n * nq):
        D[i, i], D[i, i - nq] = 1.0, -1.0
    return D


def band_mask(n: int, nq: int) -> np.ndarray:
    stage = np.arange(n * nq) // nq
    return np.abs(stage[:, None] - stage[None, :]) <= BAND


def banded_spd(rng: np.random.Generator, n: int, nq: int, cond: float) -> np.ndarray:
    """Random symmetric H, full blocks within the band, made SPD by a diagonal shift to condition number ``cond``."""
    nv = n * nq
    scale = 10.0 ** rng.uniform(-1, 2)
    if cond == 1.0 or nv == 1:  # one variable: every H has condition number 1
        return scale * np.eye(nv)
    S = rng.normal(size=(nv, nv)) * band_mask(n, nq)
    S = (S + S.T) / 2
    ev = np.linalg.eigvalsh(S)
    shift = (ev[-1] - cond * ev[0]) / (cond - 1)  # (ev_max + s) / (ev_min + s) = cond
    H = S + shift * np.eye(nv)
    return scale * H / np.abs(H).max()


def real_like_spd(rng: np.random.Generator, n: int, nq: int) -> np.ndarray:
    """The dual-arm problem's structure: a diagonal spanning 2e4..5e5, a dense J'J in each diagonal
    block, and the jerk term's coupling of each joint to itself up to 3 stages back."""
    nv = n * nq
    H = np.diag(np.exp(rng.uniform(np.log(2e4), np.log(5e5), size=nv)))
    for k in range(n):
        J = rng.normal(scale=30.0, size=(6, nq))
        H[k * nq : (k + 1) * nq, k * nq : (k + 1) * nq] += J.T @ J
    jerk = np.zeros((max(n - 3, 0), n))
    for k in range(n - 3):
        jerk[k, k : k + 4] = (-1.0, 3.0, -3.0, 1.0)
    H += rng.uniform(1e2, 1e3) * np.kron(jerk.T @ jerk, np.eye(nq))
    return H


def random_h(rng: np.random.Generator, n: int, nq: int, seed: int) -> np.ndarray:
    """Every 4th seed the real problem's structure, else random bands with condition numbers 1 (seed 0) to 1e6."""
    if seed % 4 == 3:
        return real_like_spd(rng, n, nq)
    return banded_spd(rng, n, nq, 1.0 if seed % 4 == 0 and seed < 8 else 10.0 ** rng.uniform(0, 6))


def random_qp(n: int, nq: int, seed: int) -> QP:
    """Random H and g; bounds around a random feasible point p (p = 0 for even seeds: 0 is feasible;
    odd seeds keep every finite box away from 0, so that the QP need not have 0 feasible)."""
    rng = np.random.default_rng([n, nq, seed])
    nv = n * nq
    H = random_h(rng, n, nq, seed)
    zero_feasible = seed % 2 == 0
    if zero_feasible:
        p = np.zeros(nv)
        lo, hi = p - rng.uniform(0, 1.5, nv), p + rng.uniform(0, 1.5, nv)
        lo[rng.random(nv) < 0.1] = -np.inf
        hi[rng.random(nv) < 0.1] = np.inf
    else:
        p = rng.choice([-1.0, 1.0], nv) * rng.uniform(1.0, 3.0, nv)
        lo, hi = p - rng.uniform(0, 0.8, nv), p + rng.uniform(0, 0.8, nv)
    fixed = rng.random(nv) < 0.05
    lo[fixed] = hi[fixed] = p[fixed]
    dp = difference_matrix(n, nq) @ p
    vlo, vhi = dp - rng.uniform(0, 0.5, nv), dp + rng.uniform(0, 0.5, nv)
    vlo[rng.random(nv) < 0.1] = -np.inf
    vhi[rng.random(nv) < 0.1] = np.inf
    vlo[:nq], vhi[:nq] = -np.inf, np.inf
    # The unconstrained minimiser near p, so that some constraints bind and others do not.
    target = p + rng.normal(scale=rng.uniform(0.3, 3.0), size=nv)
    g = -H @ target + rng.normal(scale=1e-3 * np.abs(H).max(), size=nv)
    return QP(n, nq, H, g, lo, hi, vlo, vhi)


# Constraint states for from_kkt.
FREE, UP, LOW, UP0, LOW0, FIX, FIX0 = 0, 1, -1, 2, -2, 3, 4


def from_kkt(
    H: np.ndarray, n: int, nq: int, d_star: np.ndarray, box: np.ndarray, vel: np.ndarray, rng: np.random.Generator
) -> QP:
    """The QP whose minimiser is ``d_star``, with each constraint in the chosen state.

    States: FREE inactive (bounds 0.05..1 away, or infinite); UP / LOW active upper / lower side with a
    nonzero multiplier of the right sign; UP0 / LOW0 active with a zero multiplier (degenerate);
    FIX lo = hi with a multiplier of either sign; FIX0 lo = hi with a zero multiplier. g then follows
    from stationarity, H d* + g + lam_box + D' lam_vel = 0, so d* satisfies the KKT conditions of a
    strictly convex QP: it is the unique minimiser. Bounds of active rows are set from d* itself (the
    differences as computed in floating point), so that they hold with equality exactly.
    """
    D = difference_matrix(n, nq)
    lam_scale = np.abs(np.diag(H)).mean()

    def side(values: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lo = values - rng.uniform(0.05, 1.0, values.size)
        hi = values + rng.uniform(0.05, 1.0, values.size)
        lo[rng.random(values.size) < 0.15] = -np.inf
        hi[rng.random(values.size) < 0.15] = np.inf
        lam = np.zeros(values.size)
        mag = lam_scale * rng.uniform(0.1, 1.0, values.size)
        for i, s in enumerate(states):
            if s in (UP, UP0):
                hi[i] = values[i]
            if s in (LOW, LOW0):
                lo[i] = values[i]
            if s in (FIX, FIX0):
                lo[i] = hi[i] = values[i]
            lam[i] = {UP: mag[i], LOW: -mag[i], FIX: rng.choice([-1.0, 1.0]) * mag[i]}.get(int(s), 0.0)
        return lo, hi, lam

    box, vel = np.asarray(box), np.asarray(vel)
    assert not vel[:nq].any(), "rows k = 0 of the rate constraints do not exist"
    lo, hi, lam_box = side(d_star, box)
    vlo, vhi, lam_vel = side(D @ d_star, vel)
    vlo[:nq], vhi[:nq], lam_vel[:nq] = -np.inf, np.inf, 0.0
    g = -(H @ d_star + lam_box + D.T @ lam_vel)
    return QP(n, nq, H, g, lo, hi, vlo, vhi, known=d_star.copy())


# --- the reference and the KKT check -----------------------------------------------------------


def objective(qp: QP, d: np.ndarray) -> float:
    return float(0.5 * d @ qp.H @ d + qp.g @ d)


def daqp_reference(qp: QP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """daqp on the dense form: A = [I; D rows k >= 1] (the identity as daqp's simple bounds).

    Fails the test when daqp does not report an optimum. daqp's multipliers satisfy
    H x + f + A' lam = 0, lam > 0 on upper-active and < 0 on lower-active rows: CasADi's convention,
    so they split into (lam_box, lam_vel) unchanged (test_daqp_multiplier_convention checks it).
    """
    nv, nq = qp.nv, qp.nq
    A = difference_matrix(qp.n, nq)[nq:]
    bu = np.concatenate([qp.hi, qp.vhi[nq:]])
    bl = np.concatenate([qp.lo, qp.vlo[nq:]])
    x, _, exitflag, info = daqp.solve(qp.H, qp.g, A, bu, bl, primal_tol=1e-12, dual_tol=1e-12, iter_limit=100_000)
    assert exitflag == 1, f"the reference daqp did not solve the instance (exit flag {exitflag})"
    lam = np.asarray(info["lam"], dtype=float)
    return np.asarray(x, dtype=float), lam[:nv], np.concatenate([np.zeros(nq), lam[nv:]])


def kkt_violations(qp: QP, d: np.ndarray, lam_box: np.ndarray, lam_vel: np.ndarray) -> list[str]:
    """What fails in the KKT conditions of (d, lam_box, lam_vel); empty when they hold.

    Primal feasibility to FEAS_TOL (1 + ||d||_inf); stationarity to KKT_TOL (1 + ||g|| + ||H|| ||d||),
    inf-norms; a multiplier beyond that same noise floor must have its sign's side active (to the
    feasibility tolerance): positive only at an upper bound, negative only at a lower bound, so 0
    (to the floor) where inactive; the rate rows k = 0, which do not exist, exactly 0.
    """
    out: list[str] = []
    if not (np.isfinite(d).all() and np.isfinite(lam_box).all() and np.isfinite(lam_vel).all()):
        return ["not finite: d, lam_box or lam_vel"]
    nq = qp.nq
    D = difference_matrix(qp.n, nq)
    dnorm = np.abs(d).max(initial=0.0)
    ftol = FEAS_TOL * (1 + dnorm)
    floor = KKT_TOL * (1 + np.abs(qp.g).max(initial=0.0) + np.abs(qp.H).sum(axis=1).max(initial=0.0) * dnorm)
    Dd = D @ d
    for name, val, lo, hi, lam, rows in (
        ("box", d, qp.lo, qp.hi, lam_box, range(qp.nv)),
        ("rate", Dd, qp.vlo, qp.vhi, lam_vel, range(nq, qp.nv)),
    ):
        for i in rows:
            if val[i] < lo[i] - ftol or val[i] > hi[i] + ftol:
                out.append(f"{name} infeasible: row {i}: {lo[i]!r} <= {val[i]!r} <= {hi[i]!r}")
            at_hi = np.isfinite(hi[i]) and val[i] >= hi[i] - ftol
            at_lo = np.isfinite(lo[i]) and val[i] <= lo[i] + ftol
            if (lam[i] > floor and not at_hi) or (lam[i] < -floor and not at_lo):
                out.append(f"{name} multiplier sign: row {i}: lam {lam[i]!r} with {lo[i]!r} <= {val[i]!r} <= {hi[i]!r}")
    if np.any(lam_vel[:nq] != 0.0):
        out.append(f"rate row 0 multiplier: lam_vel[:NQ] = {lam_vel[:nq]} (those rows do not exist)")
    r = qp.H @ d + qp.g + lam_box + D.T @ lam_vel
    if np.abs(r).max() > floor:
        out.append(f"stationarity: ||H d + g + lam_box + D' lam_vel||_inf = {np.abs(r).max():.3e} > {floor:.3e}")
    return out


# --- the C solver ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Result:
    ret: int
    status: int
    iterations: int
    factorizations: int
    n_active: int
    d: np.ndarray
    lam_box: np.ndarray
    lam_vel: np.ndarray
    fixed: int = 0  # rows of the guess that fixed their variable (the reduced start)


_DOUBLES = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
_INTS = np.ctypeslib.ndpointer(dtype=np.intc, flags="C_CONTIGUOUS")
_BYTES = np.ctypeslib.ndpointer(dtype=np.int8, flags="C_CONTIGUOUS")


def compile_harness(n: int, nq: int, folder: Path) -> ctypes.CDLL:
    so = folder / f"gn_qp_{n}x{nq}.so"
    argv = [find_compiler(), f"-DLAC_N={n}", f"-DLAC_NQ={nq}", "-O2", "-fPIC", "-shared"]
    argv += ["-I", str(GN_QP_DIR), str(HARNESS), "-o", str(so), "-lm"]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, f"{' '.join(argv)} failed:\n{res.stdout}{res.stderr}"
    lib = ctypes.CDLL(str(so))
    lib.qp_dense.restype = ctypes.c_int
    lib.qp_dense.argtypes = [_DOUBLES] * 6 + [ctypes.c_int] + [_DOUBLES] * 3 + [_INTS]
    lib.qp_dense_warm.restype = ctypes.c_int
    lib.qp_dense_warm.argtypes = (
        [_DOUBLES] * 6 + [_INTS, _BYTES, ctypes.c_int] + [_DOUBLES] * 3 + [_INTS, _INTS, _BYTES]
    )
    return lib


@pytest.fixture(scope="module")
def qp_lib(tmp_path_factory):
    """lib(n, nq): the harness compiled for that size, once per module."""
    folder = tmp_path_factory.mktemp("gn_qp")
    cache: dict[tuple[int, int], ctypes.CDLL] = {}

    def get(n: int, nq: int) -> ctypes.CDLL:
        if (n, nq) not in cache:
            cache[n, nq] = compile_harness(n, nq, folder)
        return cache[n, nq]

    return get


def solve(lib_for, qp: QP, max_iter: int = 0) -> Result:
    """One call of lac_qp_solve; outputs start as NaN (an output left unset shows), inputs must come back unchanged."""
    lib = lib_for(qp.n, qp.nq)
    inputs = [np.ascontiguousarray(a, dtype=np.float64) for a in (qp.H, qp.g, qp.lo, qp.hi, qp.vlo, qp.vhi)]
    before = [a.copy() for a in inputs]
    d, lam_box, lam_vel = (np.full(qp.nv, np.nan) for _ in range(3))
    info = np.full(5, -7, dtype=np.intc)
    ret = lib.qp_dense(*inputs, max_iter, d, lam_box, lam_vel, info)
    assert ret != -1, "the harness could not allocate the work memory"
    for a, b in zip(inputs, before):
        assert np.array_equal(a, b, equal_nan=True), "lac_qp_solve changed an input"
    assert ret == info[0], f"the return value {ret} differs from info->status {info[0]}"
    return Result(int(ret), int(info[0]), int(info[1]), int(info[2]), int(info[3]), d, lam_box, lam_vel, int(info[4]))


def assert_optimal(qp: QP, res: Result, starts: int = 1) -> None:
    """Status, counters, KKT conditions, daqp's solution and the known minimiser.

    ``starts``: the factorisations allowed. A cold solve factorises once; a solve from a guess at
    most three times (two reduced starts, then the start on H).
    """
    assert res.status == OPTIMAL, f"status {res.status}, expected {OPTIMAL} (optimal)"
    assert 1 <= res.factorizations <= starts, f"{res.factorizations} factorisations, at most {starts} allowed"
    assert 0 <= res.fixed <= res.n_active, (res.fixed, res.n_active)
    n_rows = qp.nv + (qp.n - 1) * qp.nq
    assert 0 <= res.iterations, res.iterations
    violations = kkt_violations(qp, res.d, res.lam_box, res.lam_vel)
    assert not violations, "\n".join(violations[:10])
    # Constraints with a multiplier beyond the noise floor are in the working set.
    floor = KKT_TOL * (1 + np.abs(qp.g).max() + np.abs(qp.H).sum(axis=1).max() * np.abs(res.d).max())
    binding = int((np.abs(res.lam_box) > floor).sum() + (np.abs(res.lam_vel) > floor).sum())
    assert binding <= res.n_active <= n_rows, f"n_active {res.n_active}: {binding} multipliers bind, {n_rows} rows"
    d_ref, _, _ = daqp_reference(qp)
    f, f_ref = objective(qp, res.d), objective(qp, d_ref)
    assert abs(f - f_ref) <= OBJ_TOL * max(1.0, abs(f_ref)), f"objective {f!r}, daqp {f_ref!r}"
    err = np.abs(res.d - d_ref).max()
    assert err <= D_TOL * (1 + np.abs(d_ref).max()), f"||d - d_daqp||_inf = {err:.3e}"
    if qp.known is not None:
        err = np.abs(res.d - qp.known).max()
        assert err <= D_TOL * (1 + np.abs(qp.known).max()), f"||d - d_known||_inf = {err:.3e}"


# --- the reference itself (no C needed) -------------------------------------------------------


def kkt_instance(n: int, nq: int, seed: int) -> QP:
    """A mix of free, active, degenerate and fixed constraints with a known minimiser."""
    rng = np.random.default_rng([7, n, nq, seed])
    nv = n * nq
    H = random_h(rng, n, nq, seed)
    states = np.array([FREE, FREE, FREE, UP, LOW, UP0, LOW0, FIX, FIX0])
    box = rng.choice(states, nv, p=[0.2, 0.2, 0.2, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05])
    vel = rng.choice(states[:7], nv, p=[0.3, 0.3, 0.2, 0.07, 0.07, 0.03, 0.03])
    vel[:nq] = FREE
    return from_kkt(H, n, nq, rng.normal(size=nv), box, vel, rng)


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(3))
def test_reference_solves_the_known_instances(n, nq, seed):
    """daqp finds the known minimiser and its multipliers pass the KKT check: the check accepts a true solution."""
    qp = kkt_instance(n, nq, seed)
    d, lam_box, lam_vel = daqp_reference(qp)
    assert np.abs(d - qp.known).max() <= D_TOL * (1 + np.abs(qp.known).max())
    assert not kkt_violations(qp, d, lam_box, lam_vel)


def test_daqp_multiplier_convention():
    """min 1/2 d^2 - 2 d with d <= 1: lam = 1 > 0 at the upper bound; with d >= 3: lam = -1 at the lower."""
    H, f, A = np.eye(1), np.array([-2.0]), np.zeros((0, 1))
    _, _, flag, info = daqp.solve(H, f, A, np.array([1.0]), np.array([-np.inf]))
    assert flag == 1 and info["lam"][0] == pytest.approx(1.0)
    _, _, flag, info = daqp.solve(H, f, A, np.array([np.inf]), np.array([3.0]))
    assert flag == 1 and info["lam"][0] == pytest.approx(-1.0)


@pytest.mark.parametrize("seed", range(4))
def test_kkt_check_rejects_perturbed_solutions(seed):
    """Each perturbation of a true solution is caught, and caught for its own reason."""
    qp = kkt_instance(5, 3, seed)
    d, lam_box, lam_vel = daqp_reference(qp)
    assert not kkt_violations(qp, d, lam_box, lam_vel)
    free = np.flatnonzero((d > qp.lo + 0.01) & (d < qp.hi - 0.01))
    up = np.flatnonzero((lam_box > 1e-3) & (qp.lo < qp.hi))
    assert free.size and up.size, "the instance must have free and upper-active coordinates"
    i, u = free[0], up[0]

    def reasons(qp2=qp, d2=d, lb=lam_box, lv=lam_vel) -> str:
        return " | ".join(kkt_violations(qp2, d2, lb, lv))

    shift = np.zeros(qp.nv)
    shift[i] = 1e-6 * (1 + np.abs(d).max())
    assert "stationarity" in reasons(d2=d + shift)
    over = d.copy()
    over[u] += 1e-7
    assert "box infeasible" in reasons(d2=over)
    # The same point and multipliers, the bound moved to the other side: lam > 0 at a lower bound.
    lo, hi = qp.lo.copy(), qp.hi.copy()
    lo[u], hi[u] = d[u], d[u] + 1.0
    assert "box multiplier sign" in reasons(qp2=replace(qp, lo=lo, hi=hi))
    # The bound moved away: a positive multiplier on an inactive constraint.
    hi = qp.hi.copy()
    hi[u] = d[u] + 1.0
    assert "box multiplier sign" in reasons(qp2=replace(qp, hi=hi))
    lv = lam_vel.copy()
    lv[0] = 1e-30
    assert "rate row 0" in reasons(lv=lv)
    nan = d.copy()
    nan[i] = np.nan
    assert "not finite" in reasons(d2=nan)


def test_generators_make_the_instances_they_promise():
    """Condition numbers, band structure, the real problem's diagonal range, bounds around a feasible point."""
    rng = np.random.default_rng(3)
    for cond in (1.0, 1e3, 1e6):
        H = banded_spd(rng, 10, 14, cond)
        assert np.allclose(H, H.T) and not (H * ~band_mask(10, 14)).any()
        assert np.linalg.cond(H) == pytest.approx(cond, rel=1e-6)
    H = real_like_spd(rng, 10, 14)
    assert not (H * ~band_mask(10, 14)).any() and np.linalg.eigvalsh(H)[0] > 0
    assert 2e4 <= np.diag(H).min() and np.diag(H).max() <= 5e5 * 1.2
    for seed in range(8):
        qp = random_qp(5, 3, seed)
        assert (qp.lo <= qp.hi).all() and (qp.vlo <= qp.vhi).all()
        assert daqp_reference(qp)[0].shape == (15,)  # feasible, by construction around p
        inside = (qp.lo <= 0).all() and (qp.hi >= 0).all()
        assert inside == (seed % 2 == 0)


# --- random instances --------------------------------------------------------------------------


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(50))
def test_random_instances_match_daqp(qp_lib, n, nq, seed):
    qp = random_qp(n, nq, seed)
    assert_optimal(qp, solve(qp_lib, qp))


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(5))
def test_mixed_kkt_instances_have_the_known_minimiser(qp_lib, n, nq, seed):
    qp = kkt_instance(n, nq, seed)
    assert_optimal(qp, solve(qp_lib, qp))


# --- degenerate families -----------------------------------------------------------------------


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(5))
def test_optimum_on_a_bound_with_zero_multiplier(qp_lib, n, nq, seed):
    """Some d*_i = hi_i (or lo_i) with the unconstrained gradient exactly 0 there: weakly active bounds."""
    rng = np.random.default_rng([11, n, nq, seed])
    nv = n * nq
    box = np.full(nv, FREE)
    weak = rng.choice(nv, max(1, nv // 3), replace=False)
    box[weak] = rng.choice([UP0, LOW0], weak.size)
    qp = from_kkt(random_h(rng, n, nq, seed), n, nq, rng.normal(size=nv), box, np.full(nv, FREE), rng)
    # The gradient at d* is exactly -lam = 0 on those coordinates: the degenerate case it should be.
    grad = qp.H @ qp.known + qp.g
    assert np.abs(grad[weak]).max() <= 1e-12 * (1 + np.abs(qp.g).max())
    assert_optimal(qp, solve(qp_lib, qp))


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(5))
def test_fixed_coordinates(qp_lib, n, nq, seed):
    """lo = hi on some coordinates: d equals them (to the feasibility tolerance), the multiplier of either sign."""
    rng = np.random.default_rng([13, n, nq, seed])
    nv = n * nq
    box = rng.choice([FREE, UP, LOW, FIX, FIX0], nv, p=[0.4, 0.1, 0.1, 0.3, 0.1])
    box[0] = FIX
    qp = from_kkt(random_h(rng, n, nq, seed), n, nq, rng.normal(size=nv), box, np.full(nv, FREE), rng)
    res = solve(qp_lib, qp)
    assert_optimal(qp, res)
    fixed = qp.lo == qp.hi
    assert np.abs(res.d[fixed] - qp.lo[fixed]).max() <= FEAS_TOL * (1 + np.abs(res.d).max())


def diagonally_dominant(rng: np.random.Generator, n: int, nq: int) -> np.ndarray:
    """Banded SPD H = E (I + S) E, E diagonal (1..1e3 squared), S's absolute row sums at most 1/4."""
    nv = n * nq
    S = rng.normal(size=(nv, nv)) * band_mask(n, nq)
    S = (S + S.T) / 2
    np.fill_diagonal(S, 0.0)
    S *= 0.25 / max(np.abs(S).sum(axis=1).max(), 1e-300)
    diag = 10.0 ** rng.uniform(0, 3, nv)
    return np.sqrt(diag)[:, None] * (np.eye(nv) + S) * np.sqrt(diag)[None, :]


@pytest.mark.parametrize("n, nq", SIZES)
@pytest.mark.parametrize("seed", range(5))
def test_every_box_bound_active(qp_lib, n, nq, seed):
    """The unconstrained minimiser lies outside the box in every coordinate, and every box bound binds."""
    rng = np.random.default_rng([17, n, nq, seed])
    nv = n * nq
    H = diagonally_dominant(rng, n, nq)
    sign = rng.choice([-1.0, 1.0], nv)
    d_star = rng.normal(size=nv)
    # x_unconstrained = d* + s, beyond the active side everywhere; lam = H s has the signs of s, since
    # H = E (I + S) E with I + S diagonally dominant and the magnitudes of E s within a factor 2.
    s = sign * rng.uniform(1.0, 2.0, nv) / np.sqrt(np.diag(H))
    lam = H @ s
    assert (np.sign(lam) == sign).all()
    lo = np.where(sign < 0, d_star, d_star - rng.uniform(0.1, 1.0, nv))
    hi = np.where(sign > 0, d_star, d_star + rng.uniform(0.1, 1.0, nv))
    inf = np.full(nv, np.inf)
    qp = QP(n, nq, H, -(H @ d_star + lam), lo, hi, -inf, inf, known=d_star)
    x_free = np.linalg.solve(H, -qp.g)
    assert ((x_free > hi) | (x_free < lo)).all()
    res = solve(qp_lib, qp)
    assert_optimal(qp, res)
    assert res.n_active == nv
    assert (np.sign(res.lam_box) == sign).all()


@pytest.mark.parametrize("n, nq", SIZES[1:])
@pytest.mark.parametrize("seed", range(5))
def test_upper_and_lower_bounds_both_active(qp_lib, n, nq, seed):
    """Upper and lower sides active together, box and rate rows, with nonzero multipliers.

    A rate row is active only where neither of its two coordinates has an active box bound, so the
    active normals are linearly independent and the multipliers unique: their signs are the constructed ones.
    """
    rng = np.random.default_rng([19, n, nq, seed])
    nv = n * nq
    box = rng.choice([FREE, UP, LOW], nv, p=[0.4, 0.3, 0.3])
    box[0], box[-1] = UP, LOW
    vel = rng.choice([FREE, UP, LOW], nv, p=[0.4, 0.3, 0.3])
    vel[:nq] = FREE
    vel[nq:][(box[nq:] != FREE) | (box[:-nq] != FREE)] = FREE
    qp = from_kkt(random_h(rng, n, nq, seed), n, nq, rng.normal(size=nv), box, vel, rng)
    res = solve(qp_lib, qp)
    assert_optimal(qp, res)
    assert (res.lam_box[box == UP] > 0).all() and (res.lam_box[box == LOW] < 0).all()
    assert (res.lam_vel[vel == UP] > 0).all() and (res.lam_vel[vel == LOW] < 0).all()


# Joint chains with linearly dependent active constraints: (box states of d_0..d_3, rate states of rows 1..3).
CHAINS = {
    "hi-lo-with-difference-at-vlo": ((UP, LOW, FREE, FREE), (LOW, FREE, FREE)),
    "alternating-with-every-difference-active": ((UP, LOW, UP, LOW), (LOW, UP, LOW)),
    "equal-at-hi-with-zero-rate": ((UP, UP, FREE, FREE), (FIX, FREE, FREE)),
    "fixed-ends-with-differences-active": ((FIX, FREE, FREE, FIX), (UP, UP, UP)),
    "weak-everywhere": ((UP0, LOW0, UP0, FREE), (LOW0, UP0, FREE)),
}


@pytest.mark.parametrize("chain", CHAINS)
@pytest.mark.parametrize("n, nq", [(5, 3), (10, 14)])
@pytest.mark.parametrize("seed", range(2))
def test_rate_and_box_constraints_active_on_one_joint_chain(qp_lib, chain, n, nq, seed):
    """Linearly dependent active constraints: e.g. d_{k-1}[j] at hi, d_k[j] at lo and their difference at vlo."""
    rng = np.random.default_rng([23, n, nq, seed, list(CHAINS).index(chain)])
    nv = n * nq
    box_chain, vel_chain = CHAINS[chain]
    box = rng.choice([FREE, UP, LOW], nv, p=[0.7, 0.15, 0.15])
    vel = np.full(nv, FREE)
    d_star = rng.normal(size=nv)
    for j in range(min(nq, 2)):
        k0 = int(rng.integers(0, n - 3))
        for m, s in enumerate(box_chain):
            box[(k0 + m) * nq + j] = s
        for m, s in enumerate(vel_chain):
            vel[(k0 + m + 1) * nq + j] = s
        if chain == "equal-at-hi-with-zero-rate":
            d_star[(k0 + 1) * nq + j] = d_star[k0 * nq + j]  # the difference 0 = vlo = vhi
    qp = from_kkt(random_h(rng, n, nq, seed), n, nq, d_star, box, vel, rng)
    assert_optimal(qp, solve(qp_lib, qp))


@pytest.mark.parametrize("row", ["box", "rate"])
@pytest.mark.parametrize("n, nq", SIZES[1:])
def test_a_violation_ten_times_the_tolerance_is_not_left(qp_lib, row, n, nq):
    """The unconstrained minimiser beyond one bound by 10 x the feasibility tolerance, within it elsewhere:
    the solution must move onto the bound (a solver that takes 1e-8 violations for feasible fails here)."""
    rng = np.random.default_rng([47, n, nq, row == "box"])
    nv = n * nq
    H = banded_spd(rng, n, nq, 1e3)
    d_star = rng.normal(size=nv)
    box, vel = np.full(nv, FREE), np.full(nv, FREE)
    i = int(rng.integers(nq, nv))
    (box if row == "box" else vel)[i] = UP
    qp = from_kkt(H, n, nq, d_star, box, vel, rng)
    # Replace the constructed multiplier by mu, so that the unconstrained minimiser d* + mu H^-1 a exceeds the
    # bound a'd <= a'd* by exactly delta, with a the row's normal (e_i, or row i of D).
    a = np.eye(nv)[i] if row == "box" else difference_matrix(n, nq)[i]
    delta = 10 * FEAS_TOL * (1 + np.abs(d_star).max() + 1.0)
    mu = delta / (a @ np.linalg.solve(H, a))
    qp = replace(qp, g=-(H @ d_star + mu * a))
    x_free = np.linalg.solve(H, -qp.g)
    assert a @ x_free - a @ d_star == pytest.approx(delta, rel=1e-6)
    assert_optimal(qp, solve(qp_lib, qp))


@pytest.mark.parametrize("seed", range(3))
def test_twenty_active_bounds(qp_lib, seed):
    """The real size with 20 binding box bounds; the iteration count is printed (a measurement, not a requirement)."""
    n, nq = 10, 14
    rng = np.random.default_rng([29, seed])
    nv = n * nq
    box = np.full(nv, FREE)
    active = rng.choice(nv, 20, replace=False)
    box[active] = rng.choice([UP, LOW], 20)
    qp = from_kkt(real_like_spd(rng, n, nq), n, nq, rng.normal(size=nv), box, np.full(nv, FREE), rng)
    res = solve(qp_lib, qp)
    assert_optimal(qp, res)
    print(f"\n20 active bounds (seed {seed}): {res.iterations} working-set changes, n_active {res.n_active}")


def test_rate_rows_zero_are_ignored(qp_lib):
    """Contradictory values in the rows k = 0 of vlo / vhi change nothing; those multipliers stay 0."""
    for n, nq in SIZES:
        qp = random_qp(n, nq, 2)
        vlo, vhi = qp.vlo.copy(), qp.vhi.copy()
        vlo[:nq], vhi[:nq] = 5.0, -5.0
        a, b = solve(qp_lib, qp), solve(qp_lib, replace(qp, vlo=vlo, vhi=vhi))
        assert_optimal(qp, a)
        assert b.status == OPTIMAL
        assert np.array_equal(a.d, b.d) and np.array_equal(a.lam_vel, b.lam_vel)
        assert not b.lam_vel[:nq].any()


@pytest.mark.parametrize("n, nq", SIZES)
def test_no_finite_bound_is_one_solve(qp_lib, n, nq):
    """With every bound infinite the minimiser is -H^-1 g, with no working-set change and nothing active."""
    rng = np.random.default_rng([31, n, nq])
    nv = n * nq
    inf = np.full(nv, np.inf)
    H = banded_spd(rng, n, nq, 1e3)
    qp = QP(n, nq, H, rng.normal(size=nv), -inf, inf, -inf, inf)
    qp = replace(qp, known=np.linalg.solve(H, -qp.g))
    res = solve(qp_lib, qp)
    assert_optimal(qp, res)
    assert res.iterations == 0 and res.n_active == 0
    assert not res.lam_box.any() and not res.lam_vel.any()


def test_max_iter_zero_and_negative_mean_the_default_cap(qp_lib):
    qp = random_qp(10, 14, 5)
    a, b = solve(qp_lib, qp, 0), solve(qp_lib, qp, -1)
    assert_optimal(qp, a)
    assert b.status == OPTIMAL and np.array_equal(a.d, b.d) and a.iterations == b.iterations


def test_solves_in_two_threads_equal_the_sequential_solves(qp_lib):
    """Each call owns its work memory: concurrent solves (ctypes releases the GIL) give the sequential results."""
    qps = [random_qp(10, 14, seed) for seed in range(8)]
    expected = [solve(qp_lib, qp) for qp in qps]
    solved: dict[int, int] = {}
    errors: list[BaseException] = []

    def run(indices):
        try:
            for _ in range(20):
                for i in indices:
                    res = solve(qp_lib, qps[i])
                    assert np.array_equal(res.d, expected[i].d), f"instance {i} differs under threads"
                    solved[i] = solved.get(i, 0) + 1
        except BaseException as exc:  # re-raised below: a thread's failure must fail the test
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(range(t, 8, 2),)) for t in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    assert solved == dict.fromkeys(range(8), 20)


# --- failure statuses --------------------------------------------------------------------------


def cap_candidates() -> list[QP]:
    """Instances whose optimum needs several working-set changes from any start: the unconstrained
    minimiser far outside the box, coupled H, so that neither it nor its projection is the optimum."""
    out = []
    for seed in range(6):
        rng = np.random.default_rng([37, seed])
        n, nq = 5, 3
        H = banded_spd(rng, n, nq, 1e3)
        inf = np.full(n * nq, np.inf)
        g = -H @ rng.normal(scale=5.0, size=n * nq)
        out.append(QP(n, nq, H, g, -np.ones(n * nq), np.ones(n * nq), -inf, inf))
    return out


def needing_several_changes(qp_lib) -> list[tuple[QP, int]]:
    """The candidates that the solver, uncapped, solves with 2 or more working-set changes, and that count."""
    hard = []
    for qp in cap_candidates():
        res = solve(qp_lib, qp)
        assert_optimal(qp, res)
        if res.iterations >= 2:
            hard.append((qp, res.iterations))
    assert hard, "no candidate needed 2 or more working-set changes"
    return hard


def test_cap_is_reported_as_a_failure(qp_lib):
    """max_iter = 1 (and one change fewer than needed) on an instance that needs several: status CAP."""
    for qp, needed in needing_several_changes(qp_lib):
        for cap in sorted({1, needed - 1}):
            res = solve(qp_lib, qp, cap)
            assert res.status == CAP, f"max_iter {cap} of {needed} needed: status {res.status}, expected {CAP} (cap)"
            # info->iterations counts the working-set changes made; the cap allows max_iter of them.
            assert res.iterations == cap, f"max_iter {cap}: {res.iterations} working-set changes reported"


INFEASIBLE_CASES = [
    "fixed-ends-too-far-for-one-step",
    "fixed-ends-too-far-for-four-steps",
    "box-crossed",
    "rate-crossed",
    "box-sides-apart-beyond-the-rate",
]


def infeasible_qp(case: str) -> QP:
    rng = np.random.default_rng(41)
    n, nq = (5, 1) if case == "fixed-ends-too-far-for-four-steps" else (3, 2)
    nv = n * nq
    inf = np.full(nv, np.inf)
    lo, hi, vlo, vhi = -inf.copy(), inf.copy(), -inf.copy(), inf.copy()
    if case == "fixed-ends-too-far-for-one-step":  # d_0 = 1, d_1 = -1, |d_1 - d_0| <= 0.5
        lo[0] = hi[0] = 1.0
        lo[nq] = hi[nq] = -1.0
        vlo[nq], vhi[nq] = -0.5, 0.5
    elif case == "fixed-ends-too-far-for-four-steps":  # d_0 = 0, d_4 = 1, |steps| <= 0.2: reach 0.8
        lo[0] = hi[0] = 0.0
        lo[4] = hi[4] = 1.0
        vlo[1:], vhi[1:] = -0.2, 0.2
    elif case == "box-crossed":
        lo[3], hi[3] = 0.5, 0.4
    elif case == "rate-crossed":
        vlo[nq + 1], vhi[nq + 1] = 0.1, -0.1
    else:  # d_0 in [1, 2], d_1 in [-3, -1], d_1 - d_0 >= -0.5: no equalities anywhere
        lo[0], hi[0], lo[nq], hi[nq] = 1.0, 2.0, -3.0, -1.0
        vlo[nq] = -0.5
    H = banded_spd(rng, n, nq, 10.0)
    return QP(n, nq, H, rng.normal(size=nv), lo, hi, vlo, vhi)


@pytest.mark.parametrize("case", INFEASIBLE_CASES)
def test_infeasible_constraints(qp_lib, case):
    qp = infeasible_qp(case)
    # The reference agrees that no point exists (daqp's exit flag -1: primal infeasible).
    nq = qp.nq
    flag = daqp.solve(
        qp.H,
        qp.g,
        difference_matrix(qp.n, nq)[nq:],
        np.concatenate([qp.hi, qp.vhi[nq:]]),
        np.concatenate([qp.lo, qp.vlo[nq:]]),
    )[2]
    assert flag == -1, flag
    res = solve(qp_lib, qp)
    assert res.status == INFEASIBLE, f"status {res.status}, expected {INFEASIBLE} (infeasible)"


NOT_PD_CASES = ["negative-diagonal", "indefinite-coupling", "zero", "negative-definite"]


def not_pd_qp(case: str) -> QP:
    rng = np.random.default_rng(43)
    n, nq = 5, 3
    nv = n * nq
    H = banded_spd(rng, n, nq, 10.0)
    H = H / np.abs(np.diag(H)).min()
    if case == "negative-diagonal":
        H[7, 7] = -1.0
    elif case == "indefinite-coupling":  # every pivot positive until the coupled pair: [[1, 3], [3, 1]]-like
        H[8, 2] = H[2, 8] = 3.0 * np.sqrt(H[2, 2] * H[8, 8])
    elif case == "zero":
        H = np.zeros((nv, nv))
    else:
        H = -H
    assert np.linalg.eigvalsh(H)[0] <= 0.0
    inf = np.full(nv, np.inf)
    return QP(n, nq, H, rng.normal(size=nv), -np.ones(nv), np.ones(nv), -inf, inf)


@pytest.mark.parametrize("case", NOT_PD_CASES)
def test_not_positive_definite_h(qp_lib, case):
    res = solve(qp_lib, not_pd_qp(case))
    assert res.status == NOT_PD, f"status {res.status}, expected {NOT_PD} (H not positive definite)"


NONFINITE_CASES = ["nan-g", "inf-g", "nan-H", "inf-H", "nan-lo", "nan-hi", "nan-vlo", "nan-vhi"]


def nonfinite_qp(case: str) -> QP:
    qp = random_qp(5, 3, 4)
    what, field = case.split("-")
    bad = np.nan if what == "nan" else np.inf
    arrays = {f: getattr(qp, f).copy() for f in ("H", "g", "lo", "hi", "vlo", "vhi")}
    if field == "H":
        arrays["H"][7, 4] = arrays["H"][4, 7] = bad  # block (2, 1): a lower block the solver reads
    else:
        arrays[field][7] = bad  # row 7 is stage 2: a rate row that exists
    return replace(qp, **arrays)


@pytest.mark.parametrize("case", NONFINITE_CASES)
def test_nonfinite_input(qp_lib, case):
    res = solve(qp_lib, nonfinite_qp(case))
    assert res.status == NONFINITE, f"status {res.status}, expected {NONFINITE} (NaN / inf input)"


def test_every_status_code_is_reached(qp_lib):
    """One instance for each status 0..4: the failure paths exist, each with its own code."""
    cap_qp = needing_several_changes(qp_lib)[0][0]
    cases = {
        OPTIMAL: (random_qp(10, 14, 1), 0),
        CAP: (cap_qp, 1),
        NOT_PD: (not_pd_qp("indefinite-coupling"), 0),
        INFEASIBLE: (infeasible_qp("fixed-ends-too-far-for-one-step"), 0),
        NONFINITE: (nonfinite_qp("nan-g"), 0),
    }
    reached = {code: solve(qp_lib, qp, max_iter).status for code, (qp, max_iter) in cases.items()}
    assert reached == {code: code for code in range(5)}


# --- warm starts: a guess of the active set -----------------------------------------------------


def solve_warm(lib_for, qp: QP, rows, sides) -> tuple[Result, np.ndarray, np.ndarray]:
    """lac_qp_solve_warm with the guess (rows, sides); also the active set it ends with."""
    lib = lib_for(qp.n, qp.nq)
    inputs = [np.ascontiguousarray(a, dtype=np.float64) for a in (qp.H, qp.g, qp.lo, qp.hi, qp.vlo, qp.vhi)]
    rows = np.ascontiguousarray(rows, dtype=np.intc)
    sides = np.ascontiguousarray(sides, dtype=np.int8)
    d, lam_box, lam_vel = (np.full(qp.nv, np.nan) for _ in range(3))
    info = np.full(5, -7, dtype=np.intc)
    act, act_sides = np.full(qp.nv, -1, dtype=np.intc), np.zeros(qp.nv, dtype=np.int8)
    ret = lib.qp_dense_warm(*inputs, rows, sides, len(rows), d, lam_box, lam_vel, info, act, act_sides)
    assert ret != -1 and ret == info[0]
    res = Result(int(ret), int(info[0]), int(info[1]), int(info[2]), int(info[3]), d, lam_box, lam_vel, int(info[4]))
    return res, act[: res.n_active].copy(), act_sides[: res.n_active].copy()


@pytest.mark.parametrize("n, nq", [(3, 2), (5, 3), (10, 14)])
@pytest.mark.parametrize("seed", range(8))
def test_warm_start_from_any_guess_gives_the_cold_solution(qp_lib, n, nq, seed):
    """The guess only changes the path: the exact active set, a neighbouring QP's, and junk
    (out-of-range rows, unused stage-0 rate rows, repeats, wrong sides) all end at daqp's optimum."""
    qp = random_qp(n, nq, 4000 + seed)
    cold, act, sides = solve_warm(qp_lib, qp, [], [])
    assert_optimal(qp, cold)
    warm, act2, sides2 = solve_warm(qp_lib, qp, act, sides)
    assert_optimal(qp, warm)  # the exact guess: one factorisation, the reduced start's
    assert np.allclose(warm.d, cold.d, rtol=0, atol=1e-9 * (1 + np.abs(cold.d).max()))
    assert sorted(zip(act2.tolist(), sides2.tolist())) == sorted(zip(act.tolist(), sides.tolist()))
    rng = np.random.default_rng(seed)
    nearby = dataclasses.replace(qp, g=qp.g + 0.05 * np.abs(qp.g).max() * rng.normal(size=qp.nv))
    assert_optimal(nearby, solve_warm(qp_lib, nearby, act, sides)[0], starts=3)
    junk = rng.integers(-5, 2 * qp.nv + 5, size=qp.nv)
    junk_sides = rng.choice([-1, 1], size=qp.nv)
    junk = np.concatenate([junk, np.arange(qp.nv, qp.nv + qp.nq), act, act])  # unused rows and repeats
    junk_sides = np.concatenate([junk_sides, np.ones(qp.nq, dtype=int), sides, -sides])
    assert_optimal(qp, solve_warm(qp_lib, qp, junk, junk_sides)[0], starts=3)


def test_the_exact_guess_needs_no_backward_solve_per_constraint(qp_lib):
    """From the optimum's own active set the method only re-adds it: each row either fixes its variable
    (the reduced start) or is re-added once, with no drop and one factorisation."""
    qp = random_qp(10, 14, 4100)
    cold, act, sides = solve_warm(qp_lib, qp, [], [])
    assert cold.n_active >= 5, "the instance must bind several constraints"
    warm, _, _ = solve_warm(qp_lib, qp, act, sides)
    assert warm.factorizations == 1 and warm.fixed > 0, warm
    assert warm.iterations + warm.fixed == cold.n_active <= cold.iterations, (warm, cold.n_active, cold.iterations)


# --- the reduced start: guessed rows that fix their variable ------------------------------------


def velocity_chain_qp(n: int, nq: int, seed: int) -> tuple[QP, int]:
    """The SQP's usual binding case, with a known minimiser: joints moving at a velocity limit.

    Some joints have the box row of d_0 active (the first step's limit, which the SQP folds into the
    box) and then their rate rows active for several steps: chains that fix every variable along them.
    One chain starts at a box bound inside the horizon; one is a run of rate rows with no active box
    row before it (it fixes nothing: its rows are the dual method's); one chain row is degenerate (a
    zero multiplier). Other rows are free or active at random. Returns the QP and the number of rows
    that fix a variable from the optimum's own active set (the degenerate row aside).
    """
    rng = np.random.default_rng([53, n, nq, seed])
    nv = n * nq
    box = rng.choice([FREE, UP, LOW], nv, p=[0.9, 0.05, 0.05])
    vel = np.full(nv, FREE)
    joints = rng.permutation(nq)
    fixing = 0
    for c, j in enumerate(joints[: max(1, nq // 2)]):
        side = UP if rng.random() < 0.5 else LOW
        start = 0 if c % 3 != 2 else int(rng.integers(1, n))
        length = int(rng.integers(0, n - start))
        for k in range(n):
            box[k * nq + j] = FREE
            vel[k * nq + j] = FREE
        if c % 3 == 1 and start + 1 < n:  # rate rows only, from stage start + 1: no anchor
            for k in range(start + 1, start + 1 + length):
                vel[k * nq + j] = side
            continue
        box[start * nq + j] = side
        for k in range(start + 1, start + 1 + length):
            vel[k * nq + j] = side
        fixing += 1 + length
        if length and c == 0:  # the chain's last row degenerate: the dual method need not add it
            vel[(start + length) * nq + j] = UP0 if side == UP else LOW0
            fixing -= 1
    vel[:nq] = FREE
    qp = from_kkt(random_h(rng, n, nq, seed), n, nq, rng.normal(size=nv), box, vel, rng)
    return qp, fixing


def solve_warm_limited(lib_for, qp: QP, rows, sides, max_iter: int, deadline: float) -> Result:
    lib = lib_for(qp.n, qp.nq)
    lib.qp_dense_warm_limits.restype = ctypes.c_int
    lib.qp_dense_warm_limits.argtypes = (
        [_DOUBLES] * 6 + [_INTS, _BYTES, ctypes.c_int, ctypes.c_int, ctypes.c_double] + [_DOUBLES] * 3 + [_INTS]
    )
    inputs = [np.ascontiguousarray(a, dtype=np.float64) for a in (qp.H, qp.g, qp.lo, qp.hi, qp.vlo, qp.vhi)]
    rows = np.ascontiguousarray(rows, dtype=np.intc)
    sides = np.ascontiguousarray(sides, dtype=np.int8)
    d, lam_box, lam_vel = (np.full(qp.nv, np.nan) for _ in range(3))
    info = np.full(5, -7, dtype=np.intc)
    ret = lib.qp_dense_warm_limits(*inputs, rows, sides, len(rows), max_iter, deadline, d, lam_box, lam_vel, info)
    assert ret == info[0]
    return Result(int(ret), int(info[0]), int(info[1]), int(info[2]), int(info[3]), d, lam_box, lam_vel, int(info[4]))


@pytest.mark.parametrize("n, nq", [(4, 2), (6, 3), (10, 14)])
@pytest.mark.parametrize("seed", range(12))
def test_velocity_chains_fix_their_variables_in_one_factorisation(qp_lib, n, nq, seed):
    """From the optimum's active set, every row of an anchored chain fixes its variable: one
    factorisation, and only the other rows are working-set changes. The known minimiser, daqp's and
    the KKT conditions (with the fixing rows' multipliers from stationarity) all agree."""
    qp, fixing = velocity_chain_qp(n, nq, seed)
    cold, act, sides = solve_warm(qp_lib, qp, [], [])
    assert_optimal(qp, cold)
    warm, act2, sides2 = solve_warm(qp_lib, qp, act, sides)
    assert_optimal(qp, warm)
    assert warm.fixed >= fixing > 0, (warm.fixed, fixing)
    assert warm.iterations + warm.fixed == cold.n_active, (warm, cold.n_active)
    assert sorted(zip(act2.tolist(), sides2.tolist())) == sorted(zip(act.tolist(), sides.tolist()))
    assert np.allclose(warm.lam_box, cold.lam_box, rtol=1e-7, atol=1e-9 * np.abs(cold.lam_box).max(initial=1.0))
    assert np.allclose(warm.lam_vel, cold.lam_vel, rtol=1e-7, atol=1e-9 * np.abs(cold.lam_vel).max(initial=1.0))


def wrong_guesses(qp: QP, act: np.ndarray, sides: np.ndarray, rng: np.random.Generator) -> dict[str, tuple]:
    """Guesses that are wrong where the reduced start decides: in the rows that fix a variable."""
    nv, nq = qp.nv, qp.nq
    inactive = np.setdiff1d(np.arange(nv), act)
    box_extra = inactive[np.isfinite(qp.hi[inactive])][:3]  # free variables guessed at their upper bound
    flipped = sides.copy()
    flipped[act < nv] *= -1  # active box rows guessed on the other side
    # each active chain guessed one rate row longer than it is
    longer = [c for c in act if c >= nv and c + nq < 2 * nv and c + nq not in act]
    out = {
        "extra-box-rows": (np.concatenate([act, box_extra]), np.concatenate([sides, np.ones(box_extra.size)])),
        "box-sides-flipped": (act, flipped),
        "chains-one-row-longer": (np.concatenate([act, longer]), np.concatenate([sides, np.ones(len(longer))])),
        "half-the-rows": (act[rng.random(act.size) < 0.5], sides[rng.random(act.size) < 0.5]),
    }
    keep = rng.random(act.size) < 0.5
    out["half-the-rows"] = (act[keep], sides[keep])
    return out


@pytest.mark.parametrize("n, nq", [(4, 2), (6, 3), (10, 14)])
@pytest.mark.parametrize("seed", range(12))
def test_wrong_fixing_rows_are_found_and_the_solution_is_the_cold_one(qp_lib, n, nq, seed):
    """A guess that fixes variables wrongly (extra box rows, flipped sides, chains too long, rows
    missing) still ends at the optimum: a fixing row whose multiplier comes out with the wrong sign
    leaves the guess, and a guess that cannot hold at all goes to the start on H."""
    qp, _ = velocity_chain_qp(n, nq, seed)
    cold, act, sides = solve_warm(qp_lib, qp, [], [])
    rng = np.random.default_rng([59, n, nq, seed])
    restarts = 0
    for name, (rows, sds) in wrong_guesses(qp, act, sides, rng).items():
        res, _, _ = solve_warm(qp_lib, qp, rows, sds)
        assert_optimal(qp, res, starts=3)
        assert np.allclose(res.d, cold.d, rtol=0, atol=1e-9 * (1 + np.abs(cold.d).max())), name
        restarts += res.factorizations > 1
    assert seed > 0 or restarts > 0, "no guess needed a second start: the tests do not reach that path"


def test_a_second_start_happens_and_is_counted(qp_lib):
    """Across the instances, wrong guesses reach both the second reduced start and the start on H."""
    starts = Counter()
    for seed in range(12):
        qp, _ = velocity_chain_qp(6, 3, seed)
        _, act, sides = solve_warm(qp_lib, qp, [], [])
        for rows, sds in wrong_guesses(qp, act, sides, np.random.default_rng(seed)).values():
            res, _, _ = solve_warm(qp_lib, qp, rows, sds)
            assert_optimal(qp, res, starts=3)
            starts[res.factorizations, res.fixed > 0] += 1
    assert starts[2, True] > 0, f"no solve ended in a second reduced start: {dict(starts)}"
    assert sum(v for (f, fx), v in starts.items() if not fx and f >= 1) > 0, f"no solve ended on H: {dict(starts)}"


def test_a_guess_whose_fixed_values_break_a_row_is_not_fixed(qp_lib):
    """d_0 and d_1 of one joint guessed at bounds whose difference breaks the rate limit between
    them: the rows of fixed variables must hold, so the reduced start is not taken (fixed 0, one
    factorisation on H), and the solution is the cold one."""
    rng = np.random.default_rng(61)
    n, nq = 3, 2
    nv = n * nq
    inf = np.full(nv, np.inf)
    lo, hi, vlo, vhi = -np.ones(nv), np.ones(nv), -inf.copy(), inf.copy()
    vlo[nq:], vhi[nq:] = -0.5, 0.5
    H = banded_spd(rng, n, nq, 10.0)
    qp = QP(n, nq, H, -H @ np.full(nv, 0.2), lo, hi, vlo, vhi)
    cold = solve(qp_lib, qp)
    res, _, _ = solve_warm(qp_lib, qp, [0, nq], [1, -1])  # d_0[0] = 1, d_1[0] = -1: a step of 2 > 0.5
    assert_optimal(qp, res)
    assert res.fixed == 0 and res.factorizations == 1, res
    assert np.allclose(res.d, cold.d, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(200))
def test_random_guesses_match_daqp(qp_lib, seed):
    """200 random instances, each from a random guess: part of the optimum's active set, rows that
    are not active, unused and repeated rows, random sides."""
    n, nq = [(3, 2), (5, 3), (10, 14), (4, 1)][seed % 4]
    qp = random_qp(n, nq, 5000 + seed) if seed % 2 else velocity_chain_qp(n, nq, seed)[0]
    _, act, sides = solve_warm(qp_lib, qp, [], [])
    rng = np.random.default_rng([67, seed])
    keep = rng.random(act.size) < rng.uniform(0.3, 1.0)
    extra = rng.integers(0, 2 * qp.nv, size=int(rng.integers(0, 6)))
    rows = np.concatenate([act[keep], extra, act[:2]])
    sds = np.concatenate([sides[keep], rng.choice([-1, 1], extra.size), sides[:2]])
    order = rng.permutation(rows.size)
    res, _, _ = solve_warm(qp_lib, qp, rows[order], sds[order])
    assert_optimal(qp, res, starts=3)


def test_infeasible_qps_stay_infeasible_from_a_guess(qp_lib):
    """A guess of rows that fix variables does not hide infeasibility: the start on H reports it."""
    for case in INFEASIBLE_CASES:
        qp = infeasible_qp(case)
        rows = [i for i in range(qp.nv) if np.isfinite(qp.lo[i])]
        res, _, _ = solve_warm(qp_lib, qp, rows, [-1] * len(rows))
        assert res.status == INFEASIBLE, (case, res)


def test_the_cap_and_the_deadline_hold_in_the_reduced_start(qp_lib):
    """The reduced start counts its working-set changes against the cap and stops at the deadline."""
    lib = qp_lib(10, 14)
    lib.qp_clock.restype, lib.qp_clock.argtypes = ctypes.c_double, []
    qp = random_qp(10, 14, 4001)
    cold, act, sides = solve_warm(qp_lib, qp, [], [])
    keep = np.arange(act.size) % 2 == 0  # half the guess: work is left after the fixing rows
    full = solve_warm_limited(qp_lib, qp, act[keep], sides[keep], 0, 0.0)
    assert_optimal(qp, full, starts=3)
    assert full.fixed > 0 and full.iterations >= 2, full
    capped = solve_warm_limited(qp_lib, qp, act[keep], sides[keep], 1, 0.0)
    assert capped.status == CAP and capped.iterations == 1, capped
    late = solve_warm_limited(qp_lib, qp, act[keep], sides[keep], 0, lib.qp_clock())
    assert late.status == DEADLINE, late


def _solve_by(lib_for, qp: QP, deadline: float) -> Result:
    """One cold solve with a deadline on the header's clock (lac_clock; <= 0: none)."""
    lib = lib_for(qp.n, qp.nq)
    lib.qp_dense_deadline.restype = ctypes.c_int
    lib.qp_dense_deadline.argtypes = [_DOUBLES] * 6 + [ctypes.c_double] + [_DOUBLES] * 3 + [_INTS]
    inputs = [np.ascontiguousarray(a, dtype=np.float64) for a in (qp.H, qp.g, qp.lo, qp.hi, qp.vlo, qp.vhi)]
    d, lam_box, lam_vel = (np.full(qp.nv, np.nan) for _ in range(3))
    info = np.full(5, -7, dtype=np.intc)
    ret = lib.qp_dense_deadline(*inputs, deadline, d, lam_box, lam_vel, info)
    assert ret == info[0]
    return Result(int(ret), int(info[0]), int(info[1]), int(info[2]), int(info[3]), d, lam_box, lam_vel, int(info[4]))


def test_a_passed_deadline_stops_the_qp_before_it_adds_a_constraint(qp_lib):
    """Status LAC_QP_DEADLINE (5) with no working-set change where work is left; a QP whose
    unconstrained minimiser is feasible is still solved; a deadline in the future changes nothing."""
    lib = qp_lib(4, 3)
    lib.qp_clock.restype, lib.qp_clock.argtypes = ctypes.c_double, []
    qp = random_qp(4, 3, 11)
    free = solve(qp_lib, qp)
    assert free.status == OPTIMAL and free.n_active > 0, "the instance must have active constraints"
    now = lib.qp_clock()
    stopped = _solve_by(qp_lib, qp, now)
    assert stopped.status == DEADLINE and stopped.iterations == 0 and stopped.n_active == 0, stopped
    later = _solve_by(qp_lib, qp, now + 60.0)
    assert later.status == OPTIMAL and np.array_equal(later.d, free.d) and np.array_equal(later.lam_box, free.lam_box)
    inf = np.full(qp.nv, np.inf)
    loose = QP(qp.n, qp.nq, qp.H, qp.g, -inf, inf, -inf, inf)
    assert _solve_by(qp_lib, loose, now).status == OPTIMAL
