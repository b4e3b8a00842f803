"""The project's single exception hierarchy."""

from __future__ import annotations

__all__ = ["LacError"]


class LacError(Exception):
    """Raised for invalid input at a boundary of lac_casadi.

    Every message says what was wrong and how to fix it: it lists the valid
    names, shows the shape it got against the one expected, or names the file
    that could not be read.
    """


def closest_names(name: str, valid: list[str] | tuple[str, ...], limit: int = 60) -> str:
    """Format a list of valid names for an error message, nearest matches first."""
    import difflib

    valid = list(valid)
    near = difflib.get_close_matches(name, valid, n=3)
    shown = ", ".join(valid[:limit]) + (" ..." if len(valid) > limit else "")
    hint = f" Did you mean {', '.join(repr(n) for n in near)}?" if near else ""
    return f"valid names are: {shown}.{hint}"
