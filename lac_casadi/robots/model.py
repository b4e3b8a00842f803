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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from ..errors import InputError, SpecError, closest_names
from .arms import ArmSpec, Capsule
from .tree import SUPPORTED_JOINTS, JointKind, joint_ancestors, joint_kind

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .capsules import CapsuleFit
    from .spec import RobotSpec

# JointKind, joint_kind and SUPPORTED_JOINTS were defined here; re-exported for their old import path.
__all__ = ["SUPPORTED_JOINTS", "CollisionPair", "JointKind", "RobotModel", "joint_kind"]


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
        home: The home configuration (nq,) [rad], inside the joint limits; None for none.
        default_gains: Default controller gains (``ControllerGains`` field -> value).
        capsule_report: How each candidate link's capsule came about (robot specs).
        spec: The parsed robot spec the model was loaded from, if any.
        joint_damping: Viscous damping of the arm joints (nq,) [N*m*s/rad], the b of tau = -b dq
            that the simulated robot has; ``None`` for the Pinocchio model's ``damping`` (read from
            the URDF's ``<dynamics damping>`` or the MJCF's ``damping``, zero where the file gives none).

    Raises:
        InputError: for an unknown joint, frame or capsule link (listing the
            valid names), a joint used twice, bad limits, capsules or home.
        SpecError: for an unsupported arm joint type.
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
        home: np.ndarray | None = None,
        default_gains: Mapping[str, Any] | None = None,
        capsule_report: Sequence[CapsuleFit] = (),
        spec: RobotSpec | None = None,
        joint_damping: ArrayLike | None = None,
    ) -> None:
        self.pin_model = pin_model
        self.arms = tuple(arms)
        self.name = name
        self.source = source
        self.mjcf_path = mjcf_path
        self._frame_ids: dict[str, int] = {}
        for i, f in enumerate(pin_model.frames):
            self._frame_ids.setdefault(f.name, i)  # first frame of a name, as Pinocchio's getFrameId
        self.joint_ids = self._arm_joint_ids()
        self.joint_names = tuple(pin_model.names[j] for j in self.joint_ids)
        self.joint_kinds = tuple(joint_kind(pin_model, j) for j in self.joint_ids)
        self.q_index = np.array([pin_model.joints[j].idx_q for j in self.joint_ids], dtype=int)
        self.v_index = np.array([pin_model.joints[j].idx_v for j in self.joint_ids], dtype=int)
        self.lower = np.asarray(pin_model.lowerPositionLimit)[self.q_index].copy()
        self.upper = np.asarray(pin_model.upperPositionLimit)[self.q_index].copy()
        self.velocity_limit = np.asarray(pin_model.velocityLimit)[self.v_index].copy()
        self.effort_limit = np.asarray(pin_model.effortLimit)[self.v_index].copy()
        self._check_limits()
        self.joint_damping = self._checked_damping(joint_damping)
        self.q_reference = self._checked_reference(q_reference)
        self.capsules, self.capsule_arm = self._checked_capsules()
        self.pairs, self.excluded = self._collision_pairs(exclude)
        # For each capsule, the indices of the pairs it is in (its distances to the other arm).
        self.capsule_pairs = tuple(
            tuple(k for k, p in enumerate(self.pairs) if c in (p.first, p.second)) for c in range(len(self.capsules))
        )
        self.capsule_report: list[CapsuleFit] = list(capsule_report)
        self.default_gains: dict[str, Any] = dict(default_gains or {})
        self.spec = spec
        self.home = None if home is None else self._checked_home(home)

    # --- checks of the constructor's arguments -------------------------------

    def _arm_joint_ids(self) -> tuple[int, ...]:
        """The Pinocchio ids of the arm joints in the project's order, each checked."""
        if not self.arms:
            raise InputError("a robot model needs at least one arm spec")
        if len({a.name for a in self.arms}) != len(self.arms):
            raise InputError(f"arm names must be unique, got {[a.name for a in self.arms]}")
        joint_names = list(self.pin_model.names)[1:]
        ids: list[int] = []
        for arm in self.arms:
            if not arm.joints:
                raise InputError(f"arm '{arm.name}' lists no joints")
            for jn in arm.joints:
                if jn not in joint_names:
                    raise InputError(f"arm '{arm.name}': unknown joint '{jn}'; " + closest_names(jn, joint_names))
                jid = self.pin_model.getJointId(jn)
                if jid in ids:
                    raise InputError(f"joint '{jn}' is listed twice in the arm specs")
                joint_kind(self.pin_model, jid)
                ids.append(jid)
            for frame in (arm.base_frame, arm.flange_frame):
                self.frame_id(frame)
        return tuple(ids)

    def _check_limits(self) -> None:
        for jn, lo, hi in zip(self.joint_names, self.lower, self.upper):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise InputError(
                    f"joint '{jn}' has position limits [{lo}, {hi}]; arm joints need finite "
                    "limits with lower < upper: set <limit lower= upper=> in the model file"
                )

    def _checked_damping(self, joint_damping: ArrayLike | None) -> np.ndarray:
        """The arm joints' viscous damping (nq,) [N*m*s/rad], finite and >= 0."""
        if joint_damping is None:
            b = np.asarray(self.pin_model.damping, dtype=float)[self.v_index].copy()
        else:
            b = np.array(joint_damping, dtype=float)
            if b.shape != (self.nq,):
                raise InputError(
                    f"joint_damping has shape {b.shape}, expected ({self.nq},): one value per arm joint [N*m*s/rad]"
                )
        bad = np.flatnonzero(~np.isfinite(b) | (b < 0))
        if bad.size:
            raise InputError(
                "joint damping must be finite and >= 0 [N*m*s/rad]; bad at "
                + ", ".join(f"{self.joint_names[i]} ({b[i]})" for i in bad)
            )
        return b

    def _checked_reference(self, q_reference: np.ndarray | None) -> np.ndarray:
        if q_reference is None:
            q_reference = pin.neutral(self.pin_model)
        q_reference = np.asarray(q_reference, dtype=float)
        if q_reference.shape != (self.pin_model.nq,):
            raise InputError(
                f"q_reference has shape {q_reference.shape}, expected ({self.pin_model.nq},) "
                "(the full Pinocchio configuration)"
            )
        return q_reference.copy()

    def _checked_capsules(self) -> tuple[tuple[Capsule, ...], tuple[int, ...]]:
        """(every arm's capsules in arm order, the index of each capsule's arm)."""
        caps, owner = [], []
        for k, arm in enumerate(self.arms):
            for cap in arm.capsules:
                if cap.link not in self._frame_ids:
                    raise InputError(
                        f"capsule '{cap.name}' of arm '{arm.name}' is on unknown link '{cap.link}'; "
                        + closest_names(cap.link, [f.name for f in self.pin_model.frames])
                    )
                if not (np.isfinite(cap.radius) and cap.radius > 0):
                    raise InputError(f"capsule '{cap.name}' has radius {cap.radius}; it must be > 0 [m]")
                for end in (cap.a, cap.b):
                    if np.shape(end) != (3,) or not np.all(np.isfinite(end)):
                        raise InputError(f"capsule '{cap.name}' endpoint {end!r} must be 3 finite numbers [m]")
                caps.append(cap)
                owner.append(k)
        names = [c.name for c in caps]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise InputError(f"capsule names must be unique; repeated: {dupes}")
        return tuple(caps), tuple(owner)

    def _checked_home(self, home: ArrayLike) -> np.ndarray:
        """``home`` as a vector inside the joint limits; a spec's error names its file."""
        q = self.check_q(home, "[home]").copy()
        bad = np.flatnonzero((q < self.lower) | (q > self.upper))
        if bad.size:
            where = f"{self.spec.path}: " if self.spec is not None else ""
            error = SpecError if self.spec is not None else InputError
            raise error(f"{where}[home] is outside the joint limits at " + ", ".join(self.joint_names[i] for i in bad))
        return q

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
            InputError: for an unknown frame, listing the valid names.
        """
        try:
            return self._frame_ids[name]
        except (KeyError, TypeError):
            raise InputError(f"unknown frame '{name}'; " + closest_names(str(name), list(self._frame_ids))) from None

    def arm(self, name: str) -> ArmSpec:
        """The :class:`ArmSpec` called ``name``."""
        for arm in self.arms:
            if arm.name == name:
                return arm
        raise InputError(f"unknown arm '{name}'; valid arms are: {', '.join(a.name for a in self.arms)}")

    def arm_slice(self, name: str) -> slice:
        """The slice of ``q`` that holds arm ``name``'s joints."""
        start = 0
        for arm in self.arms:
            if arm.name == name:
                return slice(start, start + len(arm.joints))
            start += len(arm.joints)
        raise InputError(f"unknown arm '{name}'; valid arms are: {', '.join(a.name for a in self.arms)}")

    def check_q(self, q: ArrayLike, what: str = "configuration") -> np.ndarray:
        """Return ``q`` as a float vector.

        Raises:
            InputError: if its shape is not (nq,) or it holds NaN or inf.
        """
        arr = np.asarray(q, dtype=float)
        if arr.shape != (self.nq,):
            order = "; ".join(f"{a.name}: {', '.join(a.joints)}" for a in self.arms)
            raise InputError(
                f"{what} has shape {arr.shape}, expected ({self.nq},): one angle per arm joint in the order {order}"
            )
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{what} contains NaN or inf at indices {np.flatnonzero(~np.isfinite(arr)).tolist()}")
        return arr

    def full_q(self, q: ArrayLike) -> np.ndarray:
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
        return joint_ancestors(self.pin_model, joint_id)

    def _collision_pairs(
        self, exclude: tuple[tuple[str, str], ...]
    ) -> tuple[tuple[CollisionPair, ...], tuple[tuple[str, str, str], ...]]:
        valid = {c.name for c in self.capsules}
        explicit = set()
        for a, b in exclude:
            for n in (a, b):
                if n not in valid:
                    raise InputError(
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
        armature: Mapping[str, float] | None = None,
        damping: Mapping[str, float] | None = None,
        name: str | None = None,
        source: Path | None = None,
        mjcf_path: Path | None = None,
        exclude: tuple[tuple[str, str], ...] = (),
        q_reference: np.ndarray | None = None,
    ) -> RobotModel:
        """Load a URDF (``.urdf``) or MJCF (``.xml``) with Pinocchio and attach arm specs.

        Args:
            model_path: The robot file.
            arms: The arm specs.
            armature: Reflected rotor inertia per joint name [kg*m^2], added to
                the model's mass matrix (URDF cannot carry it).
            damping: Viscous damping per joint name [N*m*s/rad], replacing the file's
                (:attr:`joint_damping`).
            name: The display name (default: the file's stem).
            source: The file the model came from (default: ``model_path``).
            mjcf_path: The MuJoCo scene of the same robot, if there is one.
            exclude: Extra capsule pairs (by capsule name) to leave out.
            q_reference: The full configuration of the joints that belong to no arm.

        Raises:
            SpecError: if the file is missing, Pinocchio cannot parse it, or an armature or damping
                names an unknown joint.
        """
        path = Path(model_path)
        if not path.is_file():
            raise SpecError(f"robot model file not found: {path.resolve()}")
        pin_model = _read_model_file(path)
        for jn, value in (armature or {}).items():
            if jn not in pin_model.names:
                raise SpecError(
                    f"armature given for unknown joint '{jn}'; " + closest_names(jn, list(pin_model.names)[1:])
                )
            pin_model.armature[pin_model.joints[pin_model.getJointId(jn)].idx_v] = float(value)
        for jn, value in (damping or {}).items():
            if jn not in pin_model.names:
                raise SpecError(
                    f"damping given for unknown joint '{jn}'; " + closest_names(jn, list(pin_model.names)[1:])
                )
            pin_model.damping[pin_model.joints[pin_model.getJointId(jn)].idx_v] = float(value)
        return cls(
            pin_model,
            arms,
            name=path.stem if name is None else name,
            source=path if source is None else source,
            mjcf_path=mjcf_path,
            exclude=exclude,
            q_reference=q_reference,
        )


def _read_model_file(path: Path) -> pin.Model:
    """The Pinocchio model of a URDF or MJCF file."""
    suffix = path.suffix.lower()
    if suffix not in (".urdf", ".xml", ".mjcf"):
        raise SpecError(f"{path}: unknown model format '{suffix}'; give a .urdf or an MJCF .xml file")
    try:
        if suffix == ".urdf":
            return pin.buildModelFromUrdf(str(path))
        return pin.buildModelFromMJCF(str(path))
    except (RuntimeError, ValueError, OSError) as exc:  # Pinocchio's parsers raise plain RuntimeError / ValueError
        raise SpecError(f"Pinocchio could not load {path}: {exc}") from exc
