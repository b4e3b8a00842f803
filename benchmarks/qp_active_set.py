"""The gn QP's cost when constraints bind, against the same QP with none binding.

The Hessian is the real one: the Gauss-Newton Hessian of the N = 10 horizon NLP at the home pose of
the bundled dual iiwa 14, with the solver's Levenberg-Marquardt floor on its diagonal. The gradient
is a random one; its unconstrained step sets the reference. Then joint bounds are placed so that k
(k = 5, 10, 20, 40) are active at the solution, and, separately,
rate limits between neighbouring steps are tightened so that k of them bind (each case takes the
fewest cuts, each to a tenth of the free value, that leave k constraints active). Each QP is solved
``--reps`` times, timed in C around the whole solve (the factorisation, every working-set change,
the multipliers), and the median time is printed with its ratio to the QP with nothing binding
(the baseline, run first, in the same process):

* ``cold``: from the unconstrained start, with no guess of the active set;
* warm, as the SQP solves it, from a guess of its active set (``gn_sqp.c`` passes each QP's
  active set to the next): ``short``, the QP's own active set less one row; ``and wrong``, the
  same with one row cut but not active added. In the solver's rollouts (``benchmarks/qp_guess.py``)
  the QPs with at least 15 active constraints started from guesses about one row short of their
  active set, some with a row that was not active. The column ``guess`` says how many of the
  guessed rows are active, of how many guessed; ``fixed`` how many rows the reduced start
  eliminated, ``starts`` the factorisations (a guessed row that fixes a variable but is wrong
  costs a second start), ``changes`` the working-set changes.

    python benchmarks/qp_active_set.py [--reps 2000]
"""

from __future__ import annotations

import argparse
import ctypes
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from lac_casadi import load_robot
from lac_casadi.codegen.build import NATIVE_FLAGS, find_compiler
from lac_casadi.experiments.bench_motion import HOME, dual_arm
from lac_casadi.nlp import LacProblem, ProblemConfig, Weights
from lac_casadi.paths import package_root

HERE = Path(__file__).resolve().parent  # benchmarks/: qp_bench.c
TEMPLATES = package_root() / "codegen" / "templates"  # gn_qp.h, as the generated solvers include it
LM_MIN = 3e-2  # gn_sqp.c's damping floor: the QP the solver solves carries it


def _library(n: int, nq: int, folder: Path) -> ctypes.CDLL:
    so = folder / f"qp_bench_{n}_{nq}.so"
    argv = [find_compiler(), *NATIVE_FLAGS, f"-DLAC_N={n}", f"-DLAC_NQ={nq}", f"-I{TEMPLATES}"]
    subprocess.run([*argv, str(HERE / "qp_bench.c"), "-o", str(so), "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    lib.qp_time.restype = ctypes.c_int
    return lib


def _hessian(problem: LacProblem) -> np.ndarray:
    q = dual_arm(HOME)
    p_list, R_list = [], []
    for arm in problem.robot.arms:
        p, R = problem.sym.fk(arm.flange_frame)(q)
        p_list.append(np.asarray(p).ravel())
        R_list.append(np.asarray(R))
    req = problem.request(q, q, np.array(p_list), np.array(R_list))
    fns = problem.horizon_functions()
    x = np.tile(q, problem.horizon)
    lam_g = np.zeros(fns.gn_hessian.size1_in(3))
    H = np.asarray(fns.gn_hessian(x, problem.pack_params(req, Weights()), 1.0, lam_g))
    return H + LM_MIN * np.eye(len(H))


def _run(lib, H, g, lo, hi, vlo, vhi, reps, guess=None):
    """Median seconds of ``reps`` solves, the last one's info (status, changes, factorisations, active, fixed),
    its solution and its active set (rows, sides); ``guess``: the (rows, sides) each solve starts from."""
    nv = len(g)
    d, times, info = np.zeros(nv), np.zeros(reps), (ctypes.c_int * 5)()
    rows_out, sides_out = np.zeros(nv, dtype=np.intc), np.zeros(nv, dtype=np.int8)
    rows, sides = guess if guess is not None else (np.zeros(0, dtype=np.intc), np.zeros(0, dtype=np.int8))
    rows, sides = np.ascontiguousarray(rows, dtype=np.intc), np.ascontiguousarray(sides, dtype=np.int8)
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (H, g, lo, hi, vlo, vhi)]
    dbl, ints, chars = (ctypes.POINTER(t) for t in (ctypes.c_double, ctypes.c_int, ctypes.c_byte))
    rc = lib.qp_time_warm(*[a.ctypes.data_as(dbl) for a in arrays], rows.ctypes.data_as(ints),
                          sides.ctypes.data_as(chars), len(rows), reps, d.ctypes.data_as(dbl),
                          times.ctypes.data_as(dbl), info, rows_out.ctypes.data_as(ints),
                          sides_out.ctypes.data_as(chars))  # fmt: skip
    if rc:
        raise MemoryError("qp_time_warm: out of memory")
    n = info[3]
    return float(np.median(times)), list(info), d, (rows_out[:n].copy(), sides_out[:n].copy())


def _guess(
    rows: np.ndarray, sides: np.ndarray, bounds: tuple, nv: int, wrong: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The active set ``(rows, sides)`` less its last row, with one cut row that is not active added
    unless ``wrong`` is False (constraint rows as gn_qp.h numbers them: box rows 0..nv-1, rate rows
    nv..2nv-1; sides -1 / +1)."""
    lo, hi, vlo, vhi = bounds
    active = set(zip(rows.tolist(), sides.tolist()))
    cut = [
        (offset + c, side)
        for offset, low, high in ((0, lo, hi), (nv, vlo, vhi))
        for side, bound in ((-1, low), (1, high))
        for c in range(nv)
        if np.isfinite(bound[c])
    ]
    extra = [row for row in cut if row not in active][:1] if wrong else []
    guessed = list(zip(rows.tolist(), sides.tolist()))[:-1] + extra
    return np.array([r for r, _ in guessed], dtype=np.intc), np.array([s for _, s in guessed], dtype=np.int8)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=2000)
    args = ap.parse_args(argv)
    problem = LacProblem(load_robot(), ProblemConfig(horizon=10))
    N, nq = problem.horizon, problem.nq
    nv = N * nq
    H = _hessian(problem)
    rng = np.random.default_rng(7)
    g = rng.normal(size=nv) * np.sqrt(np.diag(H)) * 0.05
    inf = np.full(nv, np.inf)
    with tempfile.TemporaryDirectory() as tmp:
        lib = _library(N, nq, Path(tmp))
        base_ms, info, d_free, _ = _run(lib, H, g, -inf, inf, -inf, inf, args.reps)
        base_ms *= 1e3
        print(f"QP N = {N}, nq = {nq} ({nv} variables), real Gauss-Newton Hessian; median of {args.reps} solves")
        head = f"{'case':<34}{'active':>7}{'cold: changes':>14}{'ms':>9}{'ratio':>7}"
        warm_head = f"{'fixed':>7}{'starts':>7}{'changes':>8}{'ms':>9}{'ratio':>7}"
        print(head + f"{'| short: guess':>15}" + warm_head + f"{'| and wrong: guess':>19}" + warm_head)
        print(f"{'nothing binds (baseline)':<34}{info[3]:>7}{info[1]:>14}{base_ms:>9.4f}{1.0:>7.2f}")
        order = np.argsort(-np.abs(d_free))  # the largest components of the free step bind first
        step = np.diff(d_free.reshape(N, nq), axis=0).ravel()
        order_v = np.argsort(-np.abs(step))

        def bounds_case(k):
            lo, hi = -inf.copy(), inf.copy()
            for i in order[:k]:  # each of the k largest coordinates cut to a tenth of its free value
                if d_free[i] > 0:
                    hi[i] = 0.1 * d_free[i]
                else:
                    lo[i] = 0.1 * d_free[i]
            return lo, hi, -inf, inf

        def rates_case(k):
            vlo, vhi = -inf.copy(), inf.copy()
            for i in order_v[:k]:
                if step[i] > 0:
                    vhi[nq + i] = 0.1 * step[i]
                else:
                    vlo[nq + i] = 0.1 * step[i]
            return -inf, inf, vlo, vhi

        results = {}
        for target in (5, 10, 20, 40):
            for label, case in (("joint bounds", bounds_case), ("rate limits", rates_case)):
                for k in range(target, 3 * nv):  # the fewest cuts that leave `target` constraints active
                    args_k = case(k)
                    _, info, _, _ = _run(lib, H, g, *args_k, 1)
                    if info[0] == 0 and info[3] >= target:
                        break
                ms, info, _, (rows, sides) = _run(lib, H, g, *args_k, args.reps)
                name = f"{info[3]} active {label} ({k} cut)"
                line = f"{name:<34}{info[3]:>7}{info[1]:>14}{1e3 * ms:>9.4f}{1e3 * ms / base_ms:>7.2f}"
                warm_ms = []
                for wrong in (False, True):
                    guess = _guess(rows, sides, args_k, nv, wrong)
                    ms_w, info_w, _, _ = _run(lib, H, g, *args_k, args.reps, guess=guess)
                    if info_w[0] != 0 or info_w[3] != info[3]:
                        raise SystemExit(
                            f"the warm {label} case ended elsewhere (status {info_w[0]}, {info_w[3]} active)"
                        )
                    guessed = set(zip(guess[0].tolist(), guess[1].tolist()))
                    right = len(guessed & set(zip(rows.tolist(), sides.tolist())))
                    line += f"{f'| {right} of {len(guess[0])}':>{19 if wrong else 15}}{info_w[4]:>7}{info_w[2]:>7}"
                    line += f"{info_w[1]:>8}{1e3 * ms_w:>9.4f}{1e3 * ms_w / base_ms:>7.2f}"
                    warm_ms.append(1e3 * ms_w)
                results[(target, label)] = (info, 1e3 * ms, warm_ms)
                print(line)
        info, ms, (short, wrong) = results[(20, "joint bounds")]
        print(
            f"target: {info[3]} active joint bounds cost {ms / base_ms:.2f} x the QP with none from the "
            f"unconstrained start, {short / base_ms:.2f} x from a guess one row short, {wrong / base_ms:.2f} x "
            "from one short and one wrong (limit 2)"
        )


if __name__ == "__main__":
    main()
