"""Any dual-arm robot from a spec file: model loading, capsule fitting, and a MuJoCo scene built from the model.

A robot spec (``specs/*.toml``) names a model file (URDF or MJCF, a path
relative to the spec or a ``package://`` URI resolved against
example-robot-data and the spec's ``package_dirs``), each arm's joints, base
and flange frames, the collision capsules (explicit, or ``auto``: fitted from
the links' collision geometry), excluded pairs, the joint dynamics the URDF
cannot carry (armature, damping), the home configuration and default
controller gains. Two single-arm models placed side by side are one model
file with a ``mount`` per arm: the file is instantiated once per arm, its
names prefixed with ``<arm>_``.

Capsule fitting (:func:`fit_capsule`): the axis is the principal axis (PCA)
of the link's collision points, the radius the largest distance of a point
(or primitive sphere) to that axis, and the endpoints are then trimmed to the
shortest segment that still encloses every point. Meshes give their
vertices; boxes their corners; cylinders the corners of a circumscribed
64-gon prism; spheres and capsules are treated exactly. The fit is reported
with the volume ratio of capsule to the points' convex hull.

The MuJoCo scene (:func:`mjcf_from_model`) is built from the Pinocchio
model: one body per arm joint, the inertias of everything rigidly attached
to it (links fixed to it, and joints that belong to no arm, held at their
reference value) merged into it, the fitted capsules as its only collision
geometry, a site at each flange and a motor per arm joint. Meshes are not
needed by the simulation, so a mesh format MuJoCo cannot read does not
matter.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import LacError, closest_names
from .spec import ArmSpec, Capsule, matrix_to_quat

__all__ = [
    "CapsuleFit",
    "RobotSpec",
    "fit_capsule",
    "is_robot_spec",
    "load_robot_spec",
    "mjcf_from_model",
    "read_robot_spec",
]

SPEC_KEYS = {"robot", "arms", "capsules", "collision", "dynamics", "home", "gains", "reference"}


@dataclass(frozen=True)
class ArmEntry:
    name: str
    joints: tuple[str, ...]
    base_frame: str
    flange_frame: str
    mount: tuple[tuple[float, ...], tuple[float, ...]] | None  # (xyz, rpy) or None


@dataclass(frozen=True)
class RobotSpec:
    """A parsed robot spec file."""

    path: Path
    name: str
    model: Path
    package_dirs: tuple[Path, ...]
    arms: tuple[ArmEntry, ...]
    capsule_mode: str  # "auto" or "explicit"
    explicit: tuple[Capsule, ...]
    explicit_arms: tuple[str | None, ...]  # the arm each explicit capsule belongs to (None: found from its link)
    skip_links: tuple[str, ...]
    min_radius: float
    exclude: tuple[tuple[str, str], ...]
    armature: dict
    damping: dict
    effort: dict  # joint -> torque limit [N m] replacing the model file's (empty: keep them)
    home: dict  # arm name -> angles [rad]
    gains: dict
    reference: dict  # non-arm joint name -> value
    mjcf: Path | None = None  # an existing MuJoCo scene to simulate instead of a built one


@dataclass
class CapsuleFit:
    """How one link's capsule came about."""

    link: str
    status: str  # "fitted", "explicit", "no geometry", "skipped", "too small"
    volume_ratio: float = float("nan")  # capsule volume / convex-hull volume of the collision points
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)  # in the link frame
    sphere_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    sphere_radii: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


# --- spec parsing ----------------------------------------------------------------------------


def is_robot_spec(path: str | Path) -> bool:
    """True when ``path`` is a robot spec (it has a ``[robot]`` table with a ``model``), not a description."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return isinstance(data.get("robot"), dict) and "model" in data["robot"]


def example_robot_data_dir() -> Path | None:
    """The folder that holds ``example-robot-data/robots`` (for ``package://`` URIs), if installed."""
    import importlib.metadata as md

    try:
        share = Path(md.distribution("example-robot-data").locate_file("cmeel.prefix/share"))
    except md.PackageNotFoundError:
        return None
    return share if (share / "example-robot-data").is_dir() else None


def resolve_uri(uri: str, base: Path, package_dirs) -> Path:
    """A ``package://pkg/rest``, ``file://`` or relative path as an existing file path.

    Raises:
        LacError: naming the URI and the folders searched.
    """
    if uri.startswith("package://"):
        rest = uri[len("package://") :]
        dirs = [Path(d) for d in package_dirs]
        for d in dirs:
            if (d / rest).is_file():
                return (d / rest).resolve()
        raise LacError(
            f"cannot resolve {uri}: not found under the package folders "
            + (", ".join(map(str, dirs)) or "(none)")
            + "; add its folder to [robot] package_dirs"
        )
    if uri.startswith("file://"):
        uri = uri[len("file://") :]
    p = Path(uri)
    p = p if p.is_absolute() else (base / p)
    if not p.is_file():
        raise LacError(f"file not found: {p}")
    return p.resolve()


class _Table:
    def __init__(self, path: Path, table, where: str):
        self.path, self.where = path, where
        if not isinstance(table, dict):
            raise LacError(f"{path}: '{where}' must be a table")
        self.t = table

    def err(self, key, msg):
        return LacError(f"{self.path}: {self.where}.{key}: {msg}")

    def get(self, key, default=...):
        if key not in self.t:
            if default is ...:
                raise LacError(f"{self.path}: {self.where} needs '{key}'")
            return default
        return self.t[key]

    def string(self, key, default=...):
        v = self.get(key, default)
        if v is not default and not isinstance(v, str):
            raise self.err(key, f"must be a string, got {v!r}")
        return v

    def strings(self, key, default=...):
        v = self.get(key, default)
        if v is default:
            return v
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise self.err(key, f"must be a list of strings, got {v!r}")
        return tuple(v)

    def vector(self, key, n=None, default=...):
        v = self.get(key, default)
        if v is default:
            return v
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.err(key, f"must be a list of numbers, got {v!r}") from None
        if arr.ndim != 1 or (n is not None and arr.size != n) or not np.all(np.isfinite(arr)):
            raise self.err(key, f"must be {n or 'a list of'} finite numbers, got {v!r}")
        return tuple(float(x) for x in arr)

    def number(self, key, default=..., minimum=None):
        v = self.get(key, default)
        if v is default:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        return float(v)


def _per_arm(tbl: _Table, key: str, joints: list[str], n_arms: int, n_total: int, k: int, arms) -> dict:
    """One arm's values of a [dynamics] entry: a number for every joint, a list for one arm
    (applied to each), or a list for all joints in arm order."""
    v = tbl.get(key, 0.0)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return dict.fromkeys(joints, tbl.number(key, 0.0, minimum=0.0))
    vals = tbl.vector(key)
    if min(vals, default=0.0) < 0:
        raise tbl.err(key, "must be >= 0")
    if len(vals) == len(joints) and all(len(a.joints) == len(joints) for a in arms):
        return dict(zip(joints, vals))
    if len(vals) == n_total:
        start = sum(len(a.joints) for a in arms[:k])
        return dict(zip(joints, vals[start : start + len(joints)]))
    raise tbl.err(key, f"give a number, one value per joint of an arm, or {n_total} values; got {len(vals)}")


def read_robot_spec(path: str | Path) -> RobotSpec:
    """Parse and check a robot spec file (nothing is loaded yet).

    Raises:
        LacError: a missing file, malformed TOML (with its line), unknown keys, or bad values, naming the key.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise LacError(f"robot spec file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise LacError(f"{path}: not a UTF-8 text file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise LacError(f"{path}: invalid TOML: {exc}") from None  # the message gives line and column
    for key in data:
        if key not in SPEC_KEYS:
            raise LacError(f"{path}: unknown table '{key}'; " + closest_names(key, sorted(SPEC_KEYS)))
    robot = _Table(path, data.get("robot", {}), "robot")
    base = path.parent
    pkg = [base / d for d in robot.strings("package_dirs", ())]
    erd = example_robot_data_dir()
    if erd is not None:
        pkg.append(erd)
    model = resolve_uri(robot.string("model"), base, pkg)
    mjcf = robot.string("mjcf", None)
    arms_raw = data.get("arms")
    if not isinstance(arms_raw, list) or not arms_raw:
        raise LacError(f"{path}: give one [[arms]] table per arm (name, joints, base_frame, flange_frame)")
    arms = []
    for i, raw in enumerate(arms_raw):
        t = _Table(path, raw, f"arms[{i}]")
        mount = None
        if "mount" in t.t:
            m = _Table(path, t.t["mount"], f"arms[{i}].mount")
            mount = (m.vector("xyz", 3, (0.0, 0.0, 0.0)), m.vector("rpy", 3, (0.0, 0.0, 0.0)))
        joints = t.strings("joints")
        if not joints:
            raise t.err("joints", "must list the arm's joints, base to flange")
        arms.append(ArmEntry(t.string("name"), joints, t.string("base_frame"), t.string("flange_frame"), mount))
    if len({a.mount is None for a in arms}) > 1:
        raise LacError(f"{path}: give a mount to every arm (one model per arm) or to none (one model for all)")
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise LacError(f"{path}: arm names must be unique, got {names}")

    caps = _Table(path, data.get("capsules", {}), "capsules")
    mode = caps.string("mode", "auto")
    if mode not in ("auto", "explicit"):
        raise caps.err("mode", f"must be 'auto' or 'explicit', got {mode!r}")
    explicit, explicit_arms = [], []
    for i, raw in enumerate(caps.get("explicit", [])):
        c = _Table(path, raw, f"capsules.explicit[{i}]")
        link = c.string("link")
        arm_name = c.string("arm", None)
        if arm_name is not None and arm_name not in [a.name for a in arms]:
            raise c.err("arm", f"unknown arm {arm_name!r}; valid arms are: {', '.join(a.name for a in arms)}")
        explicit_arms.append(arm_name)
        radius = c.number("radius", minimum=0.0)
        if radius <= 0:
            raise c.err("radius", "must be > 0 [m]")
        explicit.append(Capsule(c.string("name", link), link, c.vector("a", 3), c.vector("b", 3), radius))
    coll = _Table(path, data.get("collision", {}), "collision")
    exclude = []
    for pair in coll.get("exclude", []):
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(s, str) for s in pair)):
            raise coll.err("exclude", f"each entry must be two capsule names, got {pair!r}")
        exclude.append((pair[0], pair[1]))

    all_joints = [j for a in arms for j in a.joints]
    shared = sorted({j for j in all_joints if all_joints.count(j) > 1})
    if shared and arms[0].mount is None:
        raise LacError(f"{path}: arms share joints {shared}; each joint belongs to one arm")
    dyn = _Table(path, data.get("dynamics", {}), "dynamics")
    armature, damping, effort = {}, {}, {}
    for a in arms:
        full = [f"{a.name}_{j}" for j in a.joints] if arms[0].mount else list(a.joints)
        n_total = sum(len(x.joints) for x in arms)
        for key, out in (("armature", armature), ("damping", damping)):
            out.update(_per_arm(dyn, key, full, len(arms), n_total, arms.index(a), arms))
        if "effort" in dyn.t:
            effort.update(_per_arm(dyn, "effort", full, len(arms), n_total, arms.index(a), arms))

    home_t = _Table(path, data.get("home", {}), "home")
    home = {}
    for a in arms:
        deg = home_t.vector(f"{a.name}_deg", len(a.joints), None)
        if deg is not None:
            home[a.name] = np.radians(deg)
    gains = dict(_Table(path, data.get("gains", {}), "gains").t)
    reference = _Table(path, data.get("reference", {}), "reference")
    ref = {k: reference.number(k) for k in reference.t}
    return RobotSpec(
        path=path,
        name=robot.string("name", path.stem),
        model=model,
        package_dirs=tuple(pkg),
        arms=tuple(arms),
        capsule_mode=mode,
        explicit=tuple(explicit),
        explicit_arms=tuple(explicit_arms),
        skip_links=caps.strings("skip", ()),
        min_radius=caps.number("min_radius", 0.005, minimum=0.0),
        exclude=tuple(exclude),
        armature=armature,
        damping=damping,
        effort=effort,
        home=home,
        gains=gains,
        reference=ref,
        mjcf=resolve_uri(mjcf, path.parent, pkg) if mjcf else None,
    )


# --- URDF handling ------------------------------------------------------------------------------


def _urdf_root(spec: RobotSpec) -> ET.Element:
    try:
        root = ET.parse(spec.model).getroot()
    except ET.ParseError as exc:
        raise LacError(f"{spec.model}: not valid XML ({exc})") from None
    if root.tag != "robot":
        raise LacError(f"{spec.model}: not a URDF (root element <{root.tag}>, expected <robot>)")
    for child in list(root):
        if child.tag not in ("link", "joint", "material"):
            root.remove(child)  # transmissions, gazebo plugins: not for us
    return root


def _resolve_meshes(root: ET.Element, spec: RobotSpec) -> None:
    """Make mesh filenames absolute paths; visuals that cannot be found are dropped (the simulation needs none)."""
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for elem in link.findall(tag):
                mesh = elem.find("geometry/mesh")
                if mesh is None:
                    continue
                try:
                    mesh.set(
                        "filename", str(resolve_uri(mesh.get("filename", ""), spec.model.parent, spec.package_dirs))
                    )
                except LacError:
                    if tag == "visual":
                        link.remove(elem)  # an unresolved collision mesh is reported by _drop_unreadable


def _prefixed(root: ET.Element, prefix: str) -> ET.Element:
    import copy

    root = copy.deepcopy(root)
    for link in root.findall("link"):
        link.set("name", prefix + link.get("name"))
    for joint in root.findall("joint"):
        joint.set("name", prefix + joint.get("name"))
        for tag in ("parent", "child"):
            e = joint.find(tag)
            e.set("link", prefix + e.get("link"))
        mimic = joint.find("mimic")
        if mimic is not None:
            mimic.set("joint", prefix + mimic.get("joint"))
    for e in root.iter("material"):  # top-level materials and the references to them
        if e.get("name") and not e.get("name").startswith(prefix):
            e.set("name", prefix + e.get("name"))
    return root


def _root_link(root: ET.Element) -> str:
    children = {j.find("child").get("link") for j in root.findall("joint")}
    roots = [link.get("name") for link in root.findall("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise LacError(f"the URDF has {len(roots)} root links ({roots}); it must be one tree")
    return roots[0]


def _combined_urdf(spec: RobotSpec) -> ET.Element:
    """The URDF to load: the model file, or one prefixed instance per mounted arm on a common world link."""
    base = _urdf_root(spec)
    _resolve_meshes(base, spec)
    if spec.arms[0].mount is None:
        return base
    robot = ET.Element("robot", name=spec.name)
    ET.SubElement(robot, "link", name="world")
    for arm in spec.arms:
        inst = _prefixed(base, f"{arm.name}_")
        root_link = _root_link(inst)
        for child in inst:
            robot.append(child)
        j = ET.SubElement(robot, "joint", name=f"{arm.name}_mount", type="fixed")
        xyz, rpy = arm.mount
        ET.SubElement(j, "origin", xyz=" ".join(map(repr, xyz)), rpy=" ".join(map(repr, rpy)))
        ET.SubElement(j, "parent", link="world")
        ET.SubElement(j, "child", link=root_link)
    return robot


# --- capsule fitting ----------------------------------------------------------------------------


def fit_capsule(points: np.ndarray, sphere_centres=None, sphere_radii=None) -> tuple[np.ndarray, np.ndarray, float]:
    """The tight capsule around points and spheres: PCA axis, largest radius, trimmed ends.

    Args:
        points: (n, 3) points that must lie inside.
        sphere_centres, sphere_radii: (m, 3) and (m,) spheres that must lie inside.

    Returns:
        ``(a, b, radius)``; ``a == b`` for a sphere.
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    C = np.zeros((0, 3)) if sphere_centres is None else np.asarray(sphere_centres, dtype=float).reshape(-1, 3)
    rho = np.concatenate([np.zeros(len(P)), np.zeros(0) if sphere_radii is None else np.asarray(sphere_radii, float)])
    X = np.vstack([P, C])
    if len(X) == 0:
        raise LacError("fit_capsule needs at least one point or sphere")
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


def capsule_volume(a, b, r) -> float:
    return math.pi * r * r * float(np.linalg.norm(np.subtract(b, a))) + 4.0 / 3.0 * math.pi * r**3


def _hull_volume(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume) if len(points) >= 4 else float("nan")
    except (QhullError, ValueError):
        return float("nan")


def _primitive_points(geom) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
    raise LacError(f"collision geometry of type {name} cannot be fitted; give an explicit capsule")


def _sphere_samples(c, r, n=64):
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    th = np.pi * (1 + 5**0.5) * k
    return c + r * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def link_collision_points(pin_model: pin.Model, geom_model, links=None) -> dict:
    """Per frame name: (points, sphere centres, sphere radii, hull samples) in that frame, from every geometry on it.

    Args:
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


# --- MuJoCo scene -------------------------------------------------------------------------------


def _f(x: float) -> str:
    return repr(float(x)) if abs(x) > 1e-15 else "0"


def _v(vals) -> str:
    return " ".join(_f(x) for x in vals)


def _quat(R) -> str:
    return _v(matrix_to_quat(np.asarray(R)))


def mjcf_from_model(
    pin_model: pin.Model,
    arm_joints: list[str],
    capsules: list[Capsule],
    capsule_arm: list[int],
    sites: list[str],
    q_reference: np.ndarray,
    *,
    name: str = "robot",
    armature: dict | None = None,
    damping: dict | None = None,
    timestep: float = 0.001,
) -> str:
    """A MuJoCo scene of the arms: bodies per arm joint with merged inertias, the capsules, sites and motors.

    Args:
        arm_joints: The joints that move in the simulation; every other joint is held at ``q_reference``.
        capsule_arm: For each capsule, the index of its arm (arms collide only with each other).
        sites: Frame names to mark with a site (the flanges).
    """
    armature, damping = armature or {}, damping or {}
    jid = {pin_model.getJointId(n): n for n in arm_joints}
    q0 = np.asarray(q_reference, dtype=float).copy()
    for j in jid:
        q0[pin_model.joints[j].idx_q] = 0.0
    data = pin_model.createData()
    pin.forwardKinematics(pin_model, data, q0)
    owner = [0] * pin_model.njoints
    for j in range(1, pin_model.njoints):
        owner[j] = j if j in jid else owner[pin_model.parents[j]]
    omi = [data.oMi[j] for j in range(pin_model.njoints)]

    def rel(j_body: int, j: int) -> pin.SE3:  # frame of joint j in the body of arm joint j_body (0: world)
        return (omi[j_body].inverse() if j_body else pin.SE3.Identity()) * omi[j]

    inertia = {j: pin.Inertia.Zero() for j in jid}
    for k in range(1, pin_model.njoints):
        if owner[k]:
            inertia[owner[k]] = inertia[owner[k]] + rel(owner[k], k).act(pin_model.inertias[k])
    frame_id = {f.name: i for i, f in reversed(list(enumerate(pin_model.frames)))}
    geoms_of: dict[int, list[str]] = {j: [] for j in [0, *jid]}
    for cap, arm in zip(capsules, capsule_arm):
        f = pin_model.frames[frame_id[cap.link]]
        T = rel(owner[f.parentJoint], f.parentJoint) * f.placement
        a, b = T.act(np.asarray(cap.a, float)), T.act(np.asarray(cap.b, float))
        bits = (1, 2) if arm == 0 else (2, 1)
        shape = (
            f'type="sphere" pos="{_v(a)}"'
            if np.linalg.norm(b - a) < 1e-9
            else f'type="capsule" fromto="{_v(a)} {_v(b)}"'
        )
        geoms_of[owner[f.parentJoint]].append(
            f'<geom name="{cap.name}" {shape} size="{_f(cap.radius)}" '
            f'contype="{bits[0]}" conaffinity="{bits[1]}" rgba="0.85 0.45 0.1 0.6"/>'
        )
    for s in sites:
        f = pin_model.frames[frame_id[s]]
        T = rel(owner[f.parentJoint], f.parentJoint) * f.placement
        geoms_of[owner[f.parentJoint]].append(
            f'<site name="{s}" pos="{_v(T.translation)}" quat="{_quat(T.rotation)}" size="0.01"/>'
        )
    from .model import joint_kind

    children: dict[int, list[int]] = {}
    for j in jid:
        children.setdefault(owner[pin_model.parents[j]], []).append(j)
    body_name = {}
    for f in pin_model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint in jid and f.parentJoint not in body_name:
            body_name[f.parentJoint] = f.name
    lines = [
        f"<!-- Built by lac_casadi from {name}'s model: arm joints, merged inertias, fitted capsules. -->",
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>',
        f'  <option timestep="{_f(timestep)}" integrator="implicitfast" gravity="0 0 -9.81"/>',
        "  <worldbody>",
        '    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>',
    ]

    def body(j: int, depth: int):
        ind = "  " * depth
        T = rel(owner[pin_model.parents[j]], j)
        inert = inertia[j]
        mass = float(inert.mass)
        Ic = np.asarray(inert.inertia)
        if mass < 1e-6:  # MuJoCo needs mass on moving bodies; a negligible one keeps the dynamics
            mass, Ic = 1e-6, np.eye(3) * 1e-9
        kind = joint_kind(pin_model, j)
        jn = jid[j]
        lo, hi = (
            pin_model.lowerPositionLimit[pin_model.joints[j].idx_q],
            pin_model.upperPositionLimit[pin_model.joints[j].idx_q],
        )
        lines.append(
            f'{ind}<body name="{body_name.get(j, "body_" + jn)}" pos="{_v(T.translation)}" quat="{_quat(T.rotation)}">'
        )
        lines.append(
            f'{ind}  <inertial pos="{_v(inert.lever)}" mass="{_f(mass)}" '
            f'fullinertia="{_v([Ic[0, 0], Ic[1, 1], Ic[2, 2], Ic[0, 1], Ic[0, 2], Ic[1, 2]])}"/>'
        )
        lines.append(
            f'{ind}  <joint name="{jn}" type="{"hinge" if kind.kind == "revolute" else "slide"}" '
            f'axis="{_v(kind.axis)}" range="{_f(lo)} {_f(hi)}" damping="{_f(damping.get(jn, 0.0))}" '
            f'armature="{_f(armature.get(jn, 0.0))}"/>'
        )
        for g in geoms_of[j]:
            lines.append(f"{ind}  {g}")
        for c in children.get(j, []):
            body(c, depth + 1)
        lines.append(f"{ind}</body>")

    for g in geoms_of[0]:
        lines.append(f"    {g}")
    for j in children.get(0, []):
        body(j, 2)
    lines += ["  </worldbody>", "  <actuator>"]
    for j, jn in jid.items():
        e = float(pin_model.effortLimit[pin_model.joints[j].idx_v])
        rng = f' ctrlrange="{_f(-e)} {_f(e)}"' if np.isfinite(e) and e > 0 else ""
        lines.append(f'    <motor name="{jn}" joint="{jn}"{rng}/>')
    lines += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(lines)


# --- loading ------------------------------------------------------------------------------------


def _subtree_links(pin_model: pin.Model, arm_joint_ids: list[set[int]]) -> dict[str, int]:
    """BODY frame name -> arm index, for the links moved by that arm's joints."""
    out = {}
    for f in pin_model.frames:
        if f.type != pin.FrameType.BODY:
            continue
        anc, j = set(), f.parentJoint
        while j > 0:
            anc.add(j)
            j = pin_model.parents[j]
        for k, ids in enumerate(arm_joint_ids):
            if anc & ids:
                out.setdefault(f.name, k)
    return out


def load_robot_spec(path: str | Path, cache: str | Path = "generated"):
    """Load a robot spec: Pinocchio model, capsules (fitted or explicit) and its MuJoCo scene.

    The scene is written to ``<cache>/robots/<name>-<hash>/scene.xml`` (reused while the spec
    and model file are unchanged) unless the spec names an ``mjcf`` of its own.

    Returns:
        A :class:`~lac_casadi.robots.model.RobotModel` with ``capsule_report`` (a :class:`CapsuleFit` per
        candidate link), ``home`` (nq,) or ``None``, ``default_gains`` (a dict) and ``spec``.
    """
    from .model import RobotModel

    spec = read_robot_spec(path)
    suffix = spec.model.suffix.lower()
    if suffix == ".urdf":
        root = _combined_urdf(spec)
        pin_model = _build_urdf_model(ET.tostring(root, encoding="unicode"), spec)
        arm_ids = _arm_joint_ids(pin_model, spec)
        _drop_unreadable(root, spec, set(_subtree_links(pin_model, arm_ids)))
        text = ET.tostring(root, encoding="unicode")
        import warnings

        try:
            with warnings.catch_warnings():  # Pinocchio warns that package dirs come twice; they do not
                warnings.simplefilter("ignore")
                geom_model = pin.buildGeomFromUrdfString(
                    pin_model, text, pin.COLLISION, [str(p) for p in spec.package_dirs]
                )
        except Exception as exc:  # noqa: BLE001
            raise LacError(f"{spec.model}: Pinocchio could not build the collision geometry: {exc}") from None
    elif suffix in (".xml", ".mjcf"):
        if spec.arms[0].mount is not None:
            raise LacError(f"{spec.path}: mounts need a URDF model; an MJCF cannot be instantiated per arm here")
        try:
            pin_model = pin.buildModelFromMJCF(str(spec.model))
            geom_model = pin.buildGeomFromMJCF(pin_model, str(spec.model), pin.COLLISION)
        except Exception as exc:  # noqa: BLE001
            raise LacError(f"Pinocchio could not load {spec.model}: {exc}") from None
        text = spec.model.read_text(encoding="utf-8")
        arm_ids = _arm_joint_ids(pin_model, spec)
    else:
        raise LacError(f"{spec.model}: unknown model format '{suffix}'; give a .urdf or an MJCF .xml file")

    prefix = spec.arms[0].mount is not None
    arms_named = [
        (
            a.name,
            tuple(f"{a.name}_{j}" if prefix else j for j in a.joints),
            f"{a.name}_{a.base_frame}" if prefix else a.base_frame,
            f"{a.name}_{a.flange_frame}" if prefix else a.flange_frame,
        )
        for a in spec.arms
    ]
    for n, _, base, flange in arms_named:
        for fr in (base, flange):
            if not pin_model.existFrame(fr):
                raise LacError(
                    f"{spec.path}: arm '{n}': unknown frame '{fr}'; "
                    + closest_names(fr, [f.name for f in pin_model.frames])
                )
    for a in spec.arms:
        if len(a.joints) < 6:
            raise LacError(
                f"{spec.path}: arm '{a.name}' has {len(a.joints)} joints; the 6-D flange task needs at least 6"
            )

    for j, v in spec.armature.items():
        if pin_model.existJointName(j):
            pin_model.armature[pin_model.joints[pin_model.getJointId(j)].idx_v] = v
    for j, v in spec.effort.items():
        if not v > 0:
            raise LacError(f"{spec.path}: [dynamics] effort of '{j}' is {v}; torque limits must be > 0 [N m]")
        if pin_model.existJointName(j):
            pin_model.effortLimit[pin_model.joints[pin_model.getJointId(j)].idx_v] = v
    q_ref = pin.neutral(pin_model)
    for jn, v in spec.reference.items():
        if not pin_model.existJointName(jn):
            raise LacError(
                f"{spec.path}: [reference] names unknown joint '{jn}'; " + closest_names(jn, list(pin_model.names)[1:])
            )
        q_ref[pin_model.joints[pin_model.getJointId(jn)].idx_q] = v

    candidates = _subtree_links(pin_model, arm_ids)
    skip = set()
    for link in spec.skip_links:
        names = {link} | ({f"{a.name}_{link}" for a in spec.arms} if prefix else set())
        if not names & set(candidates):
            raise LacError(
                f"{spec.path}: [capsules] skip names '{link}', not a link moved by an arm; "
                + closest_names(link, sorted(candidates))
            )
        skip |= names
    points = link_collision_points(pin_model, geom_model, set(candidates) - skip)
    per_arm: list[list[Capsule]] = [[] for _ in spec.arms]
    report, explicit_links = [], set()
    arm_index = {a.name: k for k, a in enumerate(spec.arms)}
    for cap, arm_name in zip(spec.explicit, spec.explicit_arms):
        if prefix:  # the same capsule on every instance of the model
            placed = [(f"{a.name}_{cap.link}", k, f"{a.name}_{cap.name}") for k, a in enumerate(spec.arms)]
        else:
            k = arm_index[arm_name] if arm_name is not None else candidates.get(cap.link)
            if k is None:
                raise LacError(
                    f"{spec.path}: explicit capsule '{cap.name}' is on '{cap.link}', which no arm moves; "
                    'say which arm it belongs to with arm = "<name>"'
                )
            placed = [(cap.link, k, cap.name)]
        for link, k, name in placed:
            if not pin_model.existFrame(link):
                raise LacError(
                    f"{spec.path}: explicit capsule '{cap.name}' is on unknown link '{cap.link}'; "
                    + closest_names(link, [f.name for f in pin_model.frames])
                )
            per_arm[k].append(Capsule(name, link, cap.a, cap.b, cap.radius))
            if link not in explicit_links:
                report.append(CapsuleFit(link, "explicit"))
            explicit_links.add(link)
    for link, arm in candidates.items():
        if link in explicit_links:
            continue
        if spec.capsule_mode != "auto":
            continue
        if link in skip:
            report.append(CapsuleFit(link, "skipped"))
            continue
        if link not in points or not sum(len(x) for x in points[link][:2]):
            report.append(CapsuleFit(link, "no geometry"))
            continue
        pts, cs, rs, hull = points[link]
        a, b, r = fit_capsule(pts, cs, rs)
        fit = CapsuleFit(link, "fitted", points=pts, sphere_centres=cs, sphere_radii=rs)
        fit.volume_ratio = capsule_volume(a, b, r) / _hull_volume(hull)
        if r < spec.min_radius:
            fit.status = "too small"
            report.append(fit)
            continue
        report.append(fit)
        per_arm[arm].append(Capsule(link, link, tuple(map(float, a)), tuple(map(float, b)), float(r)))

    arms = tuple(
        ArmSpec(n, joints, base, flange, tuple(per_arm[k])) for k, (n, joints, base, flange) in enumerate(arms_named)
    )
    exclude = spec.exclude
    if spec.mjcf is not None:
        mjcf_path = spec.mjcf
    else:
        caps = [c for arm in arms for c in arm.capsules]
        owner = [k for k, arm in enumerate(arms) for _ in arm.capsules]
        xml = mjcf_from_model(
            pin_model,
            [j for arm in arms for j in arm.joints],
            caps,
            owner,
            [arm.flange_frame for arm in arms],
            q_ref,
            name=spec.name,
            armature=spec.armature,
            damping=spec.damping,
        )
        digest = hashlib.sha256(xml.encode()).hexdigest()[:16]
        folder = Path(cache) / "robots" / f"{spec.name}-{digest}"
        mjcf_path = folder / "scene.xml"
        if not mjcf_path.is_file() or mjcf_path.read_text(encoding="utf-8") != xml:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / "scene.xml.tmp"
            tmp.write_text(xml, encoding="utf-8")
            tmp.replace(mjcf_path)
    robot = RobotModel(
        pin_model,
        arms,
        name=spec.name,
        source=spec.model,
        mjcf_path=mjcf_path.resolve(),
        exclude=exclude,
        q_reference=q_ref,
    )
    robot.capsule_report = report
    robot.spec = spec
    robot.default_gains = dict(spec.gains)
    robot.home = np.concatenate([spec.home[a.name] for a in spec.arms]) if len(spec.home) == len(spec.arms) else None
    if robot.home is not None:
        robot.check_q(robot.home, "[home]")
        bad = np.flatnonzero((robot.home < robot.lower) | (robot.home > robot.upper))
        if bad.size:
            raise LacError(
                f"{spec.path}: [home] is outside the joint limits at " + ", ".join(robot.joint_names[i] for i in bad)
            )
    return robot


def _build_urdf_model(text: str, spec: RobotSpec) -> pin.Model:
    try:
        return pin.buildModelFromXML(text)
    except Exception as exc:  # noqa: BLE001 - Pinocchio raises plain RuntimeError / ValueError
        raise LacError(f"Pinocchio could not load {spec.model}: {exc}") from None


def _arm_joint_ids(pin_model: pin.Model, spec: RobotSpec) -> list[set[int]]:
    prefix = spec.arms[0].mount is not None
    names = list(pin_model.names)[1:]
    out = []
    for a in spec.arms:
        ids = set()
        for j in a.joints:
            full = f"{a.name}_{j}" if prefix else j
            if full not in names:
                raise LacError(f"{spec.path}: arm '{a.name}': unknown joint '{j}'; " + closest_names(full, names))
            ids.add(pin_model.getJointId(full))
        out.append(ids)
    return out


def _drop_unreadable(root: ET.Element, spec: RobotSpec, relevant: set[str]) -> None:
    """Remove collision meshes that cannot be read; a link that needed one is reported."""
    import coal

    explicit = {c.link for c in spec.explicit}
    prefix = spec.arms[0].mount is not None
    for link in root.findall("link"):
        lname = link.get("name")
        base_name = lname.split("_", 1)[1] if prefix and "_" in lname else lname
        for coll in link.findall("collision"):
            mesh = coll.find("geometry/mesh")
            if mesh is None:
                continue
            p = Path(mesh.get("filename", ""))
            problem = None
            if not p.is_file():
                problem = f"file not found: {mesh.get('filename')}"
            else:
                try:
                    scale = mesh.get("scale")
                    s = np.array([float(x) for x in scale.split()]) if scale else np.ones(3)
                    coal.MeshLoader().load(str(p), s)
                except Exception as exc:  # noqa: BLE001
                    why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    problem = f"{p} cannot be read ({why})"
            if problem is None:
                continue
            link.remove(coll)
            needed = (
                lname in relevant
                and spec.capsule_mode == "auto"
                and base_name not in explicit
                and lname not in explicit
            )
            if needed and base_name not in spec.skip_links:
                raise LacError(
                    f"{spec.path}: link '{lname}': its collision mesh is unreadable: {problem}. Fix the file, "
                    f'or give the link an explicit capsule ([[capsules.explicit]] link = "{base_name}"), '
                    "or list it in [capsules] skip"
                )
