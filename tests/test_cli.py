"""The lac-casadi command line."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from lac_casadi.cli import main


def test_info_prints_the_model_summary(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "robot dual_iiwa14: 14 arm joints in 2 arms" in out
    assert "left_joint_4         -120.0      120.0       75.0      176.0" in out
    assert "right_joint_7        -175.0      175.0      135.0       40.0" in out
    assert "base frame left_link_0, flange frame left_flange" in out
    assert "capsules (16)" in out and "right_link_5   on right_link_5" in out
    assert "collision pairs: 61 used, 3 excluded" in out
    assert "excluded left_link_0 - right_link_0: fixed to each other" in out
    assert out.count("\n  left_link_") >= 8 + 61 - 1  # capsule rows plus pair rows


def test_info_with_missing_spec_is_a_clear_error(capsys, tmp_path):
    assert main(["info", "--robot", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err
    assert "lac-casadi: error: robot description file not found" in err and "none.toml" in err


def test_build_model_check(capsys):
    assert main(["build-model", "--check"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_console_script_is_installed():
    exe = shutil.which("lac-casadi")
    if exe is None:
        pytest.fail("the lac-casadi console script is not on PATH; install with `pip install -e .`")
    res = subprocess.run([exe, "info"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "collision pairs: 61 used" in res.stdout


def test_module_entry_point():
    res = subprocess.run([sys.executable, "-m", "lac_casadi.cli", "info"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "flange frame right_flange" in res.stdout


def test_run_writes_metrics_log_and_plots(tmp_path):
    import json

    out = tmp_path / "run"
    assert main(["run", "--mode", "none", "--duration", "0.3", "--out", str(out)]) == 0
    data = json.loads((out / "metrics.json").read_text())
    assert data["scenario"] == "collision" and data["mode"] == "none"
    assert {"min_distance_m", "position_max_m", "failed_solves", "real_time_factor"} <= set(data["metrics"])
    assert (out / "log.npz").is_file() and (out / "min_distance.png").is_file()


def test_video_renders_offscreen_or_names_the_gl_backend(tmp_path):
    """With EGL available the GIF is written; without a GL backend the error names MUJOCO_GL and the package."""
    import os

    gif = tmp_path / "run.gif"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac_casadi.cli",
            "run",
            "--mode",
            "none",
            "--duration",
            "0.2",
            "--out",
            str(tmp_path / "o"),
            "--video",
            str(gif),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    if res.returncode == 0:
        assert gif.is_file() and gif.stat().st_size > 1000
    else:
        assert "MUJOCO_GL" in res.stderr and "apt-get install" in res.stderr
    assert main(["run", "--duration", "0.1", "--out", str(tmp_path / "o"), "--video", str(tmp_path / "x.mp4")]) == 2


def test_viewer_without_display_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["run", "--duration", "0.1", "--out", str(tmp_path / "o"), "--viewer"]) == 2
    assert "--viewer needs a display" in capsys.readouterr().err


def test_unknown_scenario_lists_the_valid_ones(capsys):
    assert main(["run", "--scenario", "dance"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'dance'" in err and "collision" in err and "reach" in err
