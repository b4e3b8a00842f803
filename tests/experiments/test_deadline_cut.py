"""benchmarks/deadline_cut.py, short: the counts it reports follow the deadline it is given."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from lac_casadi.codegen import load_solver
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("deadline_cut", ROOT / "benchmarks" / "deadline_cut.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_deadline_cut_counts_every_cut_and_none_without_one(sym, generated_cache):
    problem = LacProblem(sym, ProblemConfig(horizon=WORST_CASE_HORIZON))
    kw = {"out": generated_cache, "progress": False, "log": False}
    free = load_solver(problem, "gn", **kw)
    passed = load_solver(problem, "gn", SolverOptions(deadline=1e-9), **kw)  # past before the first QP
    generous = load_solver(problem, "gn", SolverOptions(deadline=60.0), **kw)
    script = _script()
    for name, r in script.cut_summary(problem, free, passed, 4).items():
        assert r["updates"] == 4 and r["cut"] == 4 and r["cut_before_any_step"] == 4, (name, r)
        assert np.all(r["undone"] >= 0.0), (name, r["undone"])  # never below the free solve's cost
    for name, r in script.cut_summary(problem, free, generous, 4).items():
        assert r["updates"] == 4 and r["cut"] == 0 and r["undone"].size == 0, (name, r)
