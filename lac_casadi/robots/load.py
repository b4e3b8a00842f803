"""Loading a robot: from a robot spec (``specs/*.toml``), a bundled spec's name, or a description.

:func:`load_robot_spec` is the pipeline of one spec: read the file
(:mod:`~lac_casadi.robots.spec`), load the model and its collision geometry
(:mod:`~lac_casadi.robots.urdf`, or Pinocchio's MJCF parser), apply the spec's
dynamics and reference joint values, place or fit the capsules
(:mod:`~lac_casadi.robots.capsules`) and build the MuJoCo scene
(:mod:`~lac_casadi.robots.mjcf`) unless the spec names one. :func:`load_robot`
is the entry point for any of the three ways of naming a robot.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import InputError, SpecError, closest_names
from ..paths import cache_dir, data_dir
from .arms import ArmSpec
from .bundled import bundled_robot_spec
from .capsules import CapsuleFit, fit_capsule, spec_capsules
from .description import load_description
from .mjcf import mjcf_from_model
from .model import RobotModel
from .spec import RobotSpec, example_robot_data_dir, is_robot_spec, read_robot_spec
from .tree import arm_joint_ids, model_name, subtree_links
from .urdf import load_urdf

__all__ = [
    # the names of the old lac_casadi.robot_import, which was this module
    "CapsuleFit",
    "RobotSpec",
    "bundled_robot_names",
    "example_robot_data_dir",
    "fit_capsule",
    "is_robot_spec",
    "load_robot",
    "load_robot_spec",
    "mjcf_from_model",
    "read_robot_spec",
    "robot_spec_path",
]

MIN_ARM_JOINTS = 6  # the flange task is a 6-D pose


def _model_and_geometry(spec: RobotSpec) -> tuple[pin.Model, pin.GeometryModel]:
    suffix = spec.model.suffix.lower()
    if suffix == ".urdf":
        return load_urdf(spec)
    if suffix not in (".xml", ".mjcf"):
        raise SpecError(f"{spec.model}: unknown model format '{suffix}'; give a .urdf or an MJCF .xml file")
    if spec.mounted:
        raise SpecError(f"{spec.path}: mounts need a URDF model; an MJCF cannot be instantiated per arm here")
    try:
        pin_model = pin.buildModelFromMJCF(str(spec.model))
        geom_model = pin.buildGeomFromMJCF(pin_model, str(spec.model), pin.COLLISION)
    except (RuntimeError, ValueError, OSError) as exc:  # Pinocchio's MJCF parser raises plain ValueError
        raise SpecError(f"Pinocchio could not load {spec.model}: {exc}") from None
    arm_joint_ids(pin_model, spec)  # every arm joint exists
    return pin_model, geom_model


def _check_arm_frames(spec: RobotSpec, pin_model: pin.Model) -> None:
    for a in spec.arms:
        for fr in (model_name(spec, a.name, a.base_frame), model_name(spec, a.name, a.flange_frame)):
            if not pin_model.existFrame(fr):
                raise SpecError(
                    f"{spec.path}: arm '{a.name}': unknown frame '{fr}'; "
                    + closest_names(fr, [f.name for f in pin_model.frames])
                )
    for a in spec.arms:
        if len(a.joints) < MIN_ARM_JOINTS:
            raise SpecError(
                f"{spec.path}: arm '{a.name}' has {len(a.joints)} joints; the 6-D flange task needs at least 6"
            )


def _apply_dynamics(spec: RobotSpec, pin_model: pin.Model) -> np.ndarray:
    """Set the spec's armature, damping and torque limits on the model; return the reference configuration.

    The damping goes on the Pinocchio model too (it does not enter Pinocchio's dynamics), so that
    :attr:`RobotModel.joint_damping` is what the spec gives the simulated robot.
    """
    for j, v in spec.armature.items():
        if pin_model.existJointName(j):
            pin_model.armature[pin_model.joints[pin_model.getJointId(j)].idx_v] = v
    for j, v in spec.damping.items():
        if pin_model.existJointName(j):
            pin_model.damping[pin_model.joints[pin_model.getJointId(j)].idx_v] = v
    for j, v in spec.effort.items():
        if not v > 0:
            raise SpecError(f"{spec.path}: [dynamics] effort of '{j}' is {v}; torque limits must be > 0 [N m]")
        if pin_model.existJointName(j):
            pin_model.effortLimit[pin_model.joints[pin_model.getJointId(j)].idx_v] = v
    q_ref = pin.neutral(pin_model)
    for jn, v in spec.reference.items():
        if not pin_model.existJointName(jn):
            raise SpecError(
                f"{spec.path}: [reference] names unknown joint '{jn}'; " + closest_names(jn, list(pin_model.names)[1:])
            )
        q_ref[pin_model.joints[pin_model.getJointId(jn)].idx_q] = v
    return q_ref


def _scene(spec: RobotSpec, pin_model: pin.Model, arms: tuple[ArmSpec, ...], q_ref: np.ndarray, cache: Path) -> Path:
    """The spec's own MuJoCo scene, or one built and kept at ``<cache>/robots/<name>-<hash>/scene.xml``."""
    if spec.mjcf is not None:
        return spec.mjcf
    xml = mjcf_from_model(
        pin_model,
        [j for arm in arms for j in arm.joints],
        [c for arm in arms for c in arm.capsules],
        [k for k, arm in enumerate(arms) for _ in arm.capsules],
        [arm.flange_frame for arm in arms],
        q_ref,
        name=spec.name,
        armature=spec.armature,
        damping=spec.damping,
    )
    digest = hashlib.sha256(xml.encode()).hexdigest()[:16]
    folder = cache / "robots" / f"{spec.name}-{digest}"
    path = folder / "scene.xml"
    if not path.is_file() or path.read_text(encoding="utf-8") != xml:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / "scene.xml.tmp"
        tmp.write_text(xml, encoding="utf-8")
        tmp.replace(path)  # atomic: a reader sees the old scene or the new one, never half of one
    return path


def load_robot_spec(path: str | os.PathLike[str], cache: str | os.PathLike[str] | None = None) -> RobotModel:
    """Load a robot spec: Pinocchio model, capsules (fitted or explicit) and its MuJoCo scene.

    Args:
        path: The robot spec file.
        cache: Where the scene is built when the spec names none; ``None`` means
            :func:`lac_casadi.paths.cache_dir` (``$LAC_CASADI_CACHE`` or ``generated/``).

    The scene is written to ``<cache>/robots/<name>-<hash>/scene.xml`` (reused while the spec
    and model file are unchanged) unless the spec names an ``mjcf`` of its own.

    Returns:
        A :class:`~lac_casadi.robots.model.RobotModel` with ``capsule_report`` (a :class:`CapsuleFit` per
        candidate link), ``home`` (nq,) or ``None``, ``default_gains`` (a dict) and ``spec``.

    Raises:
        SpecError: for anything wrong in the spec or the files it names, naming the file.
    """
    spec = read_robot_spec(path)
    pin_model, geom_model = _model_and_geometry(spec)
    _check_arm_frames(spec, pin_model)
    q_ref = _apply_dynamics(spec, pin_model)
    candidates = subtree_links(pin_model, arm_joint_ids(pin_model, spec))
    per_arm, report = spec_capsules(spec, pin_model, geom_model, candidates)
    arms = tuple(
        ArmSpec(
            a.name,
            tuple(model_name(spec, a.name, j) for j in a.joints),
            model_name(spec, a.name, a.base_frame),
            model_name(spec, a.name, a.flange_frame),
            tuple(per_arm[k]),
        )
        for k, a in enumerate(spec.arms)
    )
    mjcf_path = _scene(spec, pin_model, arms, q_ref, cache_dir(cache))
    home = np.concatenate([spec.home[a.name] for a in spec.arms]) if len(spec.home) == len(spec.arms) else None
    return RobotModel(
        pin_model,
        arms,
        name=spec.name,
        source=spec.model,
        mjcf_path=mjcf_path.resolve(),
        exclude=spec.exclude,
        q_reference=q_ref,
        home=home,
        default_gains=spec.gains,
        capsule_report=report,
        spec=spec,
    )


def bundled_robot_names() -> list[str]:
    """The names of the bundled robot specs (``lac_casadi/data/specs/<name>.toml``), sorted."""
    return sorted(p.stem for p in data_dir("specs").glob("*.toml"))


def robot_spec_path(spec: str | os.PathLike[str]) -> Path:
    """The file of a robot: ``spec`` itself when it is an existing path or looks like one, else a bundled name.

    A plain name (no folder, no suffix) that is not a file here names a bundled spec:
    ``"baxter"`` is ``lac_casadi/data/specs/baxter.toml``.

    Raises:
        SpecError: for a name that is no bundled spec, listing the bundled names.
    """
    path = Path(spec)
    if not path.exists() and path.parent.name in ("specs", "models"):
        # the source tree's specs/ and models/ folders are package data now: an old relative
        # path such as specs/baxter.toml names the bundled file when no such file is here
        bundled = data_dir(path.parent.name) / path.name
        if bundled.is_file():
            return bundled
    if path.exists() or path.suffix or len(path.parts) != 1 or not isinstance(spec, str):
        return path
    bundled = data_dir("specs") / f"{spec}.toml"
    if bundled.is_file():
        return bundled
    raise SpecError(
        f"no robot spec '{spec}': not a file, and not a bundled robot; " + closest_names(spec, bundled_robot_names())
    )


def load_robot(
    spec: str | os.PathLike[str] | None = None,
    *,
    from_mjcf: bool = False,
    cache: str | os.PathLike[str] | None = None,
) -> RobotModel:
    """Load a robot from a robot spec, a bundled spec's name or a description TOML.

    Args:
        spec: A robot spec (``specs/*.toml``), the name of a bundled one (``"baxter"``,
            ``"dual_panda"``, ``"dual_iiwa14"``: see :func:`bundled_robot_names`), or a description
            TOML (``models/*.toml``); ``None`` for the bundled dual iiwa 14 (``specs/dual_iiwa14.toml``).
        from_mjcf: For a description: build the Pinocchio model from its MJCF instead of its URDF.
        cache: Where a spec's MuJoCo scene is built when the spec names none; ``None`` means
            :func:`lac_casadi.paths.cache_dir` (``$LAC_CASADI_CACHE`` or ``generated/``).

    Raises:
        SpecError: for a missing or invalid file, or an unknown bundled name.
        InputError: for ``from_mjcf`` with a robot spec.
    """
    if spec is None and not from_mjcf and bundled_robot_spec().is_file():
        spec = bundled_robot_spec()
    if spec is not None:
        spec = robot_spec_path(spec)
    if spec is not None and spec.suffix == ".toml" and spec.is_file() and is_robot_spec(spec):
        if from_mjcf:
            raise InputError("from_mjcf applies to a description (models/*.toml); a robot spec names its model file")
        return load_robot_spec(spec, cache=cache)
    desc = load_description(spec)
    arms = desc.arm_specs()
    armature = {jn: a for arm in arms for jn, a in zip(arm.joints, desc.arm.armature)}
    damping = {jn: b for arm in arms for jn, b in zip(arm.joints, desc.arm.damping)}
    return RobotModel.load(
        desc.mjcf if from_mjcf else desc.urdf,
        arms,
        armature=armature,
        damping=damping,
        name=desc.name,
        mjcf_path=desc.mjcf,
        exclude=desc.exclude,
    )
