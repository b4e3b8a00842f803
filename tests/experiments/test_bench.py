"""The bench's target checks and report, on a synthetic report (the timed bench is `lac-casadi bench`); the
worst-case section's statistics, binding rollout and run on a small generated gn solver (no timing thresholds)."""

from __future__ import annotations

import ctypes
import json

import numpy as np
import pytest

from lac_casadi import LacError
from lac_casadi.codegen.solver_lib import GnStats, LacStats
from lac_casadi.experiments.bench import (
    TARGETS,
    BenchEntry,
    BenchReport,
    UpdateRecords,
    binding_start_and_targets,
    check_targets,
    format_table,
    plan_binding,
    stats_reader,
    worst_case,
    worst_case_summary,
    write_json,
)
from lac_casadi.experiments.bench_instances import EntryRun, Instance, common_ratio, gaps, record_instances
from lac_casadi.experiments.worst_case import worst_case_lines
from lac_casadi.robots import load_robot


def _entry(name, median, p99=None, gap=0.0, speedup=1.0, formulation="horizon", ok=1.0):
    return BenchEntry(name, formulation, median, median, p99 or median, 1.0, ok, ok, gap, gap, 10, speedup)


def _scale(n, gn_ms, rti_ms):
    return {
        "horizon": n,
        "gn_median_ms": gn_ms,
        "gn_c_median_ms": gn_ms,
        "gn_mean_iterations": 2.0,
        "gn-rti_median_ms": rti_ms,
        "gn-rti_c_median_ms": rti_ms,
    }


def _report(rtf_horizon, rtf_rti, rel_cost):
    report = BenchReport(
        10,
        200,
        [
            _entry("gn-generated", 0.5, p99=1.5, speedup=1.0),
            _entry("gn-rti-generated", 0.3, gap=0.05, speedup=0.6),
            _entry("sqp-generated", 10.0, speedup=30.0),
            _entry("sqpmethod-hpipm", 15.0, speedup=25.0),
            _entry("fatrop", 70.0, speedup=140.0),
            _entry("slsqp-sequential", 200.0, speedup=float("nan"), formulation="sequential", ok=0.95),
        ],
        agreement={
            "instances": 100,
            "max_rel_cost_diff": 1e-2,  # a failed Ipopt solve: not a disagreement
            "max_rel_cost_diff_converged": 1e-8,
            "gn_above_ipopt_max": 1e-8,
            "median_rel_cost_diff": 1e-11,
            "ipopt_failed": 1,
            "ipopt_precision_limit": 0,
        },
        scaling=[_scale(5, 0.3, 0.1), _scale(40, 6.0, 0.8)],
    )
    run = {
        "solve_ms_median": 0.5,
        "min_distance_m": 0.05,
        "position_max_m": 0.007,
        "failed_solves": 0,
        "loop": "compiled",
    }
    report.closed_loop = {
        "scenario": "collision",
        "horizon": {**run, "real_time_factor": rtf_horizon},
        "rti_1khz": {**run, "real_time_factor": rtf_rti},
        "realtime": {
            "min_distance_m": 0.0495,
            "position_max_m": 0.007,
            "min_distance_change": -0.01,
            "position_max_change": 0.0,
        },
        "agreement": {
            "instances": 100,
            "max_rel_cost_diff": rel_cost,
            "max_rel_cost_diff_converged": rel_cost,
            "gn_above_ipopt_max": rel_cost,
            "median_rel_cost_diff": 1e-10,
            "ipopt_failed": 0,
            "ipopt_precision_limit": 3,
        },
    }
    return report


def test_checks_compare_each_target_in_its_direction():
    met = {c["target"]: c["met"] for c in check_targets(_report(12.0, 2.0, 1e-8))}
    assert met["closed loop horizon real-time factor [x]"] and met["closed loop rti 1 kHz real-time factor [x]"]
    assert met["relative cost difference to Ipopt, closed loop, where Ipopt converged"]
    assert met["relative cost difference to Ipopt, where Ipopt converged"]  # the 1e-2 is a failed Ipopt solve's
    assert met["gn speed-up over the fastest structure-exploiting library peer (HPIPM, fatrop), like for like [x]"]
    assert met["gn speed-up over the fastest library solver of any kind, like for like [x]"]
    assert met["RTI cost gap to the optimum, median (share of the decrease left)"]  # 0.05 <= 0.1
    assert met["sequential SLSQP (Algorithm 1) successful updates"]  # 0.95 >= 0.9
    assert not met["RTI update median [ms]"]  # 0.3 > 0.25
    assert not met["gn time N = 40 / N = 5"]  # 20 > 10
    assert met["gn-rti time N = 40 / N = 5"]  # 8 <= 10
    assert met["realtime against instant plans, largest change"]
    met = {c["target"]: c["met"] for c in check_targets(_report(8.0, 0.5, 2e-6))}
    assert not met["closed loop horizon real-time factor [x]"] and not met["closed loop rti 1 kHz real-time factor [x]"]
    assert not met["relative cost difference to Ipopt, closed loop, where Ipopt converged"]
    report = _report(12.0, 2.0, 1e-8)
    by = {e.name: i for i, e in enumerate(report.entries)}
    report.entries[by["sqp-generated"]] = _entry("sqp-generated", 5.0, speedup=9.6)
    report.entries[by["gn-rti-generated"]] = _entry("gn-rti-generated", 0.3, gap=0.2, speedup=0.6)
    report.entries[by["slsqp-sequential"]] = _entry("slsqp-sequential", 200.0, formulation="sequential", ok=0.5)
    met = {c["target"]: c["met"] for c in check_targets(report)}
    assert met["gn speed-up over the fastest structure-exploiting library peer (HPIPM, fatrop), like for like [x]"]
    assert not met["gn speed-up over the fastest library solver of any kind, like for like [x]"]  # 9.6 < 20
    assert not met["RTI cost gap to the optimum, median (share of the decrease left)"]
    assert not met["sequential SLSQP (Algorithm 1) successful updates"]
    assert set(TARGETS) >= {"rtf_horizon", "rtf_rti", "realtime_change"}


def test_report_prints_and_writes_strict_json(tmp_path):
    report = _report(12.0, 2.0, 1e-8)
    report.entries.append(_entry("broken", float("nan")))
    report.checks = check_targets(report)
    text = format_table(report)
    assert "`run --mode rti --lac-rate 1000` | 2.00" in text and "closed-loop updates" in text
    write_json(report, tmp_path / "b.json")
    data = json.loads((tmp_path / "b.json").read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert data["closed_loop"]["horizon"]["real_time_factor"] == 12.0
    assert data["results"][-1]["median_ms"] is None and np.isfinite(data["checks"][0]["value"])


# --- worst case --------------------------------------------------------------------------------


def _records(n=1000, seed=7):
    """Synthetic records: wall times 1..n us in a seeded random order, C times 0.8 of them; three
    failures (3, 10, 20) and two updates cut by a deadline (25, 27)."""
    order = np.random.default_rng(seed).permutation(n)
    wall = (order + 1) * 1e-6
    usable, cut = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    statuses = ["Solve_Succeeded"] * n
    for i, status in (
        (3, "Line_Search_Failed"),
        (10, "Solve_Succeeded; joint velocity limits violated by 0.0123 rad per step"),
        (20, "Solve_Succeeded; joint velocity limits violated by 2.5e-05 rad per step"),
    ):
        usable[i], statuses[i] = False, status
    for i in (25, 27):
        cut[i], statuses[i] = True, "Deadline_Reached (2 iterations, 0.0008 s)"
    qp_active = np.zeros(n, dtype=int)
    qp_active[:250] = 3
    at_bound = np.zeros(n, dtype=bool)
    at_bound[:100] = True
    at_velocity = np.zeros(n, dtype=bool)
    at_velocity[50:200] = True
    return UpdateRecords(
        wall_s=wall,
        c_total_s=0.8 * wall,
        usable=usable,
        converged=usable & ~cut,
        deadline_cut=cut,
        best_effort=np.zeros(n, dtype=bool),
        statuses=tuple(statuses),
        iterations=np.arange(n) % 4 + 1,
        qp_iterations=np.arange(n) % 7,
        qp_active=qp_active,
        qp_status=np.zeros(n, dtype=int),
        plan_at_bound=at_bound,
        plan_at_velocity_limit=at_velocity,
        plan_beyond_velocity_limit=np.zeros(n, dtype=bool),
    )


def test_worst_case_summary_statistics():
    rec = _records()
    s = worst_case_summary(rec)
    # wall times 1..1000 us: order statistics by hand (linear interpolation between them)
    assert s["updates"] == 1000
    assert s["wall_ms"]["median"] == pytest.approx(0.5005)
    assert s["wall_ms"]["p99"] == pytest.approx(0.99001)  # rank 0.99 * 999 = 989.01 -> 990.01 us
    assert s["wall_ms"]["p99_9"] == pytest.approx(0.999001)
    assert s["wall_ms"]["max"] == pytest.approx(1.0)
    assert s["c_total_ms"]["max"] == pytest.approx(0.8) and s["c_total_ms"]["p99_9"] == pytest.approx(0.8 * 0.999001)
    ok_ms = np.delete((np.random.default_rng(7).permutation(1000) + 1) * 1e-3, [3, 10, 20, 25, 27])
    assert s["converged_wall_median_ms"] == pytest.approx(np.median(ok_ms))
    assert s["failures"] == 3 and s["deadline_cut"] == 2  # a cut update is usable: not a failure
    # both velocity failures are one kind once their numbers are elided
    assert s["failure_statuses"] == {
        "Solve_Succeeded; joint velocity limits violated by # rad per step": 2,
        "Line_Search_Failed": 1,
    }
    assert s["iterations"] == {"mean": pytest.approx(2.5), "max": 4}
    assert s["qp_iterations"]["max"] == 6
    assert s["qp_active_fraction"] == pytest.approx(0.25)
    assert s["plan_at_bound_fraction"] == pytest.approx(0.1)
    assert s["plan_at_velocity_limit_fraction"] == pytest.approx(0.15)
    assert s["plan_binding_fraction"] == pytest.approx(0.2)  # updates 0..199: bound or velocity limit
    both = UpdateRecords.concatenate([rec, _records(30, seed=1)])
    assert len(both.statuses) == 1030 and worst_case_summary(both)["updates"] == 1030
    empty = UpdateRecords(**{name: np.array([]) for name in UpdateRecords.__dataclass_fields__})
    with pytest.raises(LacError, match="at least one update"):
        worst_case_summary(empty)


def test_plan_binding_from_the_plan_alone():
    lower, upper, step = np.full(2, -1.0), np.full(2, 1.0), np.array([0.1, np.inf])
    last = np.zeros(2)
    inside = np.array([[0.05, 0.3], [0.1, 0.9]])
    assert plan_binding(inside, last, lower, upper, step) == (False, False, False)
    on_bound = np.array([[0.05, 0.5], [0.1, 1.0 - 5e-10]])
    assert plan_binding(on_bound, last, lower, upper, step) == (True, False, False)
    near_bound = np.array([[0.05, 0.5], [0.1, 1.0 - 1e-8]])  # 1e-8 inside: not on it
    assert plan_binding(near_bound, last, lower, upper, step)[0] is False
    on_limit = np.array([[0.05, 0.5], [0.15, 0.9]])  # second step of joint 0: exactly max_step
    assert plan_binding(on_limit, last, lower, upper, step) == (False, True, False)
    first_step = np.array([[-0.1 - 1e-10, 0.5], [-0.1, -0.5]])  # from the last command; joint 1 has no limit
    assert plan_binding(first_step, last, lower, upper, step) == (False, True, False)
    beyond = np.array([[0.2, 0.0], [0.2, 0.0]])
    assert plan_binding(beyond, last, lower, upper, step) == (False, False, True)


def test_stats_reader_reads_named_fields_and_names_a_missing_one():
    stats = GnStats()
    read = stats_reader(stats, ("t_total", "iterations"))
    stats.t_total, stats.iterations = 2.5e-4, 3
    assert read() == (2.5e-4, 3)  # read at each call, as the last solve left them
    stats.iterations = 4
    assert read() == (2.5e-4, 4) and stats_reader(stats, ("iterations",))() == (4,)

    class Older(ctypes.Structure):  # a struct from before the QP fields
        _fields_ = LacStats._fields_[:14]

    with pytest.raises(LacError, match=r"lacks 'qp_active'.*--worst-case-updates 0"):
        stats_reader(Older(), ("iterations", "qp_active"))
    with pytest.raises(LacError, match="generated gn solver"):
        stats_reader(None, ("t_total",))


def test_binding_targets_reach_the_elbow_bound_and_move_fast(problem):
    q_start, target = binding_start_and_targets(problem)
    lower, upper = problem.bounds()
    assert np.all((q_start > lower) & (q_start < upper))
    assert q_start[3] - lower[3] == pytest.approx(np.radians(10.0))  # the elbow starts 10 deg inside
    fk = problem.sym.fk(problem.robot.arms[0].flange_frame)
    assert np.allclose(target(0.0)[0][0], np.asarray(fk(q_start)[0]).ravel(), atol=1e-12)
    dt = problem.config.dt
    p = np.array([target(k * dt)[0] for k in range(401)])
    assert np.allclose(p[:200], p[200:400], atol=1e-12)  # period 2 s
    speed = np.linalg.norm(np.diff(p, axis=0), axis=2) / dt  # (steps, arm) [m/s]
    assert speed[40:90, 1].max() > 1.0 and speed[140:190, 0].max() > 1.0  # the swings: above 1 m/s
    assert speed[30:40].max() < 1e-9  # the elbow held at its bound, the other arm at rest


@pytest.fixture(scope="module")
def gn_small(sym, tmp_path_factory):
    from lac_casadi.codegen import load_solver
    from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions

    problem = LacProblem(sym, ProblemConfig(horizon=5))
    out = tmp_path_factory.mktemp("gn_bench")
    return problem, load_solver(problem, "gn", SolverOptions(), out=out, progress=False, log=False)


def test_binding_rollout_puts_the_gn_plan_on_the_elbow_bound(gn_small):
    from lac_casadi.nlp import rollout

    problem, solver = gn_small
    q_start, targets = binding_start_and_targets(problem)
    run = rollout(problem, solver, q_start, targets, 60)
    lower, upper = problem.bounds()
    history = np.vstack([q_start, run.commanded])
    flags = np.array(
        [plan_binding(r.q_traj, history[u], lower, upper, problem.max_step()) for u, r in enumerate(run.results)]
    )
    assert flags[:, 0].any(), "no plan of the binding rollout reached a joint bound"
    on_bound = [u for u, r in enumerate(run.results) if abs(r.q_traj[:, 3] - lower[3]).min() <= 1e-9]
    assert on_bound and np.array_equal(np.flatnonzero(flags[:, 0]), on_bound)  # the left elbow's bound


def test_worst_case_section_on_the_gn_solver(gn_small):
    problem, solver = gn_small
    wc = worst_case(problem, solver, 81)
    assert list(wc.records) == ["bench", "binding"] and wc.summary["horizon"] == 5
    bench, binding = wc.records["bench"], wc.records["binding"]
    assert len(bench.wall_s) == 40 and len(binding.wall_s) == 41
    wall = np.concatenate([bench.wall_s, binding.wall_s])
    every = wc.summary["all"]
    assert every["updates"] == 81
    assert every["wall_ms"]["median"] == pytest.approx(1e3 * np.median(wall), rel=1e-12)
    assert wc.summary["binding"]["wall_ms"]["median"] == pytest.approx(1e3 * np.median(binding.wall_s), rel=1e-12)
    assert every["wall_ms"]["p99_9"] <= every["wall_ms"]["max"] == pytest.approx(1e3 * wall.max(), rel=1e-12)
    assert every["c_total_ms"]["p99_9"] <= every["c_total_ms"]["max"]
    # the C time is measured inside the timed call
    assert np.all(np.concatenate([bench.c_total_s, binding.c_total_s]) <= wall)
    assert every["failures"] == 81 - int(bench.converged.sum() + binding.converged.sum())
    assert sum(every["failure_statuses"].values()) == every["failures"]
    assert np.all(binding.iterations >= 1) and every["iterations"]["max"] == max(
        bench.iterations.max(), binding.iterations.max()
    )
    assert (binding.qp_active > 0).any(), "no update of the binding rollout ended with active QP constraints"
    assert np.all(binding.qp_active[binding.plan_at_bound] > 0)  # a plan on a bound: an active bound
    assert wc.summary["binding"]["qp_active_fraction"] == pytest.approx(np.mean(binding.qp_active > 0))


def test_worst_case_variants_run_the_same_rollouts(gn_small):
    """Each variant is run on the same updates and summarised apart: here a second instance of the
    same library, which must take the same iterations on every update as the first, and one with a
    deadline that has always passed, whose every update is cut with no step taken."""
    from lac_casadi.codegen import load_solver
    from lac_casadi.nlp import SolverOptions

    problem, solver = gn_small
    out = solver.build.directory.parent
    twin = load_solver(problem, "gn", SolverOptions(), out=out, progress=False, log=False)
    late = load_solver(problem, "gn", SolverOptions(deadline=1e-9), out=out, progress=False, log=False)
    assert twin.build.directory == solver.build.directory == late.build.directory
    variants = {"twin": (twin, "a second instance"), "late": (late, "a deadline of 1 ns")}
    wc = worst_case(problem, solver, 21, variants=variants)
    assert list(wc.records) == ["bench", "binding", "twin bench", "twin binding", "late bench", "late binding"]
    for name in ("bench", "binding"):
        ours, theirs, cut = wc.records[name], wc.records[f"twin {name}"], wc.records[f"late {name}"]
        assert np.array_equal(ours.iterations, theirs.iterations)
        assert np.array_equal(ours.qp_iterations, theirs.qp_iterations)
        assert wc.summary["variants"]["twin"][name]["updates"] == len(theirs.wall_s)
        assert not ours.deadline_cut.any() and np.array_equal(ours.converged, ours.usable)
        assert cut.deadline_cut.all() and not cut.converged.any() and np.all(cut.iterations == 0)
    assert wc.summary["variants"]["twin"]["all"]["updates"] == 21
    late_all = wc.summary["variants"]["late"]["all"]
    assert late_all["deadline_cut"] == 21 - late_all["failures"] and np.isnan(late_all["converged_wall_median_ms"])
    text = "\n".join(worst_case_lines(wc.summary))
    assert "| twin: binding | 11 |" in text and "twin: a second instance" in text and "late: a deadline of 1 ns" in text


def test_worst_case_checks_and_table():
    report = _report(12.0, 2.0, 1e-8)
    summary = worst_case_summary(_records())
    report.worst_case = {"horizon": 10, "bench": summary, "binding": summary, "all": summary}
    checks = {c["target"]: c for c in check_targets(report)}
    binding = checks["worst case: binding updates with active QP constraints"]
    assert binding["op"] == ">" and binding["value"] == pytest.approx(0.25) and binding["met"]
    assert checks["worst case: update p99.9 [ms]"]["value"] == pytest.approx(0.999001)
    report.worst_case["binding"] = {**summary, "qp_active_fraction": 0.0}
    report.checks = check_targets(report)
    assert not {c["target"]: c["met"] for c in report.checks}["worst case: binding updates with active QP constraints"]
    text = format_table(report)
    assert "Worst case, gn, N = 10" in text and "| binding | 1000 | 0.50" in text and "| > 0 | NO |" in text
    assert "2 x `Solve_Succeeded; joint velocity limits violated by # rad per step`" in text


def test_worst_case_checks_cover_the_deadline_and_pose_curvature_variants_and_no_other():
    from lac_casadi.experiments.worst_case import DEADLINE_LABEL, PLAIN_LABEL, POSE_CURVATURE_LABEL

    report = _report(12.0, 2.0, 1e-8)
    summary = worst_case_summary(_records())
    fast = {**summary, "c_total_ms": {**summary["c_total_ms"], "max": 0.5}, "converged_wall_median_ms": 0.2}
    group = {"bench": summary, "binding": summary}
    report.worst_case = {
        "horizon": 10, **group, "all": summary,
        "variants": {
            DEADLINE_LABEL: {"about": "", **group, "all": summary},
            PLAIN_LABEL: {"about": "", **group, "all": summary},
            POSE_CURVATURE_LABEL: {"about": "", **group, "all": fast},
        },
    }  # fmt: skip
    checks = {c["target"]: c for c in check_targets(report)}
    name = f"worst case, {POSE_CURVATURE_LABEL}"
    assert checks[f"{name}: C-measured update max [ms]"]["value"] == 0.5
    assert checks[f"{name}: C-measured update max [ms]"]["met"]
    assert checks[f"{name}: converged update median [ms]"]["value"] == 0.2
    assert checks[f"{name}: update p99.9 [ms]"]["value"] == pytest.approx(0.999001)
    assert f"worst case, {DEADLINE_LABEL}: update p99.9 [ms]" in checks
    assert not [t for t in checks if PLAIN_LABEL in t]


def test_bench_cli_worst_case_updates_flag():
    from lac_casadi.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["bench"]).worst_case_updates == 10_000
    assert parser.parse_args(["bench", "--worst-case-updates", "0"]).worst_case_updates == 0
    for bad in ("-1", "1", "many"):
        with pytest.raises(SystemExit):
            parser.parse_args(["bench", "--worst-case-updates", bad])


# --- the main table on recorded instances ---------------------------------------------------------


def _run(name, wall_ms, cost, success=None, formulation="horizon"):
    n = len(wall_ms)
    return EntryRun(
        name, formulation, np.asarray(wall_ms, float), np.ones(n, bool) if success is None else np.asarray(success),
        np.ones(n), np.asarray(cost, float), np.full(n, np.nan), ["ok"] * n,
    )  # fmt: skip


def test_gaps_and_like_for_like_ratio_count_only_matched_successes():
    """f* is the best converged horizon cost; the gap is (f - f*) / (f0 - f*); the ratio is of medians over
    the instances where both entries succeed with matched plans, and a sequential entry gets none."""
    instances = [Instance(None, None, np.zeros(1), f0) for f0 in (12.0, 12.0, 12.0, 12.0)]
    gn = _run("gn-generated", [1.0, 1.0, 2.0, 1.0], [10.0, 10.0, 10.0, 10.0])
    peer = _run("peer", [30.0, 50.0, 40.0, 1000.0], [10.0, 10.0 + 1e-6, 11.0, 10.0], success=[1, 1, 1, 0])
    seq = _run("seq", [200.0] * 4, [11.0] * 4, formulation="sequential")
    gap = gaps([gn, peer, seq], instances)
    assert np.allclose(gap["gn-generated"], 0.0)
    assert np.allclose(gap["peer"], [0.0, 5e-7, 0.5, 0.0])  # (f - 10) / (12 - 10)
    assert np.allclose(gap["seq"], 0.5)
    ratio, common = common_ratio(peer, gn, gap)  # instances 0 and 1: matched; 2: gap 0.5; 3: the peer failed
    assert common == 2 and ratio == pytest.approx(np.median([30.0, 50.0]) / np.median([1.0, 1.0]))
    assert common_ratio(seq, gn, gap) == (pytest.approx(np.nan, nan_ok=True), 0)


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    from lac_casadi.experiments.bench import run_bench

    return run_bench(
        horizon=3, updates=4, out=tmp_path_factory.mktemp("bench"), closed_loop=False, worst_case_updates=0,
        entries=("gn-generated", "gn-rti-generated", "sqpmethod-hpipm", "slsqp-sequential"), progress=None,
    )  # fmt: skip


def test_run_bench_on_a_tiny_instance(tiny_bench):
    """Every entry solved the 4 recorded updates; gn's ratio to itself is 1; the library peer converged to the
    same optimum on the same instances; the sequential entry is scored but gets no ratio."""
    by = {e.name: e for e in tiny_bench.entries}
    assert set(by) == {"gn-generated", "gn-rti-generated", "sqpmethod-hpipm", "slsqp-sequential"}
    gn, peer, seq = by["gn-generated"], by["sqpmethod-hpipm"], by["slsqp-sequential"]
    assert gn.success_rate == 1.0 and gn.matched_rate == 1.0 and gn.common == 4 and gn.gn_speedup == 1.0
    assert peer.success_rate == 1.0, peer.first_failure
    assert peer.matched_rate == 1.0 and peer.common == 4 and peer.gn_speedup > 1.0
    assert seq.formulation == "sequential" and np.isnan(seq.gn_speedup) and seq.common == 0
    assert seq.success_rate == 1.0, seq.first_failure
    assert gn.median_ms > 0 and gn.c_total_ms <= gn.median_ms  # the C call is part of the whole call
    a = tiny_bench.agreement
    assert a["instances"] == 4 and a["max_rel_cost_diff"] < 1e-6
    assert a["max_rel_cost_diff_converged"] <= a["max_rel_cost_diff"]
    assert a["gn_above_ipopt_max"] <= a["max_rel_cost_diff"]


def test_bench_times_the_whole_solve_call():
    """The table's time is the whole solve() call: a solver whose calls each take an extra 20 ms outside its
    backend shows them in the median."""
    import time as _time

    from lac_casadi.experiments.bench_instances import solve_instances

    class Slow:
        def __init__(self, solver):
            self.solver, self.problem, self.formulation, self.last_stats = solver, solver.problem, "horizon", None

        def solve(self, *args, **kwargs):
            _time.sleep(0.02)
            return self.solver.solve(*args, **kwargs)

    from lac_casadi.experiments.bench import bench_start_and_targets
    from lac_casadi.nlp import LacProblem, ProblemConfig, Weights

    problem = LacProblem(load_robot(), ProblemConfig(horizon=3))
    solver = problem.solver("sqp")
    q0, targets = bench_start_and_targets(problem)
    instances = record_instances(problem, solver, q0, targets, 3, Weights())
    run = solve_instances("slow", Slow(solver), instances, Weights())
    assert np.all(run.wall_ms >= 20.0)


def test_the_cli_lists_the_bench_defaults():
    from lac_casadi import cli
    from lac_casadi.experiments.bench import DEFAULT_ENTRIES

    assert cli._BENCH_DEFAULTS == DEFAULT_ENTRIES
