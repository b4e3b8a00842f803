"""Collision capsules of a robot spec: explicit ones placed, the others fitted to the links' geometry.

Capsule fitting (:func:`fit_capsule`): the axis is the principal axis (PCA)
of the link's collision points, the radius the largest distance of a point
(or primitive sphere) to that axis, and the endpoints are then trimmed to the
shortest segment that still encloses every point. Meshes give their
vertices; boxes their corners; cylinders the corners of a circumscribed
64-gon prism; spheres and capsules are treated exactly. The fit is reported
with the volume ratio of capsule to the points' convex hull.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull, QhullError

from ..errors import InputError, SpecError, closest_names
from .arms import Capsule

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .spec import RobotSpec

__all__ = [
    "CapsuleFit",
    "LinkPoints",
    "capsule_volume",
    "fit_capsule",
    "hull_volume",
    "link_collision_points",
    "spec_capsules",
]

# Per link: (points (n, 3), sphere centres (m, 3), sphere radii (m,), convex-hull samples (k, 3)), link frame [m].
LinkPoints = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class CapsuleFit:
    """How one link's capsule came about."""

    link: str
    status: str  # "fitted", "explicit", "no geometry", "skipped", "too small"
    volume_ratio: float = float("nan")  # capsule volume / convex-hull volume of the collision points
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)  # in the link frame
    sphere_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    sphere_radii: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


# --- fitting ---------------------------------------------------------------------------------------


def fit_capsule(
    points: ArrayLike, sphere_centres: ArrayLike | None = None, sphere_radii: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """The tight capsule around points and spheres: PCA axis, largest radius, trimmed ends.

    Args:
        points: (n, 3) points that must lie inside [m].
        sphere_centres: (m, 3) centres of spheres that must lie inside [m].
        sphere_radii: (m,) their radii [m].

    Returns:
        ``(a, b, radius)``; ``a == b`` for a sphere.

    Raises:
        InputError: for no points and no spheres.
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    C = np.zeros((0, 3)) if sphere_centres is None else np.asarray(sphere_centres, dtype=float).reshape(-1, 3)
    rho = np.concatenate([np.zeros(len(P)), np.zeros(0) if sphere_radii is None else np.asarray(sphere_radii, float)])
    X = np.vstack([P, C])
    if len(X) == 0:
        raise InputError("fit_capsule needs at least one point or sphere")
    c = X.mean(axis=0)
    axis = np.array([0.0, 0.0, 1.0])
    if len(X) > 1:
        w, V = np.linalg.eigh((X - c).T @ (X - c))
        if w[-1] > 1e-18:
            axis = V[:, -1]
    s = (X - c) @ axis
    d = np.linalg.norm((X - c) - np.outer(s, axis), axis=1)
    r = float(np.max(d + rho)) * (1 + 1e-12) + 1e-12
    h = np.sqrt(np.maximum((r - rho) ** 2 - d**2, 0.0))
    lo, hi = float(np.min(s + h)), float(np.max(s - h))
    if lo > hi:
        lo = hi = 0.5 * (lo + hi)
    return c + lo * axis, c + hi * axis, r


def capsule_volume(a: ArrayLike, b: ArrayLike, r: float) -> float:
    """Volume [m^3] of the capsule of segment ``a``-``b`` and radius ``r``."""
    return math.pi * r * r * float(np.linalg.norm(np.subtract(b, a))) + 4.0 / 3.0 * math.pi * r**3


def hull_volume(points: np.ndarray) -> float:
    """Volume [m^3] of the convex hull of ``points``; NaN when they span no volume."""
    try:
        return float(ConvexHull(points).volume) if len(points) >= 4 else float("nan")
    except (QhullError, ValueError):
        return float("nan")


def _sphere_samples(c: np.ndarray, r: float, n: int = 64) -> np.ndarray:
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    th = np.pi * (1 + 5**0.5) * k
    return c + r * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def _primitive_points(geom: Any) -> LinkPoints:
    """(points, sphere centres, sphere radii, hull sample points) of a coal geometry in its own frame."""
    name = type(geom).__name__
    none = np.zeros((0, 3))
    if name == "Box":
        hx, hy, hz = np.asarray(geom.halfSide, dtype=float)
        pts = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
        return pts, none, np.zeros(0), pts
    if name == "Cylinder":
        n, r, hl = 64, float(geom.radius), float(geom.halfLength)
        ang = 2 * np.pi * np.arange(n) / n
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1) * (r / math.cos(math.pi / n))  # circumscribed polygon
        pts = np.vstack([np.column_stack([ring, np.full(n, z)]) for z in (-hl, hl)])
        return pts, none, np.zeros(0), pts
    if name == "Sphere":
        r = float(geom.radius)
        return none, np.zeros((1, 3)), np.array([r]), _sphere_samples(np.zeros(3), r)
    if name == "Capsule":
        r, hl = float(geom.radius), float(geom.halfLength)
        cs = np.array([[0, 0, -hl], [0, 0, hl]], dtype=float)
        return none, cs, np.array([r, r]), np.vstack([_sphere_samples(c, r) for c in cs])
    if hasattr(geom, "vertices"):
        pts = np.asarray(geom.vertices(), dtype=float).reshape(-1, 3)
        return pts, none, np.zeros(0), pts
    raise SpecError(f"collision geometry of type {name} cannot be fitted; give an explicit capsule")


def link_collision_points(
    pin_model: pin.Model, geom_model: pin.GeometryModel, links: Collection[str] | None = None
) -> dict[str, LinkPoints]:
    """Per frame name: (points, sphere centres, sphere radii, hull samples) in that frame, from every geometry on it.

    Args:
        pin_model: The model the geometry is attached to.
        geom_model: Its collision geometry.
        links: Only these frames (default: all).
    """
    out: dict = {}
    for go in geom_model.geometryObjects:
        frame = pin_model.frames[go.parentFrame]
        if links is not None and frame.name not in links:
            continue
        T = frame.placement.inverse() * go.placement  # geometry -> link frame
        R, p = T.rotation, T.translation
        pts, cs, rs, hull = _primitive_points(go.geometry)
        entry = out.setdefault(frame.name, [[], [], [], []])
        entry[0].append(pts @ R.T + p)
        entry[1].append(cs @ R.T + p)
        entry[2].append(rs)
        entry[3].append(hull @ R.T + p)
    return {k: tuple(np.concatenate(v[i]) for i in range(4)) for k, v in out.items()}


# --- the capsules of a spec ------------------------------------------------------------------------


def _skipped(spec: RobotSpec, candidates: dict[str, int]) -> set[str]:
    """The model's names of the links ``[capsules] skip`` lists."""
    skip: set[str] = set()
    for link in spec.skip_links:
        names = {link} | ({f"{a.name}_{link}" for a in spec.arms} if spec.mounted else set())
        if not names & set(candidates):
            raise SpecError(
                f"{spec.path}: [capsules] skip names '{link}', not a link moved by an arm; "
                + closest_names(link, sorted(candidates))
            )
        skip |= names
    return skip


def _place_explicit(
    spec: RobotSpec, pin_model: pin.Model, candidates: dict[str, int], per_arm: list[list[Capsule]]
) -> tuple[list[CapsuleFit], set[str]]:
    """Add the explicit capsules to their arms: (their report entries, the links they are on)."""
    report, explicit_links = [], set()
    arm_index = {a.name: k for k, a in enumerate(spec.arms)}
    for cap, arm_name in zip(spec.explicit, spec.explicit_arms):
        if spec.mounted:  # the same capsule on every instance of the model
            placed = [(f"{a.name}_{cap.link}", k, f"{a.name}_{cap.name}") for k, a in enumerate(spec.arms)]
        else:
            k = arm_index[arm_name] if arm_name is not None else candidates.get(cap.link)
            if k is None:
                raise SpecError(
                    f"{spec.path}: explicit capsule '{cap.name}' is on '{cap.link}', which no arm moves; "
                    'say which arm it belongs to with arm = "<name>"'
                )
            placed = [(cap.link, k, cap.name)]
        for link, k, name in placed:
            if not pin_model.existFrame(link):
                raise SpecError(
                    f"{spec.path}: explicit capsule '{cap.name}' is on unknown link '{cap.link}'; "
                    + closest_names(link, [f.name for f in pin_model.frames])
                )
            per_arm[k].append(Capsule(name, link, cap.a, cap.b, cap.radius))
            if link not in explicit_links:
                report.append(CapsuleFit(link, "explicit"))
            explicit_links.add(link)
    return report, explicit_links


def _fit_link(
    link: str, points: dict[str, LinkPoints], skip: set[str], min_radius: float
) -> tuple[CapsuleFit, Capsule | None]:
    """The fit of one candidate link, and its capsule (None: skipped, no geometry or too small)."""
    if link in skip:
        return CapsuleFit(link, "skipped"), None
    if link not in points or not sum(len(x) for x in points[link][:2]):
        return CapsuleFit(link, "no geometry"), None
    pts, cs, rs, hull = points[link]
    a, b, r = fit_capsule(pts, cs, rs)
    fit = CapsuleFit(link, "fitted", points=pts, sphere_centres=cs, sphere_radii=rs)
    fit.volume_ratio = capsule_volume(a, b, r) / hull_volume(hull)
    if r < min_radius:
        fit.status = "too small"
        return fit, None
    return fit, Capsule(link, link, tuple(map(float, a)), tuple(map(float, b)), float(r))


def spec_capsules(
    spec: RobotSpec, pin_model: pin.Model, geom_model: pin.GeometryModel, candidates: dict[str, int]
) -> tuple[list[list[Capsule]], list[CapsuleFit]]:
    """Every arm's capsules: the spec's explicit ones, then (mode ``auto``) one fitted per other moving link.

    Args:
        spec: The parsed robot spec.
        pin_model: The loaded model.
        geom_model: Its collision geometry.
        candidates: Link name -> index of the arm that moves it.

    Returns:
        (capsules per arm, a :class:`CapsuleFit` per candidate link that was considered).
    """
    skip = _skipped(spec, candidates)
    points = link_collision_points(pin_model, geom_model, set(candidates) - skip)
    per_arm: list[list[Capsule]] = [[] for _ in spec.arms]
    report, explicit_links = _place_explicit(spec, pin_model, candidates, per_arm)
    if spec.capsule_mode != "auto":
        return per_arm, report
    for link, arm in candidates.items():
        if link in explicit_links:
            continue
        fit, capsule = _fit_link(link, points, skip, spec.min_radius)
        report.append(fit)
        if capsule is not None:
            per_arm[arm].append(capsule)
    return per_arm, report
