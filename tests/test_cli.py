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
