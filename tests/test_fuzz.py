"""Fuzzed inputs at every public entry point: each case ends in a LacError or a result flagged as such.

Any other exception fails the test (a crash), never counted as a failed solve. The NLP cases
solve with every solver kind of the registry (generated gn, gn-rti and sqp; every in-process
kind, the library peers included), in every formulation it solves, cold and warm-started; a
failed result must name a known reason (``conftest.failure_reasons``). A CLI exit code must
come with what it means: exit 1 a LacError's message, never a crash, and no traceback ever.
Every case is timed; the slowest must stay far below a hang. The counts per entry point are
printed (``pytest -s``) and add up to well over 1000 cases. Hypothesis runs derandomised, so
CI sees the same cases every time.
"""

from __future__ import annotations

import string
import time
from collections import Counter

import numpy as np
import pytest
from conftest import failure_reasons

hypothesis = pytest.importorskip("hypothesis", reason="the fuzz tests need hypothesis (in the [test] extra)")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from lac_casadi import ArmSpec, Capsule, LacError, RobotModel, SymbolicModel, load_robot  # noqa: E402
from lac_casadi.cli import main  # noqa: E402
from lac_casadi.nlp import LacProblem, ProblemConfig, Weights  # noqa: E402
from lac_casadi.nlp.result import LacResult  # noqa: E402
from lac_casadi.paths import data_dir  # noqa: E402
from lac_casadi.robots.load import read_robot_spec  # noqa: E402
from lac_casadi.tasks.scenarios import load_scenario, scenario_dir  # noqa: E402
from lac_casadi.tasks.trajectory import CSV_COLUMNS, load_csv  # noqa: E402

COUNTS: Counter = Counter()
SLOWEST: dict = {}
HANG_S = 60.0  # a case slower than this counts as a hang


def fuzz(n: int):
    return settings(
        max_examples=n,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def run_case(kind: str, fn):
    """Run one case; LacError or a returned value are the only acceptable ends."""
    t0 = time.perf_counter()
    try:
        out = fn()
        COUNTS[(kind, "result")] += 1
    except LacError as exc:
        assert str(exc).strip(), "a LacError must say what was wrong"
        COUNTS[(kind, "LacError")] += 1
        out = None
    dt = time.perf_counter() - t0
    SLOWEST[kind] = max(SLOWEST.get(kind, 0.0), dt)
    assert dt < HANG_S, f"{kind}: a case took {dt:.1f} s"
    return out


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    total = sum(COUNTS.values())
    print(f"\nfuzz cases: {total}")
    for kind in sorted({k for k, _ in COUNTS}):
        parts = ", ".join(f"{o} {n}" for (k, o), n in sorted(COUNTS.items()) if k == kind)
        print(f"  {kind:<14} {parts}; slowest {SLOWEST[kind]:.2f} s")
    print("  seconds by solver: " + ", ".join(f"{k} {v:.1f}" for k, v in sorted(SECONDS.items())))
    print("  failed solves by reason: " + ", ".join(f"{r} {n}" for r, n in sorted(FAILED_REASONS.items())))
    print(
        "  solves by solver (cold/warm): "
        + ", ".join(f"{k} {REACHED[(k, False)]}/{REACHED[(k, True)]}" for k in sorted({k for k, _ in REACHED}))
    )


# --- strategies ------------------------------------------------------------------------------------

nasty = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, 0.0])
floats = st.one_of(st.floats(-10, 10, allow_nan=False), nasty)


def vectors(n):
    """Mostly n-vectors, sometimes a wrong length; entries mostly sane, sometimes nasty."""
    length = st.one_of(st.just(n), st.just(n), st.just(n), st.integers(0, n + 3))
    return length.flatmap(lambda k: st.lists(floats, min_size=k, max_size=k))


def _fuzz_solvers():
    """Every solver kind of the registry, in each formulation it solves: in-process where it runs
    in-process, generated where it exists only as C, and the generated sqp beside the in-process one
    (the other generated twins are checked against theirs in tests/codegen)."""
    from lac_casadi.codegen.registry import SOLVER_KINDS

    out = []
    for name, info in SOLVER_KINDS.items():
        if info.generated and (not info.in_process or name == "sqp"):
            out.append((name, "horizon", True))
        if info.in_process:
            out += [(name, formulation, False) for formulation in info.formulations]
    return tuple(out)


# Every solver kind and formulation the NLP fuzz reaches: (kind, formulation, generated).
FUZZ_SOLVERS = _fuzz_solvers()
REACHED: Counter = Counter()  # (solver label, warm) -> cases that reached a solve
SECONDS: Counter = Counter()
FAILED_REASONS: Counter = Counter()  # why the failed solves failed (conftest.failure_reasons)
FUZZ_N = 5  # the horizon of test_gn's builds: the generated solvers come from the shared cache


@pytest.fixture(scope="module")
def small_problem(sym):
    return LacProblem(sym, ProblemConfig(horizon=FUZZ_N))


@pytest.fixture(scope="module")
def solvers(small_problem, generated_cache):
    """One solver of every kind: generated ones with their default options (built once per session),
    in-process ones capped at 10 iterations so that a far target ends quickly."""
    from lac_casadi.codegen.registry import make_solver
    from lac_casadi.nlp import SolverOptions

    out = {}
    for kind, formulation, generated in FUZZ_SOLVERS:
        # slsqp-fd differentiates by finite differences: 71 cost evaluations a gradient at N = 5
        options = None if generated else SolverOptions(max_iter=4 if kind == "slsqp-fd" else 10)
        solver = make_solver(
            small_problem, kind, formulation, options,
            generated=generated, generated_dir=generated_cache, progress=False, log=False,
        )  # fmt: skip
        out[f"{formulation}/{solver.label}"] = solver
    return out


# --- the NLP ---------------------------------------------------------------------------------------


def _fuzzed_request_inputs(robot, prob, rng, data):
    """(q, history, target positions, target rotations): mostly valid, sometimes far, nasty or malformed."""
    nq, N = robot.nq, prob.horizon
    kind = data.draw(st.sampled_from(["valid", "valid", "far", "moving", "q_nasty", "shape", "rotation"]))
    q = robot.random_q(rng, margin=0.05)
    hist = np.array([q, q, q])
    from lac_casadi.control.impedance import ImpedanceController

    p0, R0 = ImpedanceController(robot).flange_poses(q)
    target_p = np.array([p0] * N) + rng.normal(scale=0.02, size=(N, 2, 3))
    target_R = np.array([R0] * N)
    if kind == "far":
        target_p = target_p + rng.normal(scale=data.draw(st.sampled_from([1.0, 10.0, 1e6])), size=target_p.shape)
    elif kind == "moving":  # a history at up to twice the velocity limits, at times outside the bounds
        step = prob.max_step() * rng.uniform(-2, 2, size=nq)
        hist = np.array([q - 2 * step, q - step, q]) + data.draw(st.sampled_from([0.0, 0.0, 0.3]))
    elif kind == "q_nasty":
        q = np.array(data.draw(vectors(nq)))
        hist = np.array(data.draw(st.sampled_from([hist, np.full((3, nq), np.nan), hist * 1e6])))
    elif kind == "shape":
        target_p = rng.normal(size=data.draw(st.sampled_from([(N, 3), (N + 1, 2, 3), (2, 2), (0,)])))
    elif kind == "rotation":
        target_R = target_R + rng.normal(scale=data.draw(st.sampled_from([1e-3, 1.0])), size=target_R.shape)
    return q, hist, target_p, target_R


LAST: dict = {}  # solver label -> its last result (a warm start for a later case)


@fuzz(200)
@given(data=st.data())
def test_nlp_request_and_solve(robot, small_problem, solvers, data):
    """Every kind, both formulations, cold and warm: a LacError, a success, or a failure that says why.

    An exception of any other type ends the test (a crash); a failed result must carry a known
    reason (:func:`conftest.failure_reasons`), and a success must be finite and within the bounds.
    """
    prob, rng = small_problem, np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    q, hist, target_p, target_R = _fuzzed_request_inputs(robot, prob, rng, data)
    labels = sorted(solvers)
    label = labels[rng.integers(len(labels))]  # uniform: a drawn index would favour the first ones
    warm = LAST.get(label) if data.draw(st.booleans()) else None
    weights = data.draw(st.sampled_from([Weights(), Weights(collision=0.0), Weights(pose=1e6, jerk=0.0)]))
    lo, hi = prob.bounds()

    def case():
        t0 = time.perf_counter()
        req = prob.request(q, hist, target_p, target_R)
        REACHED[(label, warm is not None)] += 1
        res = solvers[label].solve(req, weights, warm=warm)
        assert isinstance(res, LacResult)
        assert res.q_traj.shape == (prob.horizon, prob.nq)
        assert np.all(np.isfinite(res.q_traj)), "a returned plan is never NaN"
        if res.success:
            assert np.isfinite(res.cost), f"{label}: a success with a non-finite cost ({res.status})"
            assert np.all(res.q_traj >= lo - 1e-8) and np.all(res.q_traj <= hi + 1e-8), label
        else:
            reasons = failure_reasons(res.status)
            assert reasons, f"{label}: a failed solve says why, got {res.status!r}"
            FAILED_REASONS.update(reasons)
        LAST[label] = res
        SECONDS[label] += time.perf_counter() - t0
        return res

    run_case("nlp", case)


@pytest.mark.parametrize("label_index", range(len(FUZZ_SOLVERS)))
def test_every_solver_cold_then_warm(robot, small_problem, solvers, label_index):
    """Each solver on two updates of a moving target, the second warm-started from the first:
    both a success, or a failure with a known reason; the fuzz above draws from the same solvers."""
    kind, formulation, generated = FUZZ_SOLVERS[label_index]
    label = f"{formulation}/{kind}-generated" if generated else f"{formulation}/{kind}"
    prob, q = small_problem, robot.random_q(np.random.default_rng(label_index), margin=0.3)
    from lac_casadi.control.impedance import ImpedanceController

    p0, R0 = ImpedanceController(robot).flange_poses(q)
    ramp = np.linspace(0.1, 1.0, prob.horizon)[:, None, None] * np.array([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]])
    targets = np.array([p0] * prob.horizon) + ramp
    rotations = np.array([R0] * prob.horizon)
    res = None
    history = np.array([q, q, q])
    for update in range(2):
        req = prob.request(q, history, targets + 0.002 * update, rotations)
        REACHED[(label, res is not None)] += 1
        res = solvers[label].solve(req, warm=res)
        assert np.all(np.isfinite(res.q_traj)) and res.q_traj.shape == (prob.horizon, prob.nq)
        if not res.success:
            reasons = failure_reasons(res.status)
            assert reasons, (label, update, res.status)
            FAILED_REASONS.update(reasons)
        history = np.vstack([history[1:], res.q_traj[:1]])


# --- the model builders ----------------------------------------------------------------------------

names = st.one_of(
    st.sampled_from(["left_joint_1", "left_joint_2", "right_joint_1", "left_flange", "right_link_3", "universe"]),
    st.text(string.ascii_letters + "_", max_size=12),
)


@fuzz(200)
@given(data=st.data())
def test_model_builders(robot, sym, data):
    kind = data.draw(st.sampled_from(["arms", "frame", "distance"]))
    if kind == "arms":
        n_arms = data.draw(st.integers(0, 3))
        arms = []
        for k in range(n_arms):
            joints = tuple(data.draw(st.lists(names, max_size=8)))
            caps = tuple(
                Capsule(
                    data.draw(names),
                    data.draw(names),
                    tuple(data.draw(st.lists(floats, min_size=3, max_size=3))),
                    tuple(data.draw(st.lists(floats, min_size=3, max_size=3))),
                    data.draw(floats),
                )
                for _ in range(data.draw(st.integers(0, 2)))
            )
            arms.append(ArmSpec(data.draw(names) or f"arm{k}", joints, data.draw(names), data.draw(names), caps))

        def case():
            model = RobotModel(robot.pin_model, arms)
            SymbolicModel(model).fk(model.arms[0].flange_frame)
            return model

        run_case("model", case)
    elif kind == "frame":
        frame = data.draw(names)
        run_case("model", lambda: sym.fk(frame))
    else:
        q = np.array(data.draw(vectors(robot.nq)))

        def case():
            arr = robot.check_q(q)
            d = np.asarray(sym.capsule_distances(arr)).ravel()
            assert d.shape == (len(robot.pairs),)
            return d

        run_case("model", case)


# --- files: trajectory CSV, scenario TOML, robot TOML ------------------------------------------------


def _mutations(text: str):
    """Random bytes, truncations, and unit-mangled copies of a real file."""
    data = text.encode()
    return st.one_of(
        st.binary(max_size=400),
        st.integers(0, len(data)).map(lambda k: data[:k]),
        st.tuples(st.integers(0, max(len(data) - 1, 0)), st.binary(min_size=1, max_size=8)).map(
            lambda t: data[: t[0]] + t[1] + data[t[0] + len(t[1]) :]
        ),
        st.sampled_from([1000.0, 57.29578, 1e-3, -1.0]).map(lambda f: _scale_numbers(text, f).encode()),
    )


def _scale_numbers(text: str, factor: float) -> str:
    import re

    return re.sub(r"(?<![\w.])(\d+\.\d+)", lambda m: repr(float(m.group(1)) * factor), text)


CSV_SAMPLE = (
    ",".join(CSV_COLUMNS) + "\n" + "\n".join(f"{t},0.5,0.2,1.0,1,0,0,0,0.5,-0.2,1.0,1,0,0,0" for t in (0.0, 0.5, 1.0))
)


@fuzz(300)
@given(blob=_mutations(CSV_SAMPLE))
def test_trajectory_csv(blob, tmp_path_factory):
    path = tmp_path_factory.mktemp("csv") / "t.csv"
    path.write_bytes(blob)
    run_case("csv", lambda: load_csv(path))


@fuzz(150)
@given(blob=_mutations((scenario_dir() / "collision.toml").read_text()))
def test_scenario_toml(blob, robot, tmp_path_factory):
    path = tmp_path_factory.mktemp("sc") / "s.toml"
    path.write_bytes(blob)
    run_case("scenario", lambda: load_scenario(path, robot=robot))


@fuzz(150)
@given(blob=_mutations((data_dir("specs") / "dual_panda.toml").read_text()), build=st.integers(0, 9))
def test_robot_toml(blob, build, tmp_path_factory):
    folder = tmp_path_factory.mktemp("spec")
    path = folder / "r.toml"
    path.write_bytes(blob)
    # parse every case; load the full robot (model, capsules, MuJoCo scene) for one in ten
    run_case("robot-spec", lambda: load_robot(path, cache=folder) if build == 0 else read_robot_spec(path))


# --- the command line ------------------------------------------------------------------------------

cli_values = st.one_of(
    st.sampled_from(["0", "-1", "nan", "inf", "1e9", "0.001", "abc", "", "collision", "none", "rti", "x.toml"]),
    st.text(string.printable, max_size=10),
)


def _check_cli_outcome(command, argv, code, out, err, folder):
    """What an exit code must come with: 0 clean; 2 a usage error or a LacError's message; 1 a run that
    stopped early (its reason on stderr) or compare rows that ended in a LacError, never a crash.
    No traceback is ever printed."""
    assert code in (0, 1, 2), f"exit code {code!r} for {argv}"
    assert "Traceback" not in out + err, f"{argv} printed a traceback:\n{err[-2000:]}"
    if code == 2:
        assert "error:" in err, f"exit 2 without an error message for {argv}: {err!r}"
    elif code == 1:
        assert command in ("run", "compare"), f"{command} exited 1 for {argv}: {err!r}"
        if command == "run":
            assert "lac-casadi: error: " in err, f"run exited 1 without saying why: {err!r}"
        else:
            import json

            rows = json.loads((folder / "compare.json").read_text())["rows"]
            failed = [r["status"] for r in rows if r["status"] != "ok"]
            assert failed and "did not finish cleanly" in err, (argv, err)
            # a LacError met in the worker is "error: <type>: <message>"; a crash ("crash: ...") fails
            assert all(s.startswith("error: ") and "Error: " in s for s in failed), (argv, failed)


@fuzz(60)
@given(data=st.data())
def test_cli_arguments(data, tmp_path_factory, capsys):
    command = data.draw(st.sampled_from(["info", "run", "compare", "generate", "bench", "build-model", "nope"]))
    flags = {
        "info": ["--robot"],
        "run": ["--mode", "--scenario", "--duration", "--budget-ms", "--robot"],
        "compare": ["--modes", "--horizons", "--scenarios", "--workers", "--weights"],
        "generate": ["--horizon", "--dt", "--max-iter", "--tol", "--solver"],
        "bench": ["--horizon", "--updates", "--solvers"],
        "build-model": ["--spec"],
        "nope": ["--x"],
    }[command]
    argv = [command]
    if command == "compare":  # small defaults first; drawn flags given later override them
        argv += ["--scenarios", "collision", "--modes", "none", "--horizons", "1"]
    for _ in range(data.draw(st.integers(0, 3))):
        argv += [data.draw(st.sampled_from(flags)), data.draw(cli_values)]
    folder = tmp_path_factory.mktemp("cli")
    if command in ("run", "compare"):
        # what can run must run briefly: a valid combination simulates 1 ms, in-process
        argv += ["--duration", "0.001", "--out", str(folder), "--no-generated"]
        if command == "compare":
            argv += ["--workers", "1"]
    if command in ("generate", "bench"):
        argv += ["--horizon", data.draw(st.sampled_from(["0", "-2", "x", "1.5"]))]  # never a real build

    def case():
        capsys.readouterr()  # what earlier cases printed
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code
        out, err = capsys.readouterr()
        _check_cli_outcome(command, argv, code, out, err, folder)
        COUNTS[("cli", f"exit {code}")] += 1
        return code

    run_case("cli", case)


@pytest.mark.parametrize("raised", [ValueError("injected bug"), LacError("injected bad input")])
def test_the_cli_check_tells_a_crashed_run_from_bad_input(raised, tmp_path, capsys, monkeypatch):
    """compare exits 1 for a run that raised, whatever it raised; the outcome check above accepts a
    LacError's row and refuses a crash's (the fuzz would report it)."""
    from lac_casadi.experiments import compare

    def job(job, row):
        raise raised

    monkeypatch.setattr(compare, "_simulate_job", job)
    argv = ["compare", "--scenarios", "collision", "--modes", "none", "--horizons", "1", "--duration", "0.001"]
    argv += ["--out", str(tmp_path), "--no-generated", "--workers", "1"]
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 1
    if isinstance(raised, LacError):
        _check_cli_outcome("compare", argv, code, out, err, tmp_path)
    else:
        with pytest.raises(AssertionError, match="crash: ValueError: injected bug"):
            _check_cli_outcome("compare", argv, code, out, err, tmp_path)


def test_the_campaign_is_big_enough():
    """Runs last in this module: the cases above add up to at least 1000, and the NLP fuzz solved
    with every solver kind and formulation, cold and warm."""
    if not COUNTS:
        pytest.skip("counts the cases of the tests above it in this module, which did not run")
    assert sum(n for (_, o), n in COUNTS.items() if o in ("result", "LacError")) >= 1000, COUNTS
    labels = {f"{f}/{k}-generated" if g else f"{f}/{k}" for k, f, g in FUZZ_SOLVERS}
    assert {k for k, _ in REACHED} == labels
    missing = [(k, w) for k in labels for w in (False, True) if REACHED[(k, w)] == 0]
    assert not missing, f"never solved: {missing}"
