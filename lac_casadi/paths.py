"""Where lac_casadi finds its bundled data and keeps its build cache.

The bundled robot descriptions, specs and scenarios are package data under
``lac_casadi/data/``; they are found through :mod:`importlib.resources`, so a
wheel install works from any folder. Generated solvers go to a cache folder:
``generated/`` under the current folder unless ``LAC_CASADI_CACHE`` names another.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

__all__ = [
    "CACHE_ENV",
    "DEFAULT_CACHE",
    "cache_dir",
    "data_dir",
    "package_root",
    "source_digest",
]

CACHE_ENV = "LAC_CASADI_CACHE"
DEFAULT_CACHE = "generated"


def package_root() -> Path:
    """The folder of the installed ``lac_casadi`` package."""
    return Path(str(resources.files("lac_casadi")))


def data_dir(kind: str = "") -> Path:
    """The bundled data folder, or one of its sub-folders (``models``, ``specs``, ``scenarios``)."""
    return package_root() / "data" / kind if kind else package_root() / "data"


def cache_dir(out: str | os.PathLike[str] | None = None) -> Path:
    """The cache folder of generated code.

    Args:
        out: A folder the caller names; ``None`` means ``$LAC_CASADI_CACHE`` when it is set,
            else ``generated/`` under the current folder.
    """
    if out is not None:
        return Path(out)
    return Path(os.environ.get(CACHE_ENV) or DEFAULT_CACHE)


def source_digest(subpackages: Iterable[str], suffixes: tuple[str, ...] = (".py", ".c", ".h")) -> str:
    """SHA-256 over the project sources that shape generated code.

    Every file with one of ``suffixes`` under each named sub-package is hashed, by relative
    path and content, in sorted order, so that a moved or edited source gives a new cache key.
    """
    root = package_root()
    digest = hashlib.sha256()
    for sub in subpackages:
        base = root / sub
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.suffix in suffixes)
        for path in files:
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()
