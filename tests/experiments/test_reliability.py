"""Short versions of the reliability campaign (benchmarks/reliability.py runs the full one), and its counts."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import HOME, mirrored

from lac_casadi import LacError
from lac_casadi.cli import main
from lac_casadi.codegen.emit import gn_tolerances
from lac_casadi.experiments.reliability import (
    CAP_REACHED,
    CONVERGED,
    FAILED,
    OUTCOMES,
    budget_run,
    discard_causes,
    fault_run,
    nonfinite_log_rows,
    push_run,
    push_schedule,
    recovery_times,
    soak,
    solver_outcome,
)
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions
from lac_casadi.sim.simulate import FaultInjection
from lac_casadi.tasks.scenarios import load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def collision(robot):
    return load_scenario("collision", robot=robot)


def campaign_script():
    """benchmarks/reliability.py as a module."""
    spec = importlib.util.spec_from_file_location("reliability_campaign", ROOT / "benchmarks" / "reliability.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_push_schedule_is_seeded_and_bounded(robot):
    a, b = push_schedule(robot, 20, seed=3), push_schedule(robot, 20, seed=3)
    assert a == b and a != push_schedule(robot, 20, seed=4)
    for p in a:
        assert np.linalg.norm(p.force) <= 50.0 + 1e-9 and 0.05 <= p.t_end - p.t_start <= 0.3
        assert not p.body.endswith("_link_0")  # the bases do not move


def test_recovery_time_is_measured_from_the_end_of_each_push():
    t = np.arange(0, 5, 0.001)
    err = np.where((t > 1.0) & (t < 1.5), 0.05, 0.001)  # recovered 0.4 s after a push ending at 1.1 s
    pushes = [type("P", (), {"t_start": 1.0, "t_end": 1.1})(), type("P", (), {"t_start": 3.0, "t_end": 3.1})()]
    rec = recovery_times(t, err, pushes)
    assert rec[0] == pytest.approx(0.4, abs=2e-3) and rec[1] == 0.0
    err[t > 3.0] = 0.05  # never recovers from the second
    assert recovery_times(t, err, pushes)[1] == np.inf


def test_nonfinite_log_rows_counts_rows_with_nan_or_inf_in_q_q_d_or_tau():
    n, nq = 8, 14
    log = {"t": np.arange(n) * 1e-3, "q": np.zeros((n, nq)), "q_d": np.zeros((n, nq)), "tau": np.zeros((n, nq))}
    log["pos_err"] = np.full((n, 2), np.nan)  # not a state: never counted
    assert nonfinite_log_rows(log) == 0
    log["q_d"][3, 5] = np.nan
    log["q"][3, 0] = np.inf  # the same row: counted once
    log["tau"][6, 13] = -np.inf
    assert nonfinite_log_rows(log) == 2


def test_discard_causes_tell_injected_faults_from_the_solvers_own():
    failures = [
        (0.1, "injected fault: failed"),
        (0.2, "non-finite plan discarded (Solve_Succeeded)"),
        (0.3, "over budget (12.00 ms)"),
        (0.4, "Maximum_Iterations_Exceeded"),
        (0.5, "injected fault: failed"),
    ]
    assert discard_causes(failures) == {"injected failure": 2, "non-finite plan": 1, "over budget": 1, "solver": 1}


def test_solver_outcome_by_status_and_by_the_gn_rti_step(robot):
    prob = LacProblem(robot, ProblemConfig(horizon=2))
    q = mirrored(HOME)
    res = prob.solver("rti").solve(prob.request(q, np.array([q, q, q]), *_targets_at(robot, q, 2)))
    in_process = SimpleNamespace(method="rti", last_stats=None, options=SolverOptions())
    at_cap = dataclasses.replace(res, success=True, best_effort=False, status="Maximum_Iterations_Exceeded")
    assert solver_outcome(in_process, at_cap) == CAP_REACHED
    assert solver_outcome(in_process, dataclasses.replace(at_cap, status="Solve_Succeeded")) == CONVERGED
    sequential = "step 1: Solve_Succeeded; step 2: Maximum_Iterations_Exceeded"
    assert solver_outcome(in_process, dataclasses.replace(at_cap, status=sequential)) == CAP_REACHED
    failed = dataclasses.replace(at_cap, success=False, status="QP_Failed (iteration cap)")
    assert solver_outcome(in_process, failed) == FAILED
    best_effort = dataclasses.replace(failed, best_effort=True, status="Solve_Succeeded; best effort: ...")
    assert solver_outcome(in_process, best_effort) == CONVERGED  # applied by the loop: not a failure
    # gn-rti reports Solve_Succeeded for every step taken: the step's size decides, against gn's tolerance
    options = SolverOptions(tol=1e-6)
    tol_step = gn_tolerances(options)[0]
    taken = dataclasses.replace(at_cap, status="Solve_Succeeded")
    for step, outcome in ((0.5 * tol_step, CONVERGED), (2.0 * tol_step, CAP_REACHED)):
        gn_rti = SimpleNamespace(method="gn-rti", last_stats=SimpleNamespace(step_inf=step), options=options)
        assert solver_outcome(gn_rti, taken) == outcome
        assert solver_outcome(gn_rti, failed) == FAILED


def _targets_at(robot, q, n):
    from lac_casadi.control.impedance import ImpedanceController

    p, R = ImpedanceController(robot).flange_poses(q)
    return np.array([p] * n), np.array([R] * n)


def _check_run_counts(out, duration):
    """Counts every part reports: every step logged, every solve classified once."""
    assert out["log_rows_every"] == 1 and out["log_rows"] == round(duration / 1e-3)
    assert sum(out["outcomes"][k] for k in OUTCOMES) == out["updates"] > 0


def test_pushes_during_collision(robot, collision):
    out = push_run(robot, collision, 3, seed=11, use_generated=False)
    print(out)
    assert out["stopped_early"] is None and out["nonfinite_log_rows"] == 0
    _check_run_counts(out, max(collision.duration, 0.5 + 3 * 2.5))
    assert out["limit_violations"] == 0
    assert out["worst_recovery_s"] <= 2.0


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_injected_faults_are_caught(robot, collision, rate):
    out = fault_run(robot, collision, rate, "mixed", seed=5, duration=1.0, use_generated=False)
    print(rate, out)
    assert out["stopped_early"] is None and out["nonfinite_log_rows"] == 0  # a NaN plan is never applied
    _check_run_counts(out, 1.0)
    causes = out["discarded"]
    assert sum(causes.values()) == out["failed_solves"]
    assert out["injected_faults"] > 0 and out["injected_faults"] == out["failed_solves"] - causes["solver"]
    assert causes["solver"] <= out["outcomes"][FAILED]
    if rate == 0.5:  # each kind of the mix is drawn and caught by its own check
        assert min(causes["injected failure"], causes["non-finite plan"], causes["over budget"]) > 0
    assert out["limit_violations"] == 0 and out["position_max_m"] < 0.02


def test_budget_below_every_solve_cuts_every_update(robot, collision):
    out = budget_run(robot, collision, 1e-3, 0.1, use_generated=False)
    print(out)
    _check_run_counts(out, 0.1)
    assert out["discarded"]["over budget"] == out["failed_solves"] == out["updates"] == 10
    assert out["q_d_max_offset_rad"] == 0.0  # q_d stayed at the start plan
    assert out["outcomes"][FAILED] == 0  # cut for time, not failed by the solver


def test_bad_fault_settings():
    with pytest.raises(LacError, match="rate"):
        FaultInjection(rate=1.5)
    with pytest.raises(LacError, match="'fail', 'nan', 'overrun' or 'mixed'"):
        FaultInjection(kind="explode")


def test_budget_watchdog_from_the_command_line(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--mode", "rti", "--no-generated", "--duration", "0.05", "--budget-ms", "0.001"]
    assert main([*args, "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["failed_solves"] == 5  # every update over budget: all cut, the start plan kept


FAKE_FUZZ = """
    from collections import Counter

    import pytest

    from lac_casadi import LacError

    COUNTS, SLOWEST, HANG_S = Counter(), {}, 60.0


    def run_case(kind, fn):  # the test alone: the first crash raises and ends the test
        try:
            out = fn()
            COUNTS[(kind, "result")] += 1
        except LacError:
            COUNTS[(kind, "LacError")] += 1
            out = None
        return out


    def case(k):
        if k in (1, 4, 7):
            raise ValueError(f"bug {k}")
        if k in (2, 5):
            raise LacError(f"bad input {k}")
        if k == 8:
            raise LacError("  ")
        return k


    def test_cases():
        for k in range(10):
            run_case("fake", lambda k=k: case(k))
"""


def test_campaign_fuzz_counts_one_crash_per_crashing_case(tmp_path):
    """The campaign's fuzz records each crashing case and goes on, where the test stops at the first."""
    fake = tmp_path / "test_fake_fuzz.py"
    fake.write_text(textwrap.dedent(FAKE_FUZZ))
    report = campaign_script().fuzz(fake)
    print(report)
    assert report["cases"] == 10 and report["by_outcome"] == {"result": 4, "LacError": 2, "crash": 4}
    errors = sorted(c["error"] for c in report["crashes"])
    assert errors[:3] == ["LacError without a message (LacError)", "ValueError: bug 1", "ValueError: bug 4"]
    assert report["tests"] == 1 and report["tests_failed"] == 0  # the crashes are counted, not raised


def test_soak_30_s(robot):
    """30 s with realtime scheduling on the generated gn-rti solver (built here once, into generated/)."""
    from lac_casadi.codegen import generate
    from lac_casadi.sim.simulate import RunSettings, planner_problem

    generate(planner_problem(robot, RunSettings(horizon=5)), "gn-rti", progress=False, log=False)
    out = soak(robot, mirrored(HOME), 30.0, seed=2, horizon=5)
    print(out)
    assert out["solver"] == "horizon/gn-rti-generated"
    assert out["stopped_early"] is None and out["limit_violations"] == 0 and out["nonfinite_log_rows"] == 0
    assert out["log_rows_every"] == 100 and out["log_rows"] == 30_000 // 100
    # every solve classified once; without faults or a budget the loop discards exactly the failed ones
    assert sum(out["outcomes"].values()) == out["updates"] > 0
    assert out["outcomes"][FAILED] == out["failed_solves"]
    assert out["memory_growth"] < 0.05
    assert out["solve_ms_median_last"] < 2.0 * out["solve_ms_median_first"] + 1.0
