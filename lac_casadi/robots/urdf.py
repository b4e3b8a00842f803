"""A URDF robot spec as a Pinocchio model and its collision geometry.

The model file is read as XML first: mesh URIs (``package://``, ``file://``,
relative) become absolute paths, visuals whose mesh cannot be found are dropped
(the simulation needs none), and with mounted arms the file is instantiated
once per arm under a common ``world`` link, every name prefixed ``<arm>_``.
A collision mesh that cannot be read is removed; when a link moved by an arm
needed it for capsule fitting, loading stops with a message saying how to fix it.
"""

from __future__ import annotations

import copy
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from ..errors import SpecError
from .spec import RobotSpec, resolve_uri
from .tree import arm_joint_ids, subtree_links

__all__ = ["combined_urdf", "load_urdf"]


def _urdf_root(spec: RobotSpec) -> ET.Element:
    try:
        root = ET.parse(spec.model).getroot()
    except ET.ParseError as exc:
        raise SpecError(f"{spec.model}: not valid XML ({exc})") from None
    if root.tag != "robot":
        raise SpecError(f"{spec.model}: not a URDF (root element <{root.tag}>, expected <robot>)")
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
                except SpecError:
                    if tag == "visual":
                        link.remove(elem)  # an unresolved collision mesh is reported by _drop_unreadable


def _prefixed(root: ET.Element, prefix: str) -> ET.Element:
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
        raise SpecError(f"the URDF has {len(roots)} root links ({roots}); it must be one tree")
    return roots[0]


def combined_urdf(spec: RobotSpec) -> ET.Element:
    """The URDF to load: the model file, or one prefixed instance per mounted arm on a common world link."""
    base = _urdf_root(spec)
    _resolve_meshes(base, spec)
    if not spec.mounted:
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


def _mesh_problem(mesh: ET.Element) -> str | None:
    """Why a collision mesh cannot be used, or None when coal reads it."""
    p = Path(mesh.get("filename", ""))
    if not p.is_file():
        return f"file not found: {mesh.get('filename')}"
    try:
        scale = mesh.get("scale")
        s = np.array([float(x) for x in scale.split()]) if scale else np.ones(3)
        coal.MeshLoader().load(str(p), s)
    except (RuntimeError, ValueError, OSError) as exc:  # coal's loader raises plain ValueError / RuntimeError
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return f"{p} cannot be read ({why})"
    return None


def _drop_unreadable(root: ET.Element, spec: RobotSpec, relevant: set[str]) -> None:
    """Remove collision meshes that cannot be read; a link that needed one is reported."""
    explicit = {c.link for c in spec.explicit}
    for link in root.findall("link"):
        lname = link.get("name")
        base_name = lname.split("_", 1)[1] if spec.mounted and "_" in lname else lname
        for coll in link.findall("collision"):
            mesh = coll.find("geometry/mesh")
            problem = None if mesh is None else _mesh_problem(mesh)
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
                raise SpecError(
                    f"{spec.path}: link '{lname}': its collision mesh is unreadable: {problem}. Fix the file, "
                    f'or give the link an explicit capsule ([[capsules.explicit]] link = "{base_name}"), '
                    "or list it in [capsules] skip"
                )


def load_urdf(spec: RobotSpec) -> tuple[pin.Model, pin.GeometryModel]:
    """The Pinocchio model and collision geometry of a URDF spec (mounted arms combined into one model).

    Raises:
        SpecError: the file is not a URDF Pinocchio can load, an arm names an unknown joint, or a
            collision mesh a fitted capsule needs cannot be read.
    """
    root = combined_urdf(spec)
    try:
        pin_model = pin.buildModelFromXML(ET.tostring(root, encoding="unicode"))
    except (RuntimeError, ValueError) as exc:  # Pinocchio's URDF parser raises plain ValueError / RuntimeError
        raise SpecError(f"Pinocchio could not load {spec.model}: {exc}") from None
    relevant = set(subtree_links(pin_model, arm_joint_ids(pin_model, spec)))
    _drop_unreadable(root, spec, relevant)
    text = ET.tostring(root, encoding="unicode")
    package_dirs = [str(p) for p in spec.package_dirs]
    try:
        with warnings.catch_warnings():  # Pinocchio warns that package dirs come twice; they do not
            warnings.simplefilter("ignore")
            geom_model = pin.buildGeomFromUrdfString(pin_model, text, pin.COLLISION, package_dirs)
    except (RuntimeError, ValueError, OSError) as exc:  # Pinocchio / coal raise plain RuntimeError / ValueError
        raise SpecError(f"{spec.model}: Pinocchio could not build the collision geometry: {exc}") from None
    return pin_model, geom_model
