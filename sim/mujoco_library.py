"""The MuJoCo shared library that the Python bindings ship, found on any platform.

Its file name differs by platform and version (``libmujoco.so.4.0.1`` on Linux, ``libmujoco.4.0.1.dylib`` on
macOS, ``mujoco.dll`` on Windows): it is looked up by pattern next to the ``mujoco`` package.
"""

from __future__ import annotations

from pathlib import Path

PATTERNS = ("libmujoco.so*", "libmujoco*.dylib", "mujoco*.dll")


def mujoco_library(folder: str | Path | None = None) -> str:
    """Path of the MuJoCo shared library in ``folder`` (default: the installed ``mujoco`` package's folder).
    Several matches (a versioned file and its link): the shortest name, then the first in sort order."""
    if folder is None:
        import mujoco

        folder = Path(mujoco.__file__).parent
    folder = Path(folder)
    found = sorted({p for pattern in PATTERNS for p in folder.glob(pattern)}, key=lambda p: (len(p.name), p.name))
    if not found:
        raise FileNotFoundError(f"no MuJoCo shared library ({', '.join(PATTERNS)}) in {folder}")
    return str(found[0])


__all__ = ["PATTERNS", "mujoco_library"]
