"""The one switch between compiled and interpreted math.

Every kernel of the math core is written once, in the numba-compatible subset
of Python, and decorated with :func:`kernel`.  With numba available (the
default) the decorator compiles it with ``cache=True`` so later processes
start quickly; the original function stays reachable as ``.py_func`` and the
tests check that both agree.  Setting ``PMRAC_NO_JIT=1`` runs the same source
interpreted (useful with a debugger or a profiler, or on a companion computer
without numba: the control step then takes ~0.15 ms instead of ~1 µs, still
far inside a 250 Hz loop, and the process needs about a third of the memory).
Without numba installed the kernels run interpreted as well, after a one-line
notice on stderr.

numba's on-disk cache is keyed per file, so a cached kernel that inlines a
kernel from another file — or reads a constant such as a layout offset from
another module — would not notice that file changing.  The cache therefore
lives in a directory named after a hash of *every* Python source of the
project (``pmrac_mav/`` and ``sitl/``; ``$PMRAC_CACHE_DIR``, default
``~/.cache/pmrac-mav/numba-<hash>``): any source change starts a fresh,
consistent cache.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

_NO_JIT_REQUESTED = os.environ.get("PMRAC_NO_JIT", "") in ("1", "true", "yes")
_SOURCE_PACKAGES = ("pmrac_mav", "sitl")

if not _NO_JIT_REQUESTED:
    try:
        import numba
        from numba import njit as _njit
    except ImportError:
        numba = None
        print("pmrac-mav: numba is not installed; running the kernels interpreted "
              "(pip install numba for ~100x faster steps)", file=sys.stderr)
else:
    numba = None

JIT_ENABLED = numba is not None


def _source_root() -> Path:
    return Path(__file__).resolve().parent.parent


def source_files(root: Path | None = None) -> list[Path]:
    """Every Python source a kernel can depend on: all ``.py`` files of the packages, sorted."""
    root = _source_root() if root is None else root
    files = []
    for pkg in _SOURCE_PACKAGES:
        d = root / pkg
        if d.is_dir():
            files.extend(p for p in d.rglob("*.py") if "__pycache__" not in p.parts)
    return sorted(files)


def source_hash(root: Path | None = None) -> str:
    """Hash (16 hex digits) of the paths and contents of :func:`source_files`."""
    root = _source_root() if root is None else root
    h = hashlib.sha256()
    for p in source_files(root):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def cache_dir(root: Path | None = None) -> Path:
    base = os.environ.get("PMRAC_CACHE_DIR")
    if base is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        base = str(Path(xdg) / "pmrac-mav")
    return Path(base) / f"numba-{source_hash(root)}"


_CACHE_DIR: Path | None = None


def is_cached(fn) -> bool:
    """True if compiled code of kernel ``fn`` is in the on-disk cache (or nothing needs compiling)."""
    if not JIT_ENABLED or _CACHE_DIR is None:
        return True
    py = getattr(fn, "py_func", fn)
    stem = Path(py.__code__.co_filename).stem
    pattern = f"{stem}.{py.__name__}-*.nbi"
    return any(True for _ in _CACHE_DIR.rglob(pattern))


if JIT_ENABLED:
    try:
        _dir = cache_dir()
        _dir.mkdir(parents=True, exist_ok=True)
        numba.config.CACHE_DIR = str(_dir)
        _CACHE_DIR = _dir
    except OSError:  # read-only home: numba falls back to its own locations
        pass

    def kernel(fn):
        """Compile ``fn`` with numba (nopython, cached, no fastmath)."""
        return _njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)

else:

    def kernel(fn):
        """Interpreted fallback: keep the numba attribute ``py_func``."""
        fn.py_func = fn
        return fn
