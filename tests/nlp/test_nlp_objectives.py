"""The five objectives against independent references (Pinocchio, coal, finite differences), and the
surrogates' documented properties."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from conftest import ELBOWS_2CM, coal_pair_distances, mirrored

from lac_casadi.nlp import ProblemConfig
from lac_casadi.nlp.terms import (
    capsule_clearances,
    collision_outer,
    manipulability_surrogate,
    smooth_clearance,
    soft_min,
)


def _rot(axis, angle):
    return pin.AngleAxis(angle, np.asarray(axis, float) / np.linalg.norm(axis)).matrix()


def _softplus(x, w):
    return w * np.logaddexp(0.0, x / w)


@pytest.fixture
def instance(problem):
    """A configuration with two joints inside the epsilon band, the elbows close, and offset targets."""
    robot, cfg = problem.robot, problem.config
    q = mirrored(ELBOWS_2CM)
    q[3] = robot.lower[3] + 0.25 * cfg.epsilon
    q[8] = robot.upper[8] - 0.4 * cfg.epsilon
    v = np.linspace(-1, 1, robot.nq)
    q1, q2, q3 = q - 0.002 * v, q - 0.003 * v**2, q + 0.001 * v
    data = robot.pin_model.createData()
    pin.framesForwardKinematics(robot.pin_model, data, robot.full_q(q))
    tp, tR = [], []
    for k, arm in enumerate(robot.arms):
        M = data.oMf[robot.frame_id(arm.flange_frame)]
        tp.append(M.translation + [0.01, -0.02 * (k + 1), 0.005])
        tR.append(M.rotation @ _rot([1, 2, 3], 0.2 + 0.1 * k))
    target = np.concatenate([np.concatenate([p, R.T.ravel()]) for p, R in zip(tp, tR)])
    return q, q1, q2, q3, np.array(tp), np.array(tR), target, data


def _f4_of_pair_distances(robot, config):
    """f4 as a function of the pair distances alone: the terms' outer chain, fed with any distances."""
    d = ca.SX.sym("d", len(robot.pairs))
    clear = capsule_clearances(d, robot.capsule_pairs, config)
    return ca.Function("f4_of_d", [d], [collision_outer(ca.vertcat(*clear), config)[0]])


def test_each_term_equals_an_independent_value(problem, instance):
    """f1 from Pinocchio's FK and the quaternion form, f2 from the singular values of Pinocchio's
    Jacobian, f3 by hand, f4 from coal's distances, f5 from numpy's third difference."""
    q, q1, q2, q3, tp, tR, target, data = instance
    robot, cfg = problem.robot, problem.config
    f = np.asarray(problem.stage.terms(q, q1, q2, q3, target)).ravel()

    # f1: ||x - x_d||^2 / l plus ||R - R_d||_F^2 / 8 = 1 - (q_d . q)^2 (eq. 6), per arm.
    f1 = 0.0
    for k, arm in enumerate(robot.arms):
        M = data.oMf[robot.frame_id(arm.flange_frame)]
        qa, qd = pin.Quaternion(M.rotation).coeffs(), pin.Quaternion(tR[k]).coeffs()
        f1 += np.sum((M.translation - tp[k]) ** 2) / cfg.pose_length + 1 - float(qa @ qd) ** 2
    # f2: tr(A) tr(A^-1) with A = J J^T + delta I, from the singular values s of Pinocchio's J:
    # A's eigenvalues are s^2 + delta.
    f2 = 0.0
    for arm in robot.arms:
        J = pin.computeFrameJacobian(
            robot.pin_model, data, robot.full_q(q), robot.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED
        )[:, robot.v_index[robot.arm_slice(arm.name)]]
        eig = np.linalg.svd(J, compute_uv=False) ** 2 + cfg.jacobian_damping
        f2 += eig.sum() * (1 / eig).sum()
    # f3: the instance puts joint 3 at 0.25 eps inside its lower band edge and joint 8 at 0.4 eps
    # inside its upper one: ((eps - 0.25 eps) / eps)^2 + ((eps - 0.4 eps) / eps)^2.
    f3 = 0.75**2 + 0.6**2
    # f4: the outer chain of the terms fed with coal's distances (the chain itself is checked
    # against its documented bounds in test_collision_term_lies_in_its_envelope_of_coal_distances).
    f4 = float(_f4_of_pair_distances(robot, cfg)(coal_pair_distances(robot, q)))
    # f5: the third difference of (q3, q2, q1, q) over dt^3.
    f5 = np.sum((np.diff(np.vstack([q3, q2, q1, q]), n=3, axis=0) / cfg.dt**3) ** 2)

    expected = np.array([f1, f2, f3, f4, f5])
    print("terms", f, "expected", expected)
    assert np.allclose(f, expected, rtol=1e-9, atol=1e-12)
    # the instance exercises the collision term: the close elbows cost more than twice its floor
    n_caps = sum(1 for mine in robot.capsule_pairs if mine)
    assert f[3] > 2 * n_caps * cfg.collision_k / (cfg.collision_range + cfg.distance_floor) ** 2


def _f4_envelope(d, robot, cfg):
    """Bounds on f4 from the pair distances d, by the documented properties of each step alone:
    the soft-min of n values lies in [min - ln(n) / beta, min]; softplus_w(x) in [max(x, 0),
    max(x, 0) + w ln 2]; the clearance rises with the soft-min; phi(c) = K / (c + delta)^2 falls."""
    delta, cap, beta = cfg.distance_floor, cfg.collision_range, cfg.softmin_beta
    low = high = 0.0
    for mine in robot.capsule_pairs:
        if not mine:
            continue
        m_hi = d[list(mine)].min()
        m_lo = m_hi - np.log(len(mine)) / beta
        c_lo = min(max(m_lo, 0.0), cap) - delta * np.log(2)
        c_hi = min(max(m_hi, 0.0) + delta * np.log(2), cap)
        low += cfg.collision_k / (c_hi + delta) ** 2
        high += cfg.collision_k / (c_lo + delta) ** 2
    return low, high


def test_collision_term_lies_in_its_envelope_of_coal_distances(problem, rng):
    """f4 of the stage at random configurations (some near contact, some penetrating) against bounds
    computed from coal's distances alone, and against the outer chain fed with them."""
    robot, cfg = problem.robot, problem.config
    data = robot.pin_model.createData()
    f4_of_d = _f4_of_pair_distances(robot, cfg)
    q_close = mirrored(ELBOWS_2CM)
    contact, penetrating = 0, 0
    for k in range(30):
        q = robot.random_q(rng) if k % 2 else q_close + rng.normal(scale=0.05 * (k // 2) / 15, size=robot.nq)
        d = coal_pair_distances(robot, q, data)
        f4 = float(np.asarray(problem.stage.terms(q, q, q, q, np.zeros(problem.n_target))).ravel()[3])
        low, high = _f4_envelope(d, robot, cfg)
        assert low * (1 - 1e-12) <= f4 <= high * (1 + 1e-12), (k, low, f4, high, d.min())
        assert f4 == pytest.approx(float(f4_of_d(d)), rel=1e-10)
        contact += d.min() < cfg.collision_range
        penetrating += d.min() < 0
    assert contact >= 10 and penetrating >= 1, (contact, penetrating)


def test_collision_gradient_matches_finite_differences_of_coal(problem, rng):
    """The gradient of w4 f4 in q, by CasADi's AD of the MX stage and by the fused stage's closed-form
    distance gradients, against central differences of f4 computed from coal's distances."""
    robot, cfg = problem.robot, problem.config
    data = robot.pin_model.createData()
    f4_of_d = _f4_of_pair_distances(robot, cfg)
    w = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    qs = ca.MX.sym("q", problem.nq)
    zero_target = np.zeros(problem.n_target)
    fused = problem.fused_stage()
    h, checked = 1e-6, 0
    for k in range(8):
        q = mirrored(ELBOWS_2CM) + rng.normal(scale=0.1, size=robot.nq)
        d = coal_pair_distances(robot, q, data)
        radii = np.array([robot.capsules[p.first].radius + robot.capsules[p.second].radius for p in robot.pairs])
        if d.min() > cfg.collision_range or np.any(d + radii < 1e-3):  # flat, or segments (nearly) meeting
            continue
        fd = np.array(
            [
                float(f4_of_d(coal_pair_distances(robot, q + h * e, data)))
                - float(f4_of_d(coal_pair_distances(robot, q - h * e, data)))
                for e in np.eye(robot.nq)
            ]
        ) / (2 * h)
        grad = ca.Function("g", [qs], [ca.gradient(problem.stage.cost(qs, q, q, q, zero_target, w), qs)])
        ad = np.asarray(grad(q)).ravel()
        closed_form = np.asarray(fused.evaluate(q, zero_target, w, np.sqrt(w))[1]).ravel()
        scale = np.abs(fd).max()
        assert scale > 1e-3, "the collision term pulls at this configuration"
        for name, g in (("AD", ad), ("fused", closed_form)):
            err = np.abs(g - fd).max() / scale
            assert err < 1e-7, (k, name, err)
        checked += 1
    assert checked >= 4, checked


def test_rotation_form_equals_quaternion_distance(rng):
    """(3 - tr(R_d^T R)) / 4 == ||R - R_d||_F^2 / 8 == 1 - (q_d . q)^2, the method's eq. 6."""
    worst = 0.0
    for _ in range(500):
        R = pin.Quaternion(*rng.normal(size=4)).normalized().matrix()
        Rd = pin.Quaternion(*rng.normal(size=4)).normalized().matrix()
        qa = pin.Quaternion(R).coeffs()
        qd = pin.Quaternion(Rd).coeffs()
        quat_form = 1 - float(qa @ qd) ** 2
        worst = max(worst, abs((3 - np.trace(Rd.T @ R)) / 4 - quat_form), abs(np.sum((R - Rd) ** 2) / 8 - quat_form))
    assert worst < 1e-12


def test_reported_pose_error_is_the_papers_value(problem, instance):
    from lac_casadi.nlp import Weights

    q, _, _, _, tp, tR, _, data = instance
    N = problem.horizon
    req = problem.request(q, q, np.broadcast_to(tp, (N, 2, 3)), np.broadcast_to(tR, (N, 2, 3, 3)))
    _, _, paper, metrics, _ = problem.evaluate(np.tile(q, (N, 1)), req, Weights())
    expected = 0.0
    for k, arm in enumerate(problem.robot.arms):
        M = data.oMf[problem.robot.frame_id(arm.flange_frame)]
        qd, qa = pin.Quaternion(tR[k]).coeffs(), pin.Quaternion(M.rotation).coeffs()
        expected += np.linalg.norm(tp[k] - M.translation) + 1 - float(qd @ qa) ** 2
    assert paper["pose"] == pytest.approx(N * expected, rel=1e-10)
    assert metrics.position_error[0, 1] == pytest.approx(np.linalg.norm([0.01, -0.04, 0.005]), rel=1e-6)


# --- manipulability surrogate --------------------------------------------------


def _surrogate_and_mu(problem, n, rng, damping=1e-12):
    robot = problem.robot
    J_fun = problem.sym.jacobian("left")
    Jsym = ca.SX.sym("J", 6, 7)
    kappa = ca.Function("k", [Jsym], [manipulability_surrogate(Jsym, damping)])
    out = []
    for _ in range(n):
        q = robot.random_q(rng)
        J = np.asarray(J_fun(q))
        s = np.linalg.svd(J, compute_uv=False)
        out.append((float(kappa(J)), s[-1] / s[0], q))
    return out


def test_surrogate_bounds_the_exact_cost(problem, rng):
    """1/mu^2 <= kappa_F^2 <= 36/mu^2 for every configuration."""
    for kappa, mu, _ in _surrogate_and_mu(problem, 300, rng):
        assert 1 / mu**2 * (1 - 1e-9) <= kappa <= 36 / mu**2 * (1 + 1e-9)


def test_surrogate_and_exact_cost_move_together(problem, rng):
    """Rank correlation of the surrogate with 1/mu^2 over random configurations."""
    vals = _surrogate_and_mu(problem, 300, rng)
    a = np.argsort(np.argsort([v[0] for v in vals]))
    b = np.argsort(np.argsort([1 / v[1] ** 2 for v in vals]))
    rho = np.corrcoef(a, b)[0, 1]
    print(f"Spearman rank correlation surrogate vs 1/mu^2: {rho:.3f}")
    assert rho > 0.9


def test_lowering_the_surrogate_raises_mu(problem, rng):
    """A small step down the surrogate's gradient raises the exact mu (numpy SVD)."""
    sym = problem.sym
    arm = problem.robot.arms[0]
    kappa = manipulability_surrogate(sym.frame_jacobian_expr(arm.flange_frame, arm.joints), 1e-12)
    grad = ca.Function("g", [sym.q], [ca.gradient(kappa, sym.q)])
    J_fun = sym.jacobian("left")

    def mu(q):
        s = np.linalg.svd(np.asarray(J_fun(q)), compute_uv=False)
        return s[-1] / s[0]

    raised, n = 0, 200
    for _ in range(n):
        q = problem.robot.random_q(rng, margin=0.05)
        g = np.asarray(grad(q)).ravel()
        step = -1e-3 * g / np.linalg.norm(g)
        raised += mu(q + step) > mu(q)
    print(f"surrogate descent raised mu in {raised}/{n} configurations")
    assert raised >= 0.95 * n


# --- collision cost ---------------------------------------------------------------


def test_soft_min_bound(rng):
    x = ca.SX.sym("x", 8)
    for beta in (50.0, 200.0):
        f = ca.Function("s", [x], [soft_min(x, beta)])
        for _ in range(200):
            d = rng.uniform(-0.2, 1.0, 8)
            s = float(f(d))
            assert d.min() - np.log(8) / beta - 1e-12 <= s <= d.min() + 1e-12


def _f4_of_min_distance(config, n_other=15):
    """f4 and its derivative as a function of one capsule's min distance m, the others far apart."""
    m = ca.SX.sym("m")
    c = ca.vertcat(
        smooth_clearance(m, config.distance_floor, config.collision_range), *[config.collision_range] * n_other
    )
    f4 = collision_outer(c, config)[0]
    return ca.Function("f4", [m], [f4, ca.gradient(f4, m)])


def test_penetration_gives_a_large_finite_cost():
    cfg = ProblemConfig()
    f = _f4_of_min_distance(cfg, n_other=0)
    values, grads = zip(*[(float(v), float(g)) for v, g in (f(m) for m in np.linspace(-0.5, 0.3, 161))])
    values, grads = np.array(values), np.array(grads)
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(grads))
    assert np.all(np.diff(values) <= 1e-12), "deeper penetration must never cost less"
    far, contact, deep = float(f(0.3)[0]), float(f(0.0)[0]), float(f(-0.5)[0])
    assert contact > 300 * far and deep >= contact
    assert deep <= cfg.collision_k / cfg.distance_floor**2 * (1 + 1e-9)  # bounded by K / delta^2


def test_paper_form_cannot_repel_a_single_close_pair():
    """Why the default is per-capsule: eq. 10 as printed loses its gradient at contact."""
    paper = _f4_of_min_distance(ProblemConfig(collision_form="paper"))
    ours = _f4_of_min_distance(ProblemConfig())
    for m in (0.0, 0.005):
        assert abs(float(paper(m)[1])) < 0.1 * abs(float(paper(0.1)[1]))  # weakest where it matters
        assert abs(float(ours(m)[1])) > 10 * abs(float(ours(0.1)[1]))


def test_far_capsules_exert_no_pull(problem):
    """Beyond collision_range the clearances saturate: f4 is flat, so it does not bias the nullspace."""
    cfg = problem.config
    f = _f4_of_min_distance(cfg)
    assert abs(float(f(cfg.collision_range + 0.1)[1])) < 1e-6 * abs(float(f(0.02)[1]))


def test_config_validation():
    from lac_casadi import LacError
    from lac_casadi.nlp import SolverOptions, Weights

    with pytest.raises(LacError, match="epsilon = 0.*> 0"):
        ProblemConfig(epsilon=0.0)
    with pytest.raises(LacError, match="epsilon = -0.1"):
        ProblemConfig(epsilon=-0.1)
    with pytest.raises(LacError, match="horizon = 0"):
        ProblemConfig(horizon=0)
    with pytest.raises(LacError, match="Weights.collision = -1.0.*>= 0"):
        Weights(collision=-1.0)
    with pytest.raises(LacError, match="Weights.pose = nan"):
        Weights(pose=float("nan"))
    with pytest.raises(LacError, match="collision_form"):
        ProblemConfig(collision_form="sum")
    with pytest.raises(LacError, match="hessian"):
        SolverOptions(hessian="bfgs")


def test_old_objectives_path_reexports_terms_and_stages():
    """``lac_casadi.nlp.objectives`` (the module before the split) keeps every name, as the same object."""
    from lac_casadi.nlp import objectives, stages, terms

    for name in objectives.__all__:
        here = getattr(objectives, name)
        home = getattr(terms, name, getattr(stages, name, None))
        if home is not None:
            assert here is home, name
    assert objectives.build_stage is stages.build_stage and objectives.TERM_NAMES is terms.TERM_NAMES
