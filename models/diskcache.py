"""Results worth keeping between processes, on disk: text named by the SHA-256 of everything it depends on.

A command that starts a process pays for work whose result depends only on code and inputs that rarely change:
composing the MuJoCo model (``sim.model``), the steering limits of a sweep's grid (``healing.sweep``). Like
numba's cache of the compiled step loop, such text is kept in the package's ``__pycache__`` (``CACHE_ROOT``),
named by the hash of its *key parts*: the source of every module the result depends on, the inputs' repr, and
the versions of the libraries that compute it. A folder that cannot be written is no error (the result is
computed every time); a file that does not load (damaged, or edited) is computed again and replaced.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

CACHE_ROOT = Path(__file__).resolve().parent / "__pycache__" / "velheal-cache"


def source(path: str | Path) -> str:
    """A module's source text (``module.__file__``), as a key part."""
    return Path(path).read_text(encoding="utf-8")


def cached(namespace: str, key_parts: Iterable[str], make: Callable[[], str], load: Callable[[str], T]) -> T:
    """``load(text)`` of the text kept under ``namespace`` for ``key_parts``; computed by ``make()`` and kept when
    there is none, or when ``load`` raises ``ValueError`` on what is there."""
    from velheal.atomic import write_text

    key = hashlib.sha256("\n\x00".join(key_parts).encode("utf-8")).hexdigest()
    path = CACHE_ROOT / namespace / f"{key}.txt"
    try:
        return load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        pass
    text = make()
    value = load(text)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, text)
    except OSError:
        pass
    return value


__all__ = ["CACHE_ROOT", "cached", "source"]
