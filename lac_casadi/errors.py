"""The project's exception hierarchy.

Every error lac_casadi raises on purpose is a :class:`LacError`; the subclass says what
kind of thing was wrong, so that a fallback catches only what it means:

* :class:`SpecError`: a robot spec, robot description, scenario or weights file (missing,
  malformed, unknown keys, values out of range).
* :class:`InputError`: a value handed to the API or the CLI (a shape, a name, a range).
* :class:`BuildError`: generating, compiling or loading native code (no compiler, a failed
  compile, a cache entry that does not validate, a library that does not match its header).
* :class:`DependencyError`: an optional package or tool that is not installed.
"""

from __future__ import annotations

__all__ = ["BuildError", "DependencyError", "InputError", "LacError", "SpecError", "closest_names"]


class LacError(Exception):
    """Raised for invalid input at a boundary of lac_casadi.

    Every message says what was wrong and how to fix it: it lists the valid
    names, shows the shape it got against the one expected, or names the file
    that could not be read.
    """


class SpecError(LacError, ValueError):
    """A robot spec, description, scenario or weights file is missing or invalid; the message names file and key."""


class InputError(LacError, ValueError):
    """A value given to the API or on the CLI is invalid; the message names it and the valid range or shape."""


class BuildError(LacError, RuntimeError):
    """Generated code could not be built, validated or loaded; the message names the step and the file."""


class DependencyError(LacError, ImportError):
    """An optional package or tool is missing; the message says how to install it."""


def closest_names(name: str, valid: list[str] | tuple[str, ...], limit: int = 60) -> str:
    """Format a list of valid names for an error message, nearest matches first."""
    import difflib

    valid = list(valid)
    near = difflib.get_close_matches(name, valid, n=3)
    shown = ", ".join(valid[:limit]) + (" ..." if len(valid) > limit else "")
    hint = f" Did you mean {', '.join(repr(n) for n in near)}?" if near else ""
    return f"valid names are: {shown}.{hint}"
