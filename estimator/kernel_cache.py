"""Where numba keeps the compiled kernels: one directory per version of their sources.

numba's own cache checks only the file of the function it compiled. A kernel that calls
one in another file (the feed's kernel calls the EKF cycle, which calls the Kane model)
keeps loading the machine code built against that callee's old source after the callee
changed: after a ``git pull`` the estimator would silently run the previous arithmetic
(seen on 2026-12-17: a Monte Carlo reproduced the encoder NIS of the code before the last
change to ``ekf_cycle``). So every kernel module imports ``njit`` from here, which first
points numba's cache at ``<root>/.numba-cache/<digest>``, the digest taken over the source
of every module of the project that caches kernels (those that contain ``cache=True``):
any edit of any of them starts an empty directory, and older ones are removed.

``NUMBA_CACHE_DIR`` set in the environment is left alone (the user's choice, and their
duty to clear). Where the project's directory is read-only (an installed package), the
cache goes to ``$XDG_CACHE_HOME/krang-hw`` (``~/.cache/krang-hw``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import numba
from numba import njit

__all__ = ["cache_dir", "njit", "sources_digest"]

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimator", "krang_hw", "replay")
_MARK = b"cache=True"


def sources_digest(root: Path = ROOT) -> str:
    """16 hex digits of SHA-256 over the path and bytes of every kernel module (sorted)."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            data = p.read_bytes()
            if _MARK in data:
                h.update(p.relative_to(root).as_posix().encode() + b"\0" + data)
    return h.hexdigest()[:16]


def _writable_base() -> Path:
    base = ROOT / ".numba-cache"
    try:
        base.mkdir(exist_ok=True)
        with tempfile.TemporaryFile(dir=base):
            pass
        return base
    except OSError:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        return Path(xdg) / "krang-hw"


def cache_dir() -> Path | None:
    """The directory numba caches this version's kernels in (None: NUMBA_CACHE_DIR rules)."""
    return _DIR


def _configure() -> Path | None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    base = _writable_base()
    here = base / sources_digest()
    here.mkdir(parents=True, exist_ok=True)
    for old in base.iterdir():  # other versions' kernels: never loaded again
        if old.is_dir() and old != here:
            shutil.rmtree(old, ignore_errors=True)
    numba.config.CACHE_DIR = str(here)  # read when each @njit(cache=True) is declared
    return here


_DIR = _configure()
