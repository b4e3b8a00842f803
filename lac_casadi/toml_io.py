"""The one TOML reader of lac_casadi: every file error names the file and what to fix."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from .errors import SpecError

__all__ = ["is_toml_table", "read_toml"]


def read_toml(path: str | os.PathLike[str], what: str = "file") -> dict[str, Any]:
    """The parsed TOML file.

    Args:
        path: The file.
        what: What the file is, for the message ("robot spec", "scenario", ...).

    Raises:
        SpecError: the file is missing, is not UTF-8 text, or is not valid TOML (the message
            gives the line and column of the syntax error).
    """
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{what} not found: {path}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: {what} is not a UTF-8 text file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: {what} is not valid TOML ({exc}); fix the syntax at the position shown") from None


def is_toml_table(path: str | os.PathLike[str], table: str, key: str | None = None) -> bool:
    """True when ``path`` parses as TOML with a ``[table]`` (holding ``key`` when given); False otherwise."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    sub = data.get(table)
    return isinstance(sub, dict) and (key is None or key in sub)
