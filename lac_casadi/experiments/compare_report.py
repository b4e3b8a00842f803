"""The outputs of a comparison sweep: the markdown table, CSV, JSON and PNG plots.

Besides each run's metrics, every row gets the flange error's increase over the controller
alone: ``position_max_over_none`` = position_max(row) / position_max(none) and
``orientation_max_over_none`` likewise, the ``none`` row being that of the same scenario
(same robot, weights file and duration; every ablation and realtime setting compares with
it). 1.0 means the planner costs the flanges nothing; the target is at most
max(1.2, 1 + 1 mm / position_max(none)).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.simulate import MODES
from .compare_jobs import HORIZONLESS, PLANNER_MODES

__all__ = ["COLUMNS", "OVER_NONE", "format_table", "with_increase_over_none", "write_outputs"]

Row = dict[str, Any]

COLUMNS = (
    ("min_distance_m", "min dist [mm]", 1e3, ".1f"),
    ("position_max_m", "pos max [mm]", 1e3, ".2f"),
    ("position_rms_m", "pos rms [mm]", 1e3, ".2f"),
    ("orientation_max_rad", "ori max [mrad]", 1e3, ".2f"),
    ("position_max_over_none", "pos / none", 1.0, ".2f"),
    ("orientation_max_over_none", "ori / none", 1.0, ".2f"),
    ("min_mu", "min mu", 1.0, ".4f"),
    ("min_limit_margin_rad", "limit margin [deg]", 180 / math.pi, ".1f"),
    ("limit_violations", "limit viol.", 1, "d"),
    ("torque_clip_steps", "clip steps", 1, "d"),
    ("cost_above_floor", "cost above floor", 1.0, ".4g"),
    ("solve_ms_median", "solve med [ms]", 1.0, ".2f"),
    ("solve_ms_p99", "solve p99 [ms]", 1.0, ".2f"),
    ("failed_solves", "failed", 1, "d"),
    ("best_effort_solves", "best effort", 1, "d"),
    ("real_time_factor", "RTF", 1.0, ".2f"),
)


# (ratio key, metric it divides): the flange error max of a run over that of `none` on its scenario.
OVER_NONE = (("position_max_over_none", "position_max_m"), ("orientation_max_over_none", "orientation_max_rad"))


def _baseline_key(row: Row) -> tuple[Any, ...]:
    """What a run shares with the `none` run it is compared with."""
    return (row["scenario"], row.get("robot"), row.get("weights_file"), row.get("duration"), row.get("law", "default"))


def with_increase_over_none(rows: list[Row]) -> list[Row]:
    """The rows, each with :data:`OVER_NONE` ratios in its ``extra`` (copies; ``rows`` is left as it is).

    A ratio is NaN where the scenario has no finished `none` run, or its error is not > 0.
    """
    base: dict[tuple[Any, ...], Row] = {}
    for r in rows:
        if r["mode"] == "none" and r["status"] == "ok":
            base.setdefault(_baseline_key(r), r)
    out = []
    for r in rows:
        ref = base.get(_baseline_key(r))
        extra = dict(r["extra"])
        for ratio, metric in OVER_NONE:
            num = r["metrics"].get(metric)
            den = None if ref is None else ref["metrics"].get(metric)
            ok = isinstance(num, (int, float)) and isinstance(den, (int, float)) and den > 0
            extra[ratio] = float(num) / float(den) if ok and math.isfinite(num) else float("nan")
        out.append({**r, "extra": extra})
    return out


def _value(row: Row, key: str) -> Any:
    if key in row["metrics"]:
        return row["metrics"][key]
    return row["extra"].get(key)


def _fmt(value: Any, scale: float, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if spec == "d":
        return str(int(value))
    return format(value * scale, spec)


def format_table(rows: list[Row]) -> str:
    """The sweep as a markdown table: one row per run, the metrics (and the increase over `none`) as columns."""
    rows = with_increase_over_none(rows)
    head = ["scenario", "law", "mode", "N", "weights"] + [c[1] for c in COLUMNS] + ["status"]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([" --- "] * 5 + [" ---: "] * len(COLUMNS) + [" --- "]) + "|",
    ]
    for r in rows:
        n = "-" if r["horizon"] is None else str(r["horizon"])
        cells = [r["scenario"], r.get("law", "default"), r["mode"], n, r["ablation"]]
        cells += [_fmt(_value(r, key), scale, spec) for key, _, scale, spec in COLUMNS]
        cells.append(r["status"].replace("|", "/"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _flat(row: Row) -> Row:
    out = {k: row[k] for k in ("scenario", "mode", "horizon", "ablation", "realtime", "status")}
    out["law"] = row.get("law", "default")
    out.update(row["metrics"])
    out.update(row["extra"])
    return out


def write_outputs(rows: list[Row], out: str | Path) -> list[Path]:
    """Write ``compare.md``, ``compare.csv``, ``compare.json`` and the PNG plots into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = with_increase_over_none(rows)
    files = []
    (out / "compare.md").write_text(format_table(rows) + "\n", encoding="utf-8")
    files.append(out / "compare.md")
    flat = [_flat(r) for r in rows]
    keys: list[str] = []
    for f in flat:
        keys += [k for k in f if k not in keys]
    with open(out / "compare.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for f in flat:
            writer.writerow(f)
    files.append(out / "compare.csv")

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    (out / "compare.json").write_text(json.dumps({"rows": clean(rows)}, indent=1), encoding="utf-8")
    files.append(out / "compare.json")
    files += _plots(rows, out)
    return files


def _run_name(r: Row) -> str:
    n = "" if r["horizon"] is None else f" N={r['horizon']}"
    return f"{r['mode']}{n}" + ("" if r["ablation"] == "all" else f" ({r['ablation']})")


def _plots(rows: list[Row], out: Path) -> list[Path]:
    """The PNG plots of the finished runs: metrics per scenario, scaling against N, distance over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["metrics"].get("min_distance_m") is not None and r["status"] == "ok"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    figures = [
        ("metrics.png", _metrics_figure(plt, ok, scenarios)),
        ("scaling.png", _scaling_figure(plt, ok, scenarios)),
        ("min_distance_collision.png", _distance_figure(plt, ok)),
    ]
    files = []
    for name, fig in figures:
        if fig is None:
            continue
        fig.tight_layout()
        files.append(out / name)
        fig.savefig(files[-1], dpi=90)
        plt.close(fig)
    return files


def _metrics_figure(plt: Any, ok: list[Row], scenarios: list[str]) -> Any:
    """A metric per scenario across modes, as bars."""
    shown = [c for c in COLUMNS if c[0] in ("min_distance_m", "position_max_m", "min_mu", "min_limit_margin_rad")]
    shown.append(("cost_above_floor", "cost above floor", 1.0, ".4g"))
    fig, axes = plt.subplots(
        len(shown), len(scenarios), figsize=(max(5, 4.5 * len(scenarios)), 2.4 * len(shown)), squeeze=False
    )
    for j, sc in enumerate(scenarios):
        mine = [r for r in ok if r["scenario"] == sc]
        names = [_run_name(r) for r in mine]
        for i, (key, title, scale, _) in enumerate(shown):
            ax = axes[i][j]
            vals = [(_value(r, key) or float("nan")) * scale for r in mine]
            ax.bar(range(len(vals)), vals, color=[f"C{list(MODES).index(r['mode'])}" for r in mine])
            ax.set_xticks(range(len(vals)), names if i == len(shown) - 1 else [""] * len(vals), rotation=70, fontsize=7)
            finite = [v for v in vals if math.isfinite(v)]
            if key == "cost_above_floor" and finite and min(finite) > 0:
                ax.set_yscale("log")
            ax.set_ylabel(title, fontsize=8)
            if i == 0:
                ax.set_title(sc)
    return fig


def _scaling_figure(plt: Any, ok: list[Row], scenarios: list[str]) -> Any:
    """Solve time and cost above floor against N, per formulation; the horizonless modes as lines."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for sc_i, sc in enumerate(scenarios):
        for mode in PLANNER_MODES:
            pts = sorted(
                (r["horizon"], r["metrics"]["solve_ms_median"], _value(r, "cost_above_floor"))
                for r in ok
                if r["scenario"] == sc and r["mode"] == mode and r["ablation"] == "all"
            )
            if not pts:
                continue
            n, ms, cost = zip(*pts)
            style = dict(color=f"C{MODES.index(mode)}", marker="os^"[sc_i % 3], label=f"{mode} ({sc})")
            a1.plot(n, ms, **style)
            a2.plot(n, cost, **style)
        for mode in HORIZONLESS:
            for r in ok:
                if r["scenario"] == sc and r["mode"] == mode:
                    c = _value(r, "cost_above_floor")
                    if c is not None:
                        a2.axhline(c, color=f"C{MODES.index(mode)}", ls="--", lw=1, label=f"{mode} ({sc})")
    a1.set(xlabel="horizon N", ylabel="median solve time per update [ms]")
    a2.set(xlabel="horizon N", ylabel="closed-loop cost above floor per step")
    for ax in (a1, a2):  # log scale only where there is something positive to show
        ys = [y for line in ax.get_lines() for y in np.asarray(line.get_ydata(), dtype=float)]
        if ys and all(math.isfinite(y) and y > 0 for y in ys):
            ax.set_yscale("log")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    return fig


def _distance_figure(plt: Any, ok: list[Row]) -> Any:
    """Minimum distance over time, none against horizon on the collision scenario (``None``: no such runs)."""
    picks = [
        r
        for r in ok
        if r["scenario"] == "collision" and r["mode"] in ("none", "horizon") and r["ablation"] == "all" and r["series"]
    ]
    if not picks:
        return None
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in picks:
        s = r["series"]
        ax.plot(s["t"], 1e3 * np.asarray(s["min_distance"], dtype=float), label=_run_name(r))
    ax.set(xlabel="t [s]", ylabel="min inter-arm distance [mm]", title="collision: none vs horizon")
    ax.axhline(0, color="k", lw=0.8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig
