"""Old module paths of the flat layout, kept importable.

Before the package was grouped by pipeline stage, its modules sat at the top level
(``lac_casadi.model``, ``lac_casadi.runtime``, ...). Importing one of those names still
works: a meta-path finder hands out the module at its new place, so that
``lac_casadi.model.load_robot is lac_casadi.robots.model.load_robot``.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
from collections.abc import Sequence

__all__ = ["MOVED", "install"]

# old dotted name -> new dotted name
MOVED: dict[str, str] = {
    "lac_casadi.robot_spec": "lac_casadi.robots.spec",
    "lac_casadi.model": "lac_casadi.robots",
    "lac_casadi.robot_import": "lac_casadi.robots.load",
    "lac_casadi.robot_files": "lac_casadi.robots.bundled",
    "lac_casadi.symbolic_model": "lac_casadi.symbolic.kinematics",
    "lac_casadi.controller": "lac_casadi.control.impedance",
    "lac_casadi.runtime": "lac_casadi.sim.simulate",
    "lac_casadi.peers": "lac_casadi.sim.peers",
    "lac_casadi.trajectory": "lac_casadi.tasks.trajectory",
    "lac_casadi.scenarios": "lac_casadi.tasks.scenarios",
    "lac_casadi.bench": "lac_casadi.experiments.bench",
    "lac_casadi.compare": "lac_casadi.experiments.compare",
    "lac_casadi.reliability": "lac_casadi.experiments.reliability",
    "lac_casadi.plots": "lac_casadi.viz.plots",
    "lac_casadi.visual": "lac_casadi.viz.viewer",
    "lac_casadi.codegen.loader": "lac_casadi.codegen.registry",
    "lac_casadi.codegen.loop": "lac_casadi.codegen.loop_lib",
}


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        return importlib.import_module(self.target)

    def exec_module(self, module: types.ModuleType) -> None:
        """The module is already executed at its new place."""


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: types.ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _AliasFinder())
