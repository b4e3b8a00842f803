"""The bench's target checks and report, on a synthetic report (the timed bench is `lac-casadi bench`)."""

from __future__ import annotations

import json

import numpy as np

from lac_casadi.bench import TARGETS, BenchEntry, BenchReport, _checks, format_table, write_json


def _entry(name, median, p99=None, cost=1.0, speedup=1.0):
    return BenchEntry(name, median, median, p99 or median, 1.0, cost, 0.05, 1.0, speedup)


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
            _entry("slsqp-sequential", 200.0),
            _entry("gn-generated", 0.5, p99=1.5, speedup=400.0),
            _entry("gn-rti-generated", 0.3, cost=1.05, speedup=700.0),
        ],
        agreement={"instances": 100, "max_rel_cost_diff": 1e-8, "median_rel_cost_diff": 1e-11, "ipopt_failed": 0},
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
            "median_rel_cost_diff": 1e-10,
            "ipopt_failed": 0,
            "ipopt_precision_limit": 3,
        },
    }
    return report


def test_checks_compare_each_target_in_its_direction():
    met = {c["target"]: c["met"] for c in _checks(_report(12.0, 2.0, 1e-8))}
    assert met["closed loop horizon real-time factor [x]"] and met["closed loop rti 1 kHz real-time factor [x]"]
    assert met["relative cost difference to Ipopt, closed loop"] and met["converged speed-up over SLSQP [x]"]
    assert not met["RTI update median [ms]"]  # 0.3 > 0.25
    assert not met["gn time N = 40 / N = 5"]  # 20 > 10
    assert met["gn-rti time N = 40 / N = 5"]  # 8 <= 10
    assert met["realtime against instant plans, largest change"]
    met = {c["target"]: c["met"] for c in _checks(_report(8.0, 0.5, 2e-6))}
    assert not met["closed loop horizon real-time factor [x]"] and not met["closed loop rti 1 kHz real-time factor [x]"]
    assert not met["relative cost difference to Ipopt, closed loop"]
    assert set(TARGETS) >= {"rtf_horizon", "rtf_rti", "realtime_change"}


def test_report_prints_and_writes_strict_json(tmp_path):
    report = _report(12.0, 2.0, 1e-8)
    report.entries.append(_entry("broken", float("nan")))
    report.checks = _checks(report)
    text = format_table(report)
    assert "`run --mode rti --lac-rate 1000` | 2.00" in text and "closed-loop updates" in text
    write_json(report, tmp_path / "b.json")
    data = json.loads((tmp_path / "b.json").read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert data["closed_loop"]["horizon"]["real_time_factor"] == 12.0
    assert data["results"][-1]["median_ms"] is None and np.isfinite(data["checks"][0]["value"])
