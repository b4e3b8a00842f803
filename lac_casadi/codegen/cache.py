"""The hash-addressed cache of compiled code, shared by the generated solvers and the compiled loop.

A cache entry is a folder ``<out>/<name>-<hash>/``: the sources, the compiled library,
``build.log`` and ``meta.json``. The hash (:func:`settings_digest`) covers everything
that changes the compiled code. An entry is built in a hidden staging folder
(:func:`staging_folder`) and renamed into place with ``meta.json`` written last
(:func:`install_entry`), so a half-written build never looks valid. On every load
the SHA-256 of each file is checked against ``meta.json`` (:func:`validate_entry`),
so a stale, corrupt or tampered entry is rebuilt, never loaded.

``out=None`` everywhere means :func:`lac_casadi.paths.cache_dir`: ``$LAC_CASADI_CACHE``
when it is set, else ``generated/``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ..errors import BuildError
from ..paths import cache_dir

__all__ = [
    "FORMAT",
    "compiler_identity",
    "cpu_identity",
    "file_sha256",
    "install_entry",
    "model_file_sha256",
    "reusable_entry",
    "settings_digest",
    "staging_folder",
    "validate_entry",
]

# The layout of meta.json; an entry written with another one is rebuilt.
FORMAT = 1
# Hex digits of the settings hash in a folder name.
HASH_DIGITS = 16


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_file_sha256(source: str | os.PathLike[str] | None) -> str:
    """SHA-256 of a robot's model file (that of no bytes when there is no file)."""
    data = Path(source).read_bytes() if source and Path(source).is_file() else b""
    return hashlib.sha256(data).hexdigest()


def compiler_identity(cc: str) -> str:
    """The first line of ``cc --version`` (the compiler's name and version), or ``cc`` itself.

    Raises:
        BuildError: the compiler cannot be run.
    """
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=False)
    except OSError as exc:
        raise BuildError(f"cannot run the C compiler {cc}: {exc}") from exc
    text = out.stdout or out.stderr
    return text.splitlines()[0].strip() if text else cc


def cpu_identity() -> str:
    """The CPU model and instruction-set flags (what ``-march=native`` compiles for)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    fields = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "flags", "Features", "CPU part") and key not in fields:
            fields[key] = value.strip()
    return f"{platform.machine()} " + " | ".join(f"{k}: {v}" for k, v in sorted(fields.items()))


def settings_digest(settings: dict[str, Any]) -> str:
    """The 16-hex-digit hash of an entry's settings (JSON with sorted keys)."""
    blob = json.dumps(settings, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:HASH_DIGITS]


def validate_entry(directory: Path, expected_hash: str | None = None) -> tuple[dict | None, str]:
    """Check a cache entry: (meta, "ok") if every file matches its recorded SHA-256, else (None, reason)."""
    meta_path = directory / "meta.json"
    if not meta_path.is_file():
        return None, "no meta.json (build incomplete)"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (ValueError, OSError) as exc:
        return None, f"meta.json unreadable ({exc})"
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or "files" not in meta:
        return None, "meta.json has an unknown format"
    if expected_hash is not None and meta.get("hash") != expected_hash:
        return None, f"meta.json hash {meta.get('hash')!r} does not match {expected_hash!r}"
    if not directory.name.endswith("-" + str(meta.get("hash"))):
        return None, "folder name does not match meta.json hash"
    for fname, digest in meta["files"].items():
        path = directory / fname
        if not path.is_file():
            return None, f"{fname} is missing"
        if file_sha256(path) != digest:
            return None, f"{fname} does not match its recorded SHA-256 (modified or corrupt)"
    return meta, "ok"


def reusable_entry(final: Path, digest: str, say: Callable[[str], None]) -> dict | None:
    """The meta of ``final`` if it is a valid entry for ``digest``; else ``None``, an invalid entry removed."""
    if not final.exists():
        return None
    meta, why = validate_entry(final, digest)
    if meta is not None:
        return meta
    say(f"rebuilding {final}: {why}")
    shutil.rmtree(final)
    return None


def staging_folder(out: str | os.PathLike[str] | None, final_name: str) -> Path:
    """A new, empty hidden folder in the cache where an entry is built before it is installed.

    Its name is unique to this process and thread, so concurrent builds never share one.
    """
    root = cache_dir(out)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{final_name}.tmp{os.getpid()}-{threading.get_ident()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def install_entry(tmp: Path, final: Path, meta: dict[str, Any], files: Iterable[str]) -> dict[str, Any]:
    """Record the SHA-256 of ``files`` in ``meta``, write ``tmp/meta.json`` last, and rename ``tmp`` to ``final``.

    An entry at ``final`` (built concurrently by another process) is replaced.

    Returns:
        The meta written (``meta`` with its ``format`` and ``files``).
    """
    meta = {"format": FORMAT, **meta, "files": {f: file_sha256(tmp / f) for f in files}}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=str), encoding="utf-8")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return meta
