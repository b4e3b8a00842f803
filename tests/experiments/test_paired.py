"""PairedSolver and compare_builds (lac_casadi/experiments/paired.py), short."""

from __future__ import annotations

from types import SimpleNamespace

from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.experiments.paired import (
    PairedSolver,
    build_comparison_lines,
    closed_loop_build_lines,
    compare_builds,
)
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights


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


def test_own_warm_starts_the_other_from_its_own_previous_result():
    log: list = []
    paired = PairedSolver(_Logged("lead", log), _Logged("other", log), Weights(), lambda u: None, own_warm=True)
    warm = None
    for request in range(4):
        warm = paired.solve(request, warm=warm)
    leads, others = log[::2], log[1::2]
    assert [e[0] for e in leads] == ["lead"] * 4 and [e[0] for e in others] == ["other"] * 4
    assert leads[0][2] is None and others[0][2] is None  # the cold first update is cold for both
    for k in range(1, 4):
        assert leads[k][2].name == "lead" and leads[k][2].request == k - 1
        assert others[k][2].name == "other" and others[k][2].request == k - 1  # its own, not the lead's
        assert others[k][1] == k  # the lead's request


def test_reduced_start_and_start_on_h_give_the_same_plans(sym, generated_cache):
    """Both QP starts solve the same QPs: on both rollouts every solve succeeds, the plans agree to
    rounding, and the reduced start makes fewer working-set changes where velocity limits bind."""
    problem = LacProblem(sym, ProblemConfig(horizon=WORST_CASE_HORIZON))
    kw = {"out": generated_cache, "progress": False, "log": False}
    reduced = load_solver(problem, "gn", **kw)
    on_h = load_solver(problem, "gn", SolverOptions(), flags=(*NATIVE_FLAGS, "-DLAC_QP_FIX=0"), **kw)
    rows = compare_builds(problem, reduced, on_h, 40)
    for name, r in rows.items():
        assert r.shape == (40, 11), (name, r.shape)
        assert r[:, 9].all() and r[:, 10].all(), f"{name}: a solve failed"
        assert r[:, 8].max() < 1e-6, f"{name}: the plans differ by {r[:, 8].max():.1e} rad"
        assert r[:, 3].sum() <= r[:, 7].sum(), f"{name}: {r[:, 3].sum()} QP changes against {r[:, 7].sum()} on H"
    binding = rows["binding"]  # a joint on its bound in every update: its rows fix their variables
    assert binding[:, 3].sum() < binding[:, 7].sum(), (binding[:, 3].sum(), binding[:, 7].sum())
    lines = build_comparison_lines(rows, "reduced", "on H")
    table = [line for line in lines if line.startswith("| bench |") or line.startswith("| binding |")]
    assert [line.split(" | ")[1] for line in table] == ["on H (baseline)", "reduced"] * 2
    assert all(line.split(" | ")[8].startswith("1.00 / 1.00 / 1.00") for line in table[::2])  # baseline / itself


def test_closed_loop_build_lines_records_every_solve_of_each_build(generated_cache):
    """The build as generated and one with its default restated as a flag (-DLAC_SECANT=1: the
    same code, another library): one table row each, every plan of the run counted (the
    scenario's 3.5 s at 100 Hz), and the same iterations and run metrics in both (the loop is
    deterministic; only the timings may differ)."""
    builds = {"first": (), "second": ("-DLAC_SECANT=1",)}
    lines = closed_loop_build_lines(builds, "collision", str(generated_cache))
    rows = [line.split("|")[1:-1] for line in lines if line.startswith("| first") or line.startswith("| second")]
    assert [r[0].strip() for r in rows] == ["first", "second"]
    first, second = ([c.strip() for c in r] for r in rows)
    assert int(first[1]) == 350, first
    mean, most = (float(v) for v in first[2].split("/"))
    assert 1.0 <= mean <= most, first
    assert (first[1], first[2], first[6], first[7]) == (second[1], second[2], second[6], second[7])
    assert len(first) == 9 and float(first[8]) > 0  # the machine reference after the run
