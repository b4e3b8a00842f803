"""PairedSolver (lac_casadi/experiments/paired.py) and benchmarks/reduced_start.py, short."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.experiments.paired import PairedSolver
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights

ROOT = Path(__file__).resolve().parents[2]


class _Logged:
    """A stand-in solver that logs each call (its name, the request, the warm start) into a shared list."""

    def __init__(self, name: str, log: list) -> None:
        self.name, self.log = name, log

    def solve(self, request, weights, warm=None, skip_checks=False, evaluate=True):
        self.log.append((self.name, request, warm, skip_checks, evaluate))
        return SimpleNamespace(name=self.name, request=request)


def test_the_lead_drives_both_see_the_same_warm_start_and_the_cold_update_is_not_recorded():
    log: list = []
    lead, other = _Logged("lead", log), _Logged("other", log)
    seen = []
    paired = PairedSolver(lead, other, Weights(), lambda u: seen.append(u) or (u.request if u.request != 2 else None))
    warm = None
    for request in range(4):
        res = paired.solve(request, warm=warm)
        assert res.name == "lead" and res.request == request
        warm = res
    assert [e[0] for e in log] == ["lead", "other"] * 4  # lead first unless alternate
    assert all(a[2] is b[2] for a, b in zip(log[::2], log[1::2]))  # the same warm start for both
    assert all(e[3] is True for e in log)
    assert [u.request for u in seen] == [1, 2, 3]  # the cold first update is not recorded
    assert all(u.lead.name == "lead" and u.other.name == "other" for u in seen)
    assert paired.rows == [1, 3]  # None is not kept


def test_alternate_takes_turns():
    log: list = []
    paired = PairedSolver(_Logged("lead", log), _Logged("other", log), Weights(), lambda u: None, alternate=True)
    for request in range(4):
        paired.solve(request, warm=None)
    assert [e[0] for e in log] == ["lead", "other", "other", "lead", "lead", "other", "other", "lead"]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_reduced_start_and_start_on_h_give_the_same_plans(sym, generated_cache):
    """Both QP starts solve the same QPs: on both rollouts every solve succeeds, the plans agree to
    rounding, and the reduced start makes fewer working-set changes where velocity limits bind."""
    problem = LacProblem(sym, ProblemConfig(horizon=WORST_CASE_HORIZON))
    kw = {"out": generated_cache, "progress": False, "log": False}
    reduced = load_solver(problem, "gn", **kw)
    on_h = load_solver(problem, "gn", SolverOptions(), flags=(*NATIVE_FLAGS, "-DLAC_QP_FIX=0"), **kw)
    rows = _script("reduced_start").paired_rows(problem, reduced, on_h, 40)
    for name, r in rows.items():
        assert r.shape == (40, 11), (name, r.shape)
        assert r[:, 9].all() and r[:, 10].all(), f"{name}: a solve failed"
        assert r[:, 8].max() < 1e-6, f"{name}: the plans differ by {r[:, 8].max():.1e} rad"
        assert r[:, 3].sum() <= r[:, 7].sum(), f"{name}: {r[:, 3].sum()} QP changes against {r[:, 7].sum()} on H"
    binding = rows["binding"]  # a joint on its bound in every update: its rows fix their variables
    assert binding[:, 3].sum() < binding[:, 7].sum(), (binding[:, 3].sum(), binding[:, 7].sum())
