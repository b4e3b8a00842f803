"""`lac-casadi compare`: the sweep, its outputs, parallel and Dask execution, bad input."""

from __future__ import annotations

import csv
import json

import pytest

from lac_casadi import LacError
from lac_casadi.cli import main
from lac_casadi.experiments.compare import (
    TIMING_KEYS,
    expand_jobs,
    format_table,
    parse_horizons,
    prepare_solvers,
    run_sweep,
    write_outputs,
)


def _comparable(rows):
    """Rows without the timing figures, which differ between any two runs."""
    out = []
    for r in rows:
        metrics = {k: v for k, v in r["metrics"].items() if k not in TIMING_KEYS}
        out.append((r["scenario"], r["mode"], r["horizon"], r["ablation"], r["status"], metrics, r["extra"]))
    return out


@pytest.fixture(scope="module")
def tiny_jobs():
    return expand_jobs(["collision"], ["none", "horizon"], [1, 3], duration=0.3, use_generated=False)


@pytest.fixture(scope="module")
def tiny_rows(tiny_jobs):
    return run_sweep(tiny_jobs, workers=1, progress=lambda m: None)


def test_tiny_sweep_writes_table_csv_json_and_plots(tiny_jobs, tiny_rows, tmp_path):
    assert [(j.mode, j.horizon) for j in tiny_jobs] == [("none", None), ("horizon", 1), ("horizon", 3)]
    assert all(r["status"] == "ok" for r in tiny_rows), [r["status"] for r in tiny_rows]
    table = format_table(tiny_rows)
    lines = table.splitlines()
    assert len(lines) == 2 + 3 and "min dist [mm]" in lines[0] and "cost above floor" in lines[0]
    assert lines[2].startswith("| collision | default | none | - | all |")
    assert lines[4].startswith("| collision | default | horizon | 3 |")
    files = write_outputs(tiny_rows, tmp_path)
    names = {f.name for f in files}
    assert {"compare.md", "compare.csv", "compare.json"} <= names
    assert {"metrics.png", "scaling.png", "min_distance_collision.png"} <= names
    for f in files:
        assert f.stat().st_size > 0
        if f.suffix == ".png":
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "compare.csv", newline="") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [(r["mode"], r["horizon"]) for r in csv_rows] == [("none", ""), ("horizon", "1"), ("horizon", "3")]
    assert all(float(r["min_distance_m"]) > 0 and float(r["cost_above_floor"]) > 0 for r in csv_rows)
    data = json.loads((tmp_path / "compare.json").read_text())["rows"]
    assert len(data) == 3 and data[2]["metrics"]["failed_solves"] == 0
    assert len(data[0]["series"]["t"]) == len(data[0]["series"]["min_distance"]) == 30
    # the planner ran: solve times logged for horizon rows only
    assert data[0]["metrics"]["solve_ms_median"] == 0 and data[1]["metrics"]["solve_ms_median"] > 0
    # the increase over none: 1 for none itself, the ratio of the error maxima for the planner rows
    assert "pos / none" in lines[0] and "ori / none" in lines[0]
    assert (
        float(csv_rows[0]["position_max_over_none"]) == 1.0 and float(csv_rows[0]["orientation_max_over_none"]) == 1.0
    )
    for r, c in zip(tiny_rows[1:], csv_rows[1:]):
        for ratio, metric in (
            ("position_max_over_none", "position_max_m"),
            ("orientation_max_over_none", "orientation_max_rad"),
        ):
            expected = r["metrics"][metric] / tiny_rows[0]["metrics"][metric]
            assert float(c[ratio]) == pytest.approx(expected, rel=1e-12)
    assert data[1]["extra"]["position_max_over_none"] == pytest.approx(float(csv_rows[1]["position_max_over_none"]))


def test_the_closed_loop_cost_floor_is_below_every_configuration_and_reached_far_apart(tiny_rows, problem, rng):
    """The floor against the objective evaluated at random configurations and at the arms far apart."""
    import numpy as np
    from conftest import HOME, hold_request, mirrored

    from lac_casadi.nlp import LacProblem, ProblemConfig, Weights

    w = Weights()
    floor = problem.stage_cost_floor(w)
    for r in tiny_rows:  # what compare reports is that floor, and the cost lies above it
        assert r["extra"]["cost_floor"] == pytest.approx(floor, rel=1e-12)
        assert r["extra"]["cost_above_floor"] > 0
    robot, N = problem.robot, problem.horizon
    lowest = np.inf
    for _ in range(30):
        q = np.clip(mirrored(HOME) + rng.normal(scale=0.6, size=robot.nq), robot.lower, robot.upper)
        _, _, _, _, stage = problem.evaluate(np.tile(q, (N, 1)), hold_request(problem, q), w)
        lowest = min(lowest, float(stage.min()))
    assert lowest >= floor, (lowest, floor)
    # f4 alone: with every distance beyond the range (by 10 softplus widths) every clearance
    # saturates and f4 sits on its floor
    apart = mirrored(HOME)
    cfg = problem.config
    assert np.asarray(problem.sym.capsule_distances(apart)).min() > cfg.collision_range + 10 * cfg.distance_floor
    only_f4 = Weights(pose=0, manipulability=0, joint_limits=0, collision=1, jerk=0)
    _, _, _, _, stage = problem.evaluate(np.tile(apart, (N, 1)), hold_request(problem, apart), only_f4)
    assert stage.max() == pytest.approx(problem.stage_cost_floor(only_f4), rel=1e-6)
    # the same in the method's (paper) form of f4
    paper = LacProblem(problem.sym, ProblemConfig(horizon=N, collision_form="paper"))
    _, _, _, _, stage = paper.evaluate(np.tile(apart, (N, 1)), hold_request(paper, apart), only_f4)
    assert stage.max() == pytest.approx(paper.stage_cost_floor(only_f4), rel=1e-6)
    assert paper.stage_cost_floor(only_f4) != pytest.approx(problem.stage_cost_floor(only_f4), rel=1e-3)
    # f2 alone: tr(A) tr(A^-1) >= 36 per arm, two arms
    only_f2 = Weights(pose=0, manipulability=1, joint_limits=0, collision=0, jerk=0)
    _, _, _, _, stage = problem.evaluate(np.tile(apart, (N, 1)), hold_request(problem, apart), only_f2)
    assert stage.min() >= problem.stage_cost_floor(only_f2) == 72.0


def test_parallel_equals_sequential(tiny_jobs, tiny_rows):
    parallel = run_sweep(tiny_jobs, workers=2, progress=lambda m: None)
    assert _comparable(parallel) == _comparable(tiny_rows)


def test_dask_local_cluster_equals_sequential(tiny_jobs, tiny_rows):
    pytest.importorskip("distributed", reason="the Dask path needs the optional extra [cluster]")
    rows = run_sweep(tiny_jobs, workers=2, scheduler="local", progress=lambda m: None)
    assert _comparable(rows) == _comparable(tiny_rows)


def test_threaded_dask_workers_give_the_rows_of_one_process(tmp_path):
    """Generated solvers and the compiled loop on the threads of one Dask worker: what an external
    ``--scheduler`` with multi-threaded workers runs. The jobs take turns on CasADi's lock, and
    every instance owns its C memory, so the rows equal those of a single process, bit for bit
    outside the timings."""
    distributed = pytest.importorskip("distributed", reason="the Dask path needs the optional extra [cluster]")
    from lac_casadi import load_robot
    from lac_casadi.codegen.loop_lib import build_loop

    gen = str(tmp_path / "gen")
    jobs = expand_jobs(["collision", "reach"], ["horizon", "rti"], [3], duration=0.15, generated_dir=gen)
    prepare_solvers(jobs, say=lambda line: None)
    build_loop(load_robot(), out=gen, progress=False, log=False)
    single = run_sweep(jobs, workers=1, progress=lambda m: None)
    assert all(r["status"] == "ok" for r in single), [r["status"] for r in single]
    assert all(r["metrics"]["failed_solves"] == 0 for r in single)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=len(jobs), processes=False, dashboard_address=None
    ) as cluster:
        threaded = run_sweep(jobs, scheduler=cluster.scheduler_address, progress=lambda m: None)
    assert _comparable(threaded) == _comparable(single)


def test_jobs_on_threads_of_one_process_take_turns(monkeypatch):
    """CasADi is not thread-safe (building or evaluating its objects on two threads at once can
    crash the process), so the jobs on the threads of one worker never overlap."""
    import threading
    import time

    from lac_casadi.experiments import compare

    inside, most, guard = [0], [0], threading.Lock()

    def job_body(job, row):
        with guard:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(0.05)
        with guard:
            inside[0] -= 1

    monkeypatch.setattr(compare, "_simulate_job", job_body)
    jobs = expand_jobs(["collision"], ["none"], [], duration=0.1) * 4
    rows: list = []
    threads = [threading.Thread(target=lambda j=j: rows.append(compare.run_job(j))) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert most[0] == 1, f"{most[0]} jobs ran at once"
    assert all(r["metrics"]["wall_s"] >= 0.05 for r in rows)


def test_unreachable_scheduler_names_the_address(tiny_jobs):
    pytest.importorskip("distributed", reason="the Dask path needs the optional extra [cluster]")
    with pytest.raises(LacError, match="could not reach the Dask scheduler at 'tcp://127.0.0.1:9'"):
        run_sweep(tiny_jobs[:1], scheduler="tcp://127.0.0.1:9", progress=lambda m: None)


def test_missing_dask_names_the_install_command(tiny_jobs, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(LacError, match=r"optional extra \[cluster\]: pip install"):
        run_sweep(tiny_jobs[:1], scheduler="local", progress=lambda m: None)


def test_a_failing_run_is_reported_and_the_others_finish(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[scenario]\nduration = 1.0\n[trajectory\n", encoding="utf-8")
    jobs = expand_jobs([str(bad), "collision"], ["none"], [], duration=0.2)
    rows = run_sweep(jobs, workers=1, progress=lambda m: None)
    assert rows[0]["status"].startswith("error: SpecError:") and "not valid TOML" in rows[0]["status"]
    assert rows[1]["status"] == "ok" and rows[1]["metrics"]["min_distance_m"] > 0
    table = format_table(rows)
    assert "error: SpecError" in table and "| collision | default | none | - | all |" in table


def test_ablation_switches_off_one_objective_per_row():
    jobs = expand_jobs(["collision"], ["none", "horizon"], [3], ablate=True, duration=0.05, use_generated=False)
    assert [j.ablation for j in jobs] == [
        "all",
        "all",
        "no f2 manipulability",
        "no f3 joint limits",
        "no f4 collision",
        "no f5 jerk",
    ]
    rows = run_sweep(jobs[:1] + jobs[4:5], workers=1, progress=lambda m: None)
    assert rows[1]["weights"]["collision"] == 0 and rows[0]["weights"]["collision"] > 0
    assert rows[1]["weights"]["pose"] == rows[0]["weights"]["pose"]


def test_weights_file_overrides_the_scenario(tmp_path):
    f = tmp_path / "w.toml"
    f.write_text("[weights]\nmanipulability = 0.5\n", encoding="utf-8")
    rows = run_sweep(expand_jobs(["collision"], ["none"], [], weights_file=str(f), duration=0.05), workers=1)
    assert rows[0]["weights"]["manipulability"] == 0.5
    f.write_text("[weights]\nmanipulabilty = 0.5\n", encoding="utf-8")
    with pytest.raises(LacError, match="unknown key 'manipulabilty'.*Did you mean 'manipulability'"):
        expand_jobs(["collision"], ["none"], [], weights_file=str(f))


def test_generated_solvers_are_built_once_and_shared(tmp_path):
    jobs = expand_jobs(["collision"], ["horizon"], [1], duration=0.05, generated_dir=str(tmp_path / "gen"))
    jobs += expand_jobs(["reach"], ["horizon"], [1], duration=0.05, generated_dir=str(tmp_path / "gen"))
    first = prepare_solvers(jobs, say=lambda line: None)
    assert len(first) == 1 and "built" in first[0]  # both scenarios plan at 100 Hz with N = 1: one solver
    assert "cached" in prepare_solvers(jobs, say=lambda line: None)[0]
    rows = run_sweep(jobs, workers=2, progress=lambda m: None)
    assert all(r["status"] == "ok" and r["notices"] == [] for r in rows)  # no "no generated solver" notice


def test_bad_input_lists_the_valid_values():
    with pytest.raises(LacError, match="unknown mode 'fast'; valid modes are: none, sequential, horizon, rti, mink"):
        expand_jobs(["collision"], ["fast"], [1])
    with pytest.raises(LacError, match="unknown scenario 'colision'.*bar, collision, .*generic, .*reach.*'collision'"):
        expand_jobs(["colision"], ["none"], [1])
    for bad in ("0", "-3", "1.5", "ten", "1,,2"):
        with pytest.raises(LacError, match="horizon"):
            parse_horizons(bad)
    assert parse_horizons("1, 5,10") == [1, 5, 10]
    for bad in ([0], [-2], [1.5], [True]):
        with pytest.raises(LacError, match="horizon"):
            expand_jobs(["collision"], ["horizon"], bad)


def test_cli_errors_and_mink_skip(capsys, monkeypatch, tmp_path):
    assert main(["compare", "--modes", "none,warp", "--out", str(tmp_path)]) == 2
    assert "unknown mode 'warp'; valid modes are: none" in capsys.readouterr().err
    assert main(["compare", "--horizons", "0", "--out", str(tmp_path)]) == 2
    assert "horizon 0 must be >= 1" in capsys.readouterr().err

    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mink" else real(name, *a))
    args = ["compare", "--scenarios", "collision", "--modes", "none,mink", "--duration", "0.05", "--workers", "1"]
    assert main([*args, "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "skipping mode mink: it needs the optional extra [peers]: pip install" in out
    assert "| collision | default | none | - | all |" in out and "| collision | default | mink |" not in out
    assert (tmp_path / "c" / "compare.csv").is_file()


def test_a_crashing_run_is_recorded_as_a_crash_with_its_traceback(monkeypatch):
    """A programming error in one run is not a solver failure: the row says crash, with the traceback."""
    import lac_casadi.experiments.compare as compare

    def broken(job, row):
        raise ZeroDivisionError("division by zero in a run")

    jobs = expand_jobs(["collision"], ["none"], [], duration=0.05)
    monkeypatch.setattr(compare, "_simulate_job", broken)
    rows = run_sweep(jobs + expand_jobs(["reach"], ["none"], [], duration=0.05), workers=1, progress=None)
    assert rows[0]["status"] == "crash: ZeroDivisionError: division by zero in a run"
    assert "ZeroDivisionError" in rows[0]["traceback"] and "broken" in rows[0]["traceback"]
    assert rows[0]["metrics"] == {"wall_s": rows[0]["metrics"]["wall_s"]} and "failed_solves" not in rows[0]["metrics"]
    assert rows[1]["status"].startswith("crash:")  # the same broken function runs the second job


def _row(scenario, mode, pos, ori, status="ok", **job):
    return {
        "scenario": scenario, "mode": mode, "horizon": None if mode == "none" else 10, "ablation": "all",
        "robot": None, "weights_file": None, "duration": None, "realtime": False, "status": status,
        "metrics": {"position_max_m": pos, "orientation_max_rad": ori}, "extra": {}, "series": {}, **job,
    }  # fmt: skip


def test_increase_over_none_pairs_each_run_with_the_none_of_its_scenario():
    import math

    from lac_casadi.experiments.compare import with_increase_over_none

    rows = [
        _row("collision", "none", 0.001, 0.002),
        _row("collision", "horizon", 0.004, 0.001),
        _row("reach", "rti", 0.003, 0.003),  # no none run of reach: no ratio
        _row("collision", "rti", 0.0015, 0.002, duration=1.0),  # another duration: another baseline (none missing)
        _row("bar", "none", 0.002, 0.002, status="stopped: unstable"),  # a none that did not finish is no baseline
        _row("bar", "horizon", 0.002, 0.002),
        _row("collision", "horizon", 0.003, 0.003, ablation="no f4 collision", realtime=True),
        _row("collision", "none", 0.002, 0.004, law="method"),  # each law compares with its own none
        _row("collision", "horizon", 0.006, 0.004, law="method"),
    ]
    out = with_increase_over_none(rows)
    ratios = [(r["extra"]["position_max_over_none"], r["extra"]["orientation_max_over_none"]) for r in out]
    assert ratios[0] == (1.0, 1.0)
    assert ratios[1] == pytest.approx((4.0, 0.5), rel=1e-12)
    assert all(math.isnan(x) for k in (2, 3, 4, 5) for x in ratios[k])
    assert ratios[6] == pytest.approx((3.0, 1.5), rel=1e-12)  # ablations and realtime compare with the plain none
    assert ratios[8] == pytest.approx((3.0, 1.0), rel=1e-12)
    assert all(r["extra"] == {} for r in rows)  # the input rows are left as they were
    table = format_table(rows)
    assert "| collision | default | horizon | 10 | all |" in table and "| 4.00 | 0.50 |" in table
    assert "| collision | method | horizon | 10 | all |" in table


def test_the_method_law_keeps_the_scenario_stiffness_and_drops_the_decoupling():
    from lac_casadi.control.impedance import ControllerGains
    from lac_casadi.experiments.compare import expand_jobs, law_gains

    scenario = ControllerGains(k_null=10.0, k_pos=1200.0)
    assert law_gains(scenario, "default") is scenario
    method = law_gains(scenario, "method")
    assert method == ControllerGains.method(k_null=10.0, k_pos=1200.0)
    assert (method.projector, method.bias_compensation, method.acceleration_feedforward) == ("kinematic", 0.0, 0.0)
    assert method.pinv_damping == 0.02 != scenario.pinv_damping  # the method's damping, not the default's
    jobs = expand_jobs(["collision"], ["none", "horizon"], [10], laws=["default", "method"])
    assert [(j.law, j.mode) for j in jobs] == [
        ("default", "none"), ("default", "horizon"), ("method", "none"), ("method", "horizon")
    ]  # fmt: skip
    with pytest.raises(LacError, match="unknown control law 'metod'.*Did you mean 'method'"):
        expand_jobs(["collision"], ["none"], [10], laws=["metod"])
