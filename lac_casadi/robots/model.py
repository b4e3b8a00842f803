"""The model layer: a robot loaded with Pinocchio, and which of its parts are the arms.

A :class:`RobotModel` knows the arms, their joints and limits, the frames, the
collision capsules and which inter-arm capsule pairs count. It knows nothing
about optimisation; :mod:`lac_casadi.symbolic.kinematics` builds on it.

Joint order (the project's contract): the arms in the order given (left, then
right), each arm's joints in chain order. A configuration ``q`` is always this
vector; joints of the Pinocchio model that belong to no arm are held at
``q_reference``.

Collision-pair rule (the method's eq. 10 excludes "fixed and adjacent" pairs):
for two capsules on different arms, count the *arm* joints on the kinematic
path between their links. Zero means the links are fixed to each other (for
example both arm bases on the torso); one means they are adjacent through a
single joint (an arm's link 1 and the other arm's base). Both are excluded,
since their distance cannot be changed, or is changed by one joint only,
whatever the nullspace does. Every pair with two or more joints between them is
kept, less the pairs a spec lists explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import LacError, closest_names
from .spec import ArmSpec, load_description

__all__ = ["CollisionPair", "JointKind", "RobotModel", "load_robot"]


@dataclass(frozen=True)
class JointKind:
    """The motion of one 1-DoF joint: ``kind`` is ``"revolute"`` or ``"prismatic"``.

    ``axis`` is the unit axis in the joint frame.
    """

    kind: str
    axis: tuple[float, float, float]


_ALIGNED = {
    "JointModelRX": ("revolute", (1.0, 0.0, 0.0)),
    "JointModelRY": ("revolute", (0.0, 1.0, 0.0)),
    "JointModelRZ": ("revolute", (0.0, 0.0, 1.0)),
    "JointModelPX": ("prismatic", (1.0, 0.0, 0.0)),
    "JointModelPY": ("prismatic", (0.0, 1.0, 0.0)),
    "JointModelPZ": ("prismatic", (0.0, 0.0, 1.0)),
}
_UNALIGNED = {"JointModelRevoluteUnaligned": "revolute", "JointModelPrismaticUnaligned": "prismatic"}
SUPPORTED_JOINTS = "revolute (aligned or unaligned axis), prismatic (aligned or unaligned axis) and fixed joints"


def joint_kind(model: pin.Model, joint_id: int) -> JointKind:
    """Classify a Pinocchio joint as revolute or prismatic.

    Raises:
        LacError: for any other joint type (continuous, spherical, free-flyer,
            planar, mimic, ...), naming the joint and its type.
    """
    jm = model.joints[joint_id]
    short = jm.shortname()
    if short in _ALIGNED:
        kind, axis = _ALIGNED[short]
        return JointKind(kind, axis)
    if short in _UNALIGNED:
        axis = np.asarray(jm.extract().axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        return JointKind(_UNALIGNED[short], tuple(float(a) for a in axis))
    raise LacError(
        f"joint '{model.names[joint_id]}' has type {short}, which lac_casadi does not support as an "
        f"arm joint; supported are {SUPPORTED_JOINTS}. Make it one of these in the model file "
        "(a continuous joint can be given limits and become revolute), or leave it out of the arm "
        "spec so that it is held fixed"
    )


@dataclass(frozen=True)
class CollisionPair:
    """One inter-arm capsule pair whose distance enters the collision cost.

    ``first`` and ``second`` index :attr:`RobotModel.capsules`; ``first`` is on
    the earlier arm.
    """

    first: int
    second: int
    names: tuple[str, str]


class RobotModel:
    """A Pinocchio model plus the arm specs that say which parts are the arms.

    Args:
        pin_model: The Pinocchio model (its ``armature`` is used as given).
        arms: One :class:`ArmSpec` per arm, left first for a dual-arm robot.
        name: A display name.
        source: The file the model came from.
        mjcf_path: The MuJoCo scene of the same robot, if there is one.
        exclude: Extra capsule pairs (by capsule name) to leave out.
        q_reference: Full Pinocchio configuration at which joints that belong
            to no arm are held; Pinocchio's neutral configuration by default.

    Raises:
        LacError: for an unknown joint, frame or capsule link (listing the
            valid names), a joint used twice, or an unsupported arm joint type.
    """

    def __init__(
        self,
        pin_model: pin.Model,
        arms: tuple[ArmSpec, ...] | list[ArmSpec],
        *,
        name: str = "robot",
        source: Path | None = None,
        mjcf_path: Path | None = None,
        exclude: tuple[tuple[str, str], ...] = (),
        q_reference: np.ndarray | None = None,
    ):
        self.pin_model = pin_model
        self.arms = tuple(arms)
        self.name = name
        self.source = source
        self.mjcf_path = mjcf_path
        if not self.arms:
            raise LacError("a robot model needs at least one arm spec")
        if len({a.name for a in self.arms}) != len(self.arms):
            raise LacError(f"arm names must be unique, got {[a.name for a in self.arms]}")

        joint_names = list(pin_model.names)
        frame_names = [f.name for f in pin_model.frames]
        self._frame_ids = {}
        for i, n in enumerate(frame_names):
            self._frame_ids.setdefault(n, i)  # first frame of a name, as Pinocchio's getFrameId

        ids = []
        for arm in self.arms:
            if not arm.joints:
                raise LacError(f"arm '{arm.name}' lists no joints")
            for jn in arm.joints:
                if jn not in joint_names[1:]:
                    raise LacError(
                        f"arm '{arm.name}': unknown joint '{jn}'; " + closest_names(jn, [n for n in joint_names[1:]])
                    )
                jid = pin_model.getJointId(jn)
                if jid in ids:
                    raise LacError(f"joint '{jn}' is listed twice in the arm specs")
                joint_kind(pin_model, jid)
                ids.append(jid)
            for frame in (arm.base_frame, arm.flange_frame):
                self.frame_id(frame)
        self.joint_ids = tuple(ids)
        self.joint_names = tuple(joint_names[j] for j in ids)
        self.joint_kinds = tuple(joint_kind(pin_model, j) for j in ids)
        self.q_index = np.array([pin_model.joints[j].idx_q for j in ids], dtype=int)
        self.v_index = np.array([pin_model.joints[j].idx_v for j in ids], dtype=int)
        self.lower = np.asarray(pin_model.lowerPositionLimit)[self.q_index].copy()
        self.upper = np.asarray(pin_model.upperPositionLimit)[self.q_index].copy()
        self.velocity_limit = np.asarray(pin_model.velocityLimit)[self.v_index].copy()
        self.effort_limit = np.asarray(pin_model.effortLimit)[self.v_index].copy()
        for jn, lo, hi in zip(self.joint_names, self.lower, self.upper):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise LacError(
                    f"joint '{jn}' has position limits [{lo}, {hi}]; arm joints need finite "
                    "limits with lower < upper: set <limit lower= upper=> in the model file"
                )

        if q_reference is None:
            q_reference = pin.neutral(pin_model)
        q_reference = np.asarray(q_reference, dtype=float)
        if q_reference.shape != (pin_model.nq,):
            raise LacError(
                f"q_reference has shape {q_reference.shape}, expected ({pin_model.nq},) "
                "(the full Pinocchio configuration)"
            )
        self.q_reference = q_reference.copy()

        caps, owner = [], []
        for k, arm in enumerate(self.arms):
            for cap in arm.capsules:
                if cap.link not in self._frame_ids:
                    raise LacError(
                        f"capsule '{cap.name}' of arm '{arm.name}' is on unknown link '{cap.link}'; "
                        + closest_names(cap.link, frame_names)
                    )
                if not (np.isfinite(cap.radius) and cap.radius > 0):
                    raise LacError(f"capsule '{cap.name}' has radius {cap.radius}; it must be > 0 [m]")
                for end in (cap.a, cap.b):
                    if np.shape(end) != (3,) or not np.all(np.isfinite(end)):
                        raise LacError(f"capsule '{cap.name}' endpoint {end!r} must be 3 finite numbers [m]")
                caps.append(cap)
                owner.append(k)
        names = [c.name for c in caps]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise LacError(f"capsule names must be unique; repeated: {dupes}")
        self.capsules = tuple(caps)
        self.capsule_arm = tuple(owner)
        self.pairs, self.excluded = self._collision_pairs(exclude)
        # Set by robot specs (lac_casadi.robots.load): how each link's capsule came about, the
        # home configuration, default controller gains (ControllerGains fields) and the parsed spec.
        self.capsule_report: list = []
        self.home: np.ndarray | None = None
        self.default_gains: dict = {}
        self.spec = None
        # For each capsule, the indices of the pairs it is in (its distances to the other arm).
        self.capsule_pairs = tuple(
            tuple(k for k, p in enumerate(self.pairs) if c in (p.first, p.second)) for c in range(len(self.capsules))
        )

    # --- names and lookups -------------------------------------------------

    @property
    def nq(self) -> int:
        """Number of arm joints (the length of ``q``)."""
        return len(self.joint_ids)

    @property
    def frame_names(self) -> tuple[str, ...]:
        """All frame names of the Pinocchio model."""
        return tuple(f.name for f in self.pin_model.frames)

    def frame_id(self, name: str) -> int:
        """Pinocchio frame index of ``name``.

        Raises:
            LacError: for an unknown frame, listing the valid names.
        """
        try:
            return self._frame_ids[name]
        except (KeyError, TypeError):
            raise LacError(f"unknown frame '{name}'; " + closest_names(str(name), list(self._frame_ids))) from None

    def arm(self, name: str) -> ArmSpec:
        """The :class:`ArmSpec` called ``name``."""
        for arm in self.arms:
            if arm.name == name:
                return arm
        raise LacError(f"unknown arm '{name}'; valid arms are: {', '.join(a.name for a in self.arms)}")

    def arm_slice(self, name: str) -> slice:
        """The slice of ``q`` that holds arm ``name``'s joints."""
        start = 0
        for arm in self.arms:
            if arm.name == name:
                return slice(start, start + len(arm.joints))
            start += len(arm.joints)
        raise LacError(f"unknown arm '{name}'; valid arms are: {', '.join(a.name for a in self.arms)}")

    def check_q(self, q, what: str = "configuration") -> np.ndarray:
        """Return ``q`` as a float vector, or raise if its shape or values are wrong."""
        arr = np.asarray(q, dtype=float)
        if arr.shape != (self.nq,):
            order = "; ".join(f"{a.name}: {', '.join(a.joints)}" for a in self.arms)
            raise LacError(
                f"{what} has shape {arr.shape}, expected ({self.nq},): one angle per arm joint in the order {order}"
            )
        if not np.all(np.isfinite(arr)):
            raise LacError(f"{what} contains NaN or inf at indices {np.flatnonzero(~np.isfinite(arr)).tolist()}")
        return arr

    def full_q(self, q) -> np.ndarray:
        """The full Pinocchio configuration for arm configuration ``q``."""
        full = self.q_reference.copy()
        full[self.q_index] = self.check_q(q)
        return full

    def random_q(self, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """A uniformly random arm configuration inside the limits shrunk by ``margin`` [rad]."""
        return rng.uniform(self.lower + margin, self.upper - margin)

    # --- collision pairs -----------------------------------------------------

    def joint_ancestors(self, joint_id: int) -> set[int]:
        """Pinocchio joint ids from ``joint_id`` up to (not including) the universe."""
        out = set()
        while joint_id > 0:
            out.add(joint_id)
            joint_id = self.pin_model.parents[joint_id]
        return out

    def _collision_pairs(self, exclude):
        valid = {c.name for c in self.capsules}
        explicit = set()
        for a, b in exclude:
            for n in (a, b):
                if n not in valid:
                    raise LacError(
                        f"excluded pair ({a}, {b}) names unknown capsule '{n}'; " + closest_names(n, sorted(valid))
                    )
            explicit.add(frozenset((a, b)))
        arm_joints = set(self.joint_ids)
        parent_joint = [self.pin_model.frames[self.frame_id(c.link)].parentJoint for c in self.capsules]
        pairs, excluded = [], []
        for i, ci in enumerate(self.capsules):
            for j, cj in enumerate(self.capsules):
                if self.capsule_arm[i] >= self.capsule_arm[j]:
                    continue
                path = self.joint_ancestors(parent_joint[i]) ^ self.joint_ancestors(parent_joint[j])
                moving = sorted(path & arm_joints)
                if not moving:
                    excluded.append((ci.name, cj.name, "fixed to each other"))
                elif len(moving) == 1:
                    excluded.append((ci.name, cj.name, f"adjacent through {self.pin_model.names[moving[0]]}"))
                elif frozenset((ci.name, cj.name)) in explicit:
                    excluded.append((ci.name, cj.name, "excluded by the spec"))
                else:
                    pairs.append(CollisionPair(i, j, (ci.name, cj.name)))
        return tuple(pairs), tuple(excluded)

    # --- loading -------------------------------------------------------------

    @classmethod
    def load(
        cls,
        model_path: str | Path,
        arms: tuple[ArmSpec, ...] | list[ArmSpec],
        *,
        armature: dict[str, float] | None = None,
        **kwargs,
    ) -> RobotModel:
        """Load a URDF (``.urdf``) or MJCF (``.xml``) with Pinocchio and attach arm specs.

        Args:
            model_path: The robot file.
            arms: The arm specs.
            armature: Reflected rotor inertia per joint name [kg*m^2], added to
                the model's mass matrix (URDF cannot carry it).
            **kwargs: Passed to :class:`RobotModel`.

        Raises:
            LacError: if the file is missing or Pinocchio cannot parse it.
        """
        path = Path(model_path)
        if not path.is_file():
            raise LacError(f"robot model file not found: {path.resolve()}")
        suffix = path.suffix.lower()
        try:
            if suffix == ".urdf":
                pin_model = pin.buildModelFromUrdf(str(path))
            elif suffix in (".xml", ".mjcf"):
                pin_model = pin.buildModelFromMJCF(str(path))
            else:
                raise LacError(f"{path}: unknown model format '{suffix}'; give a .urdf or an MJCF .xml file")
        except LacError:
            raise
        except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError
            raise LacError(f"Pinocchio could not load {path}: {exc}") from exc
        for jn, value in (armature or {}).items():
            if jn not in pin_model.names:
                raise LacError(
                    f"armature given for unknown joint '{jn}'; " + closest_names(jn, list(pin_model.names)[1:])
                )
            pin_model.armature[pin_model.joints[pin_model.getJointId(jn)].idx_v] = float(value)
        kwargs.setdefault("source", path)
        kwargs.setdefault("name", path.stem)
        return cls(pin_model, arms, **kwargs)


def load_robot(
    spec: str | Path | None = None, *, from_mjcf: bool = False, cache: str | Path = "generated"
) -> RobotModel:
    """Load a robot from a robot spec (``specs/*.toml``) or a description TOML (``models/*.toml``).

    Args:
        spec: The file; ``None`` for the bundled dual iiwa 14 (``specs/dual_iiwa14.toml``).
        from_mjcf: For a description: build the Pinocchio model from its MJCF instead of its URDF.
        cache: Where a spec's MuJoCo scene is built when the spec names none.
    """
    from .bundled import bundled_robot_spec
    from .load import is_robot_spec, load_robot_spec

    if spec is None and not from_mjcf and bundled_robot_spec().is_file():
        spec = bundled_robot_spec()
    if spec is not None and Path(spec).suffix == ".toml" and Path(spec).is_file() and is_robot_spec(spec):
        if from_mjcf:
            raise LacError("from_mjcf applies to a description (models/*.toml); a robot spec names its model file")
        return load_robot_spec(spec, cache=cache)
    desc = load_description(spec)
    arms = desc.arm_specs()
    armature = {jn: a for arm in arms for jn, a in zip(arm.joints, desc.arm.armature)}
    return RobotModel.load(
        desc.mjcf if from_mjcf else desc.urdf,
        arms,
        armature=armature,
        name=desc.name,
        mjcf_path=desc.mjcf,
        exclude=desc.exclude,
    )
