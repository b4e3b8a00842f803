"""The stage functions of one horizon step, assembled from the terms of :mod:`~lac_casadi.nlp.terms`.

Two assemblies of the same five terms:

* :func:`build_stage`: MX stage functions composed from small SX pieces (cost,
  Gauss-Newton and exact Hessians, the unweighted terms), for the in-process
  solvers and the horizon formulations.
* :func:`build_fused_stage`: one SX graph per stage with the cost, its gradient
  and the Gauss-Newton Hessian from one forward pass, for the generated
  Gauss-Newton solver.

The fused stage is tested against the MX stage and CasADi's automatic derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..symbolic.kinematics import SymbolicModel
from ..symbolic.linalg import capsule_distance_expr
from .config import ProblemConfig
from .terms import (
    TARGET_PER_ARM,
    TERM_NAMES,
    capsule_clearances,
    collision_gn_rows,
    collision_outer,
    flange_pose_stack,
    jerk_residual,
    joint_limit_residual,
    manipulability_gn_rows,
    manipulability_stack,
    pose_jacobian,
    pose_residual,
    pose_scale,
)

# TARGET_PER_ARM and TERM_NAMES are re-exported: the stage's inputs and outputs are laid out by them.
# [m] the pose curvature (FusedStage.pose_curvature) covers an arm whose pose error, as
# ||p - p_d||^2 + pose_length ||R - R_d||_F^2 / 8, is above this squared (an orientation error
# alone: a rotation above 2 gate / sqrt(pose_length), 0.01 rad at the default pose_length)
POSE_CURVATURE_GATE = 5e-4

__all__ = [
    "POSE_CURVATURE_GATE",
    "TARGET_PER_ARM",
    "TERM_NAMES",
    "FusedStage",
    "StageFunctions",
    "build_fused_stage",
    "build_stage",
]


@dataclass(frozen=True)
class StageFunctions:
    """The SX stage functions of one horizon step.

    The inputs shared by all: ``q`` (this step), ``q1, q2, q3`` (1, 2 and 3 steps
    earlier), ``target`` (each arm's desired flange position and column-major
    rotation matrix, stacked).

    Attributes:
        cost: ``lac_stage_cost(q, q1, q2, q3, target, w) -> J``, the stage cost
            sum_i w_i f_i (the five weights ``w``).
        hessian: ``lac_stage_gn_hessian(q, target, sqrt_w) -> H``, the 14 x 14
            (generalised) Gauss-Newton Hessian 2 G^T G of every term but the
            jerk, which is linear in q and enters the horizon as a constant
            banded matrix. G stacks the residual Jacobians of f1 and f3, and
            the generalised Gauss-Newton rows of f2 (kappa = 1/u^2 of the
            mu-like u = kappa^(-1/2)) and f4 (the clearance Jacobian scaled by
            sqrt(w4 phi''/2)). ``sqrt_w``
            holds the square roots of the weights: sqrt() of a parameter inside
            the graph would give 0 * inf = NaN in mapped derivatives whenever a
            weight is exactly 0.
        exact_hessian: ``lac_stage_exact_hessian(q, target, w) -> H``, the exact
            14 x 14 Hessian of the same terms (every term but the jerk depends
            on this step's q alone).
        terms: ``lac_stage_terms(q, q1, q2, q3, target) -> f``, the five
            unweighted optimised terms (the stage cost is w . f).
        gn_rows: Rows of G per term (the jerk's are the third-difference rows).
    """

    cost: ca.Function
    hessian: ca.Function
    exact_hessian: ca.Function
    terms: ca.Function
    gn_rows: dict[str, int]


@dataclass(frozen=True)
class _Pieces:
    """The SX functions the MX stage is composed of, each with the Jacobian its Gauss-Newton rows need."""

    flange: ca.Function
    flange_jac: ca.Function
    kappa: ca.Function
    kappa_jac: ca.Function
    ends: ca.Function
    ends_jac: ca.Function
    pair_grad: ca.Function
    collision: ca.Function
    collision_gn: ca.Function


def _sx_pieces(sym: SymbolicModel, config: ProblemConfig) -> _Pieces:
    """The small SX functions of the MX stage (flange poses, manipulability, capsules, collision)."""
    qs = sym.q
    flange = flange_pose_stack(sym)
    kappa = manipulability_stack(sym, config.jacobian_damping)
    A_s, B_s = sym.capsule_endpoints(qs)
    ends = ca.vertcat(ca.vec(A_s), ca.vec(B_s))
    pd = sym.capsule_distance
    pd_args = pd.sx_in()
    pd_out = pd(*pd_args)
    ds = ca.SX.sym("d", len(sym.robot.pairs))
    clear = capsule_clearances(ds, sym.robot.capsule_pairs, config)
    if clear:
        f4s, inner_s, _, phi2_s = collision_outer(ca.vertcat(*clear), config)
    else:
        f4s, inner_s, phi2_s = ca.SX(0), ca.SX(0, 1), ca.SX(0, 1)
    return _Pieces(
        flange=ca.Function("lac_flange_poses", [qs], [flange], ["q"], ["x"]),
        flange_jac=ca.Function("lac_flange_poses_jac", [qs], [ca.jacobian(flange, qs)], ["q"], ["J"]),
        kappa=ca.Function("lac_manipulability", [qs], [kappa], ["q"], ["kappa"]),
        kappa_jac=ca.Function("lac_manipulability_jac", [qs], [ca.jacobian(kappa, qs)], ["q"], ["J"]),
        ends=ca.Function("lac_capsule_ends", [qs], [A_s, B_s], ["q"], ["A", "B"]),
        ends_jac=ca.Function("lac_capsule_ends_jac", [qs], [ca.jacobian(ends, qs)], ["q"], ["J"]),
        pair_grad=ca.Function(
            "lac_pair_distance_grad",
            pd_args,
            [ca.gradient(pd_out, a) for a in (pd_args[0], pd_args[1], pd_args[3], pd_args[4])],
            pd.name_in(),
            ["g_a1", "g_b1", "g_a2", "g_b2"],
        ),
        collision=ca.Function("lac_collision", [ds], [f4s], ["d"], ["f4"]),
        collision_gn=ca.Function("lac_collision_gn", [ds], [phi2_s, ca.jacobian(inner_s, ds)], ["d"], ["phi2", "J"]),
    )


def _mx_pair_distances(pieces: _Pieces, sym: SymbolicModel, q: ca.MX) -> tuple[ca.MX, ca.MX]:
    """The inter-arm pair distances ``d`` (one row) and their Jacobian ``dd_dq``, in MX.

    One capsule-pair distance is mapped over the pairs; its endpoint gradients are
    chained through the endpoint Jacobian.
    """
    robot = sym.robot
    pairs = robot.pairs
    n_p = len(pairs)
    A, B = pieces.ends(q)
    i1 = [p.first for p in pairs]
    i2 = [p.second for p in pairs]
    r1 = ca.DM([[robot.capsules[i].radius for i in i1]])
    r2 = ca.DM([[robot.capsules[i].radius for i in i2]])
    pair_args = (A[:, i1], B[:, i1], r1, A[:, i2], B[:, i2], r2)
    d = sym.capsule_distance.map(n_p)(*pair_args).T
    g_a1, g_b1, g_a2, g_b2 = pieces.pair_grad.map(n_p)(*pair_args)
    J_ends = pieces.ends_jac(q)
    # Rows of J_ends for endpoint a (b) of capsule i are 3i..3i+2 (3K + 3i..).
    K = len(robot.capsules)
    sum3 = ca.sparsify(ca.DM(np.kron(np.eye(n_p), np.ones((1, 3)))))  # sums each pair's 3 rows
    dd_dq = 0
    for g, offset, idx in ((g_a1, 0, i1), (g_b1, 3 * K, i1), (g_a2, 0, i2), (g_b2, 3 * K, i2)):
        rows_sel = [offset + 3 * i + j for i in idx for j in range(3)]
        dd_dq = dd_dq + ca.mtimes(sum3, ca.vec(g) * J_ends[rows_sel, :])
    return d, dd_dq


def build_stage(sym: SymbolicModel, config: ProblemConfig) -> StageFunctions:
    """Build the stage functions for a robot's symbolic model and a problem configuration.

    The stage is composed in MX from small SX functions (flange poses,
    manipulability, capsule endpoints, one capsule-pair distance mapped over
    the pairs, clearances from distances). Their derivatives are small
    functions too, so the generated C stays compact and compiles quickly;
    inlining everything into one SX graph gives single C functions of tens of
    thousands of lines, which gcc -O3 takes minutes over.
    """
    robot = sym.robot
    nq, n_arms = robot.nq, len(robot.arms)
    pieces = _sx_pieces(sym, config)
    q = ca.MX.sym("q", nq)
    q1, q2, q3 = (ca.MX.sym(n, nq) for n in ("q1", "q2", "q3"))
    target = ca.MX.sym("target", TARGET_PER_ARM * n_arms)
    w = ca.MX.sym("w", 5)
    sw = ca.MX.sym("sqrt_w", 5)

    scale = pose_scale(n_arms, config.pose_length)
    kappa = pieces.kappa(q)
    band = joint_limit_residual(q, robot.lower, robot.upper, config.epsilon)
    rows = {
        "pose": sw[0] * pose_jacobian(pieces.flange_jac(q), scale),
        "manipulability": sw[1] * manipulability_gn_rows(kappa, pieces.kappa_jac(q)),
        "joint_limits": sw[2] * ca.jacobian(band, q),
    }
    f4 = ca.MX(0)
    if robot.pairs:
        d, dd_dq = _mx_pair_distances(pieces, sym, q)
        f4 = pieces.collision(d)
        phi2, J_inner = pieces.collision_gn(d)
        rows["collision"] = collision_gn_rows(phi2, ca.mtimes(J_inner, dd_dq), sw[3])
    f = ca.vertcat(
        ca.sumsqr(pose_residual(pieces.flange(q), target, scale)),
        ca.sum1(kappa),
        ca.sumsqr(band),
        f4,
        ca.sumsqr(jerk_residual(q, q1, q2, q3, config.dt)),
    )
    G = ca.vertcat(*rows.values())
    H = 2 * ca.mtimes(G.T, G)
    names = ["q", "q1", "q2", "q3", "target"]
    gn_rows = {k: int(v.shape[0]) for k, v in rows.items()}
    gn_rows["jerk"] = nq
    return StageFunctions(
        cost=ca.Function("lac_stage_cost", [q, q1, q2, q3, target, w], [ca.dot(w, f)], names + ["w"], ["J"]),
        hessian=ca.Function("lac_stage_gn_hessian", [q, target, sw], [H], ["q", "target", "sqrt_w"], ["H"]),
        exact_hessian=ca.Function(
            "lac_stage_exact_hessian",
            [q, target, w],
            [ca.hessian(ca.dot(w[:4], f[:4]), q)[0]],
            ["q", "target", "w"],
            ["H"],
        ),
        terms=ca.Function("lac_stage_terms", [q, q1, q2, q3, target], [f], names, ["f"]),
        gn_rows=gn_rows,
    )


@dataclass(frozen=True)
class FusedStage:
    """One-pass SX stage functions for the generated Gauss-Newton solver (every term but the jerk).

    Attributes:
        evaluate: ``lac_stage_eval(q, target, w, sqrt_w) -> (f, g, H)``: the stage
            cost sum_{i<5} w_i f_i, its gradient (nq) and the lower triangle of
            its generalised Gauss-Newton Hessian (the same matrix as
            :attr:`StageFunctions.hessian`), from one forward pass.
        value: ``lac_stage_value(q, target, w) -> f``, the cost alone (line search).
        pose_curvature: ``lac_stage_pose_curvature(q, target, w) -> S``: the lower
            triangle of the pose term's second-order part, the exact Hessian of
            w_1 f_1 less its Gauss-Newton block 2 w_1 J_1' J_1, i.e.
            2 w_1 sum_i r_i d^2 r_i / dq^2 over the pose residuals r (indefinite in
            general; large where a target is out of reach), of the arms whose pose error
            is above :data:`POSE_CURVATURE_GATE` (the others' parts are left out: where a
            flange tracks, the other terms' second-order parts cancel its part along the
            self-motion).
    """

    evaluate: ca.Function
    value: ca.Function
    pose_curvature: ca.Function


def _sx_pair_distances(sym: SymbolicModel) -> tuple[ca.SX, ca.SX]:
    """The inter-arm pair distances ``d`` and their Jacobian ``dd_dq`` (closed form), as SX in ``sym.q``."""
    robot = sym.robot
    q = sym.q
    A, B = sym.capsule_endpoints(q)
    J_A = [ca.jacobian(A[:, i], q) for i in range(A.shape[1])]
    J_B = [ca.jacobian(B[:, i], q) for i in range(B.shape[1])]
    # squared segment lengths are constants of the rigid capsules
    length_sq = [float(np.sum((np.array(c.b) - np.array(c.a)) ** 2)) for c in robot.capsules]
    d_list, grad_list = [], []
    for pair in robot.pairs:
        i, j = pair.first, pair.second
        d, n, s, t = capsule_distance_expr(
            A[:, i],
            B[:, i],
            robot.capsules[i].radius,
            A[:, j],
            B[:, j],
            robot.capsules[j].radius,
            (length_sq[i], length_sq[j]),
        )
        d_list.append(d)
        grad_list.append(
            (1 - s) * ca.mtimes(n.T, J_A[i])
            + s * ca.mtimes(n.T, J_B[i])
            - (1 - t) * ca.mtimes(n.T, J_A[j])
            - t * ca.mtimes(n.T, J_B[j])
        )
    return ca.vertcat(*d_list), ca.vertcat(*grad_list)


def _sx_collision(sym: SymbolicModel, config: ProblemConfig) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """f4, phi', phi'' and the inner functions' Jacobian in q, as SX in ``sym.q`` (the robot has pairs)."""
    robot = sym.robot
    d, dd_dq = _sx_pair_distances(sym)
    ds = ca.SX.sym("d", len(robot.pairs))
    clear = capsule_clearances(ds, robot.capsule_pairs, config)
    f4s, inner_s, phi1_s, phi2_s = collision_outer(ca.vertcat(*clear), config)
    outer = ca.Function("lac_collision_outer", [ds], [f4s, phi1_s, phi2_s, ca.jacobian(inner_s, ds)])
    f4, phi1, phi2, J_inner = outer(d)
    # the inner functions' Jacobian in q serves both the gradient (J' phi') and the GN rows
    return f4, phi1, phi2, ca.mtimes(J_inner, dd_dq)


def build_fused_stage(sym: SymbolicModel, config: ProblemConfig) -> FusedStage:
    """The stage cost, gradient and Gauss-Newton Hessian as one SX graph per stage.

    Derivatives are formed from forward Jacobians of the small inner maps
    (flange poses, the manipulability surrogate, capsule endpoints), never by
    reverse sweeps through the whole stage. The capsule distances use their
    closed-form gradient (:func:`~lac_casadi.symbolic.linalg.capsule_distance_expr`),
    chained through the endpoint Jacobians. This is what keeps the stage a few
    tens of thousands of operations instead of the hundred thousand that
    differentiating through the clamped closest-point algorithm costs.
    """
    robot = sym.robot
    n_arms = len(robot.arms)
    q = sym.q
    target = ca.SX.sym("target", TARGET_PER_ARM * n_arms)
    w = ca.SX.sym("w", 5)
    sw = ca.SX.sym("sqrt_w", 5)

    flange = flange_pose_stack(sym)
    scale = pose_scale(n_arms, config.pose_length)
    r1 = pose_residual(flange, target, scale)
    J1 = pose_jacobian(ca.jacobian(flange, q), scale)
    kappa = manipulability_stack(sym, config.jacobian_damping)
    Jk = ca.jacobian(kappa, q)
    band = joint_limit_residual(q, robot.lower, robot.upper, config.epsilon)
    J3 = ca.jacobian(band, q)

    rows = [sw[0] * J1, sw[1] * manipulability_gn_rows(kappa, Jk), sw[2] * J3]
    f = w[0] * ca.sumsqr(r1) + w[1] * ca.sum1(kappa) + w[2] * ca.sumsqr(band)
    g = w[0] * (2 * ca.mtimes(J1.T, r1)) + w[1] * ca.sum1(Jk).T + w[2] * (2 * ca.mtimes(J3.T, band))
    value = f
    if robot.pairs:
        f4, phi1, phi2, J_in_q = _sx_collision(sym, config)
        f = f + w[3] * f4
        g = g + w[3] * ca.mtimes(J_in_q.T, phi1)
        rows.append(collision_gn_rows(phi2, J_in_q, sw[3]))
        value = value + w[3] * f4  # the value function keeps only what f4 needs: the distances
    G = ca.vertcat(*rows)
    H = ca.densify(ca.tril(2 * ca.mtimes(G.T, G)))  # dense column-major, upper part zero
    # common subexpressions shared by the terms (rotations, endpoint Jacobians) are merged: ~17 % fewer operations
    evaluate = ca.Function(
        "lac_stage_eval", [q, target, w, sw], ca.cse([f, g, H]), ["q", "target", "w", "sqrt_w"], ["f", "g", "H"]
    )
    value_fn = ca.Function("lac_stage_value", [q, target, w], ca.cse([value]), ["q", "target", "w"], ["f"])
    # r_i d^2 r_i = c_i d^2 x_i with c = 2 w_1 scale * r1 (r1 = scale * (x - x_d)), held constant
    # while the flange stack x is differentiated twice: a Hessian of c'x, not of the cost
    # arm by arm, and only where the arm's pose error is above POSE_CURVATURE_GATE
    c = ca.SX.sym("c", flange.shape[0])
    weighted_flange = ca.Function("lac_weighted_flange_hessian", [q, c], [ca.hessian(ca.dot(c, flange), q)[0]])
    coeff = 2 * w[0] * ca.DM(scale) * r1
    gate = POSE_CURVATURE_GATE**2 / config.pose_length
    S = 0
    for a in range(n_arms):
        rows = slice(a * TARGET_PER_ARM, (a + 1) * TARGET_PER_ARM)
        c_a = ca.vertcat(*[coeff[i] if rows.start <= i < rows.stop else 0 for i in range(flange.shape[0])])
        S = S + ca.if_else(ca.sumsqr(r1[rows]) > gate, weighted_flange(q, c_a), 0)
    S = ca.densify(ca.tril(S))
    curvature = ca.Function("lac_stage_pose_curvature", [q, target, w], ca.cse([S]), ["q", "target", "w"], ["S"])
    return FusedStage(evaluate, value_fn, curvature)
