"""Trajectories: CSV parsing with clear errors, interpolation, min-jerk timing."""

from __future__ import annotations

import numpy as np
import pytest

from lac_casadi import LacError
from lac_casadi.tasks.trajectory import CSV_COLUMNS, circle, line, load_csv, min_jerk

HEADER = ",".join(CSV_COLUMNS)
ROW0 = "0,0.5,0.2,1.0,1,0,0,0,0.5,-0.2,1.0,1,0,0,0"
ROW1 = "1,0.6,0.2,1.0,0,1,0,0,0.6,-0.2,0.9,1,0,0,0"


def test_csv_interpolates_positions_linearly_and_orientations_by_slerp(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("\n".join([HEADER, ROW0, ROW1]))
    traj = load_csv(f)
    p, R, v = traj.sample(0.5)
    assert np.allclose(p[0], [0.55, 0.2, 1.0]) and np.allclose(p[1], [0.55, -0.2, 0.95])
    # halfway from identity to a half turn about x: a quarter turn about x
    assert np.allclose(R[0], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    assert np.allclose(v[0, :3], [0.1, 0, 0]) and np.allclose(v[0, 3:], [np.pi, 0, 0])
    assert np.allclose(traj.sample(5.0)[0], [[0.6, 0.2, 1.0], [0.6, -0.2, 0.9]])  # held after the end


@pytest.mark.parametrize(
    "lines, message",
    [
        ([HEADER, ROW0, "1,0.6,abc" + ROW1[9:]], "line 3, column 'left_y': 'abc' is not a number"),
        ([HEADER, ROW0, ROW1.rsplit(",", 1)[0]], "line 3: 14 columns, expected 15"),
        ([HEADER.replace("left_qw", "left_w"), ROW0], "line 1: the header must be exactly"),
        ([HEADER, ROW0, ROW0], "line 3, column 't': times must increase"),
        ([HEADER, ROW0.replace("1,0,0,0", "0,0,0,0", 1)], "line 2: a quaternion is zero"),
        ([HEADER, "0,0.5,0.2,nan,1,0,0,0,0.5,-0.2,1.0,1,0,0,0"], "line 2, column 'left_z': 'nan' is not finite"),
        ([HEADER], "no data rows"),
    ],
)
def test_malformed_csv_names_line_and_column(tmp_path, lines, message):
    f = tmp_path / "bad.csv"
    f.write_text("\n".join(lines))
    with pytest.raises(LacError, match=message):
        load_csv(f)


def test_missing_and_binary_csv(tmp_path):
    with pytest.raises(LacError, match="trajectory file not found"):
        load_csv(tmp_path / "none.csv")
    f = tmp_path / "bin.csv"
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(LacError, match="not a UTF-8 text file"):
        load_csv(f)


def test_non_unit_quaternions_are_normalised_with_a_warning(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("\n".join([HEADER, ROW0.replace("1,0,0,0", "2,0,0,0", 1), ROW1]))
    with pytest.warns(UserWarning, match="normalised"):
        traj = load_csv(f)
    assert np.allclose(traj.sample(0.0)[1][0], np.eye(3))


def test_min_jerk_is_at_rest_at_the_waypoints():
    p0 = np.array([[0.5, 0.2, 1.0], [0.5, -0.2, 1.0]])
    p1 = p0 + [0.1, 0.0, -0.1]
    R = np.broadcast_to(np.eye(3), (2, 3, 3))
    traj = min_jerk([0.0, 2.0], [p0, p1], rotations=[R, R])
    assert np.allclose(traj.sample(1.0)[0], 0.5 * (p0 + p1))  # symmetric profile
    assert np.allclose(traj.sample(1e-9)[2], 0, atol=1e-6) and np.allclose(traj.sample(2.0 - 1e-9)[2], 0, atol=1e-6)
    peak = traj.sample(1.0)[2][0, :3]
    assert np.allclose(peak, 1.875 * (p1 - p0)[0] / 2.0)  # the quintic's peak speed, 15/8 of the mean
    seg = line(p0, p1, R, 0.0, 2.0)
    assert np.allclose(seg.sample(1.0)[0], traj.sample(1.0)[0])


def test_circle_stays_on_its_radius():
    c = np.array([[0.5, 0.2, 1.0], [0.5, -0.2, 1.0]])
    traj = circle(
        c, 0.05, [1, 0, 0], np.broadcast_to(np.eye(3), (2, 3, 3)), period=2.0, duration=2.0, phase_signs=[1, -1]
    )
    for t in np.linspace(0, 2, 17):
        p = traj.sample(t)[0]
        assert np.allclose(np.linalg.norm(p - c, axis=1), 0.05, atol=2e-5)
        assert np.allclose(p[:, 0], 0.5)
