"""Robots: a :class:`RobotModel` from a robot spec, a bundled spec's name or a description.

The stage's modules, in the order the data flows through them:

* :mod:`~lac_casadi.robots.arms`: what one arm is (joints, frames, capsules);
* :mod:`~lac_casadi.robots.spec`: robot spec files (``specs/*.toml``), parsed and checked;
* :mod:`~lac_casadi.robots.description`: the bundled dual iiwa 14's description (``models/*.toml``);
* :mod:`~lac_casadi.robots.urdf`: a URDF spec as a Pinocchio model and collision geometry;
* :mod:`~lac_casadi.robots.tree`: which joints and links each arm moves;
* :mod:`~lac_casadi.robots.capsules`: explicit capsules placed, the others fitted;
* :mod:`~lac_casadi.robots.model`: :class:`RobotModel`, the checked result;
* :mod:`~lac_casadi.robots.mjcf`: the MuJoCo scene of a spec's robot;
* :mod:`~lac_casadi.robots.bundled`: the bundled robot's generated URDF, MJCF and spec;
* :mod:`~lac_casadi.robots.load`: :func:`load_robot`, the entry point.
"""

from .arms import ArmSpec, Capsule
from .bundled import bundled_robot_spec, write_model_files
from .capsules import CapsuleFit, capsule_volume, fit_capsule, link_collision_points
from .description import DualArmDescription, bundled_spec_path, load_description
from .load import bundled_robot_names, load_robot, load_robot_spec, robot_spec_path
from .mjcf import mjcf_from_model
from .model import CollisionPair, RobotModel
from .spec import RobotSpec, example_robot_data_dir, is_robot_spec, read_robot_spec, resolve_uri
from .tree import SUPPORTED_JOINTS, JointKind, joint_kind

__all__ = [
    "SUPPORTED_JOINTS",
    "ArmSpec",
    "Capsule",
    "CapsuleFit",
    "CollisionPair",
    "DualArmDescription",
    "JointKind",
    "RobotModel",
    "RobotSpec",
    "bundled_robot_names",
    "bundled_robot_spec",
    "bundled_spec_path",
    "capsule_volume",
    "example_robot_data_dir",
    "fit_capsule",
    "is_robot_spec",
    "joint_kind",
    "link_collision_points",
    "load_description",
    "load_robot",
    "load_robot_spec",
    "mjcf_from_model",
    "read_robot_spec",
    "resolve_uri",
    "robot_spec_path",
    "write_model_files",
]
