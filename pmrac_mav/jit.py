"""The one switch between compiled and interpreted math.

Every kernel of the math core is written once, in the numba-compatible subset
of Python, and decorated with :func:`kernel`.  With numba available (the
default) the decorator compiles it with ``cache=True`` so later processes
start quickly; the original function stays reachable as ``.py_func`` and the
tests check that both agree.  Setting ``PMRAC_NO_JIT=1`` runs the same source
interpreted (useful with a debugger or a profiler).

numba's on-disk cache is keyed per file, so a cached kernel that inlines a
kernel from another file would not notice that file changing.  The cache
therefore lives in a directory named after a hash of all the project's
sources (``$PMRAC_CACHE_DIR``, default ``~/.cache/pmrac-mav/numba-<hash>``):
any source change starts a fresh, consistent cache.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

JIT_ENABLED = os.environ.get("PMRAC_NO_JIT", "") not in ("1", "true", "yes")


def _source_hash() -> str:
    """Hash of every source file that holds compiled kernels (and of this file)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in ("pmrac_mav", "sitl"):
        for p in sorted((root / pkg).rglob("*.py")):
            data = p.read_bytes()
            if b"@kernel" in data or p.name == "jit.py":
                h.update(p.relative_to(root).as_posix().encode())
                h.update(data)
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("PMRAC_CACHE_DIR")
    if base is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        base = str(Path(xdg) / "pmrac-mav")
    return Path(base) / f"numba-{_source_hash()}"


if JIT_ENABLED:
    import numba
    from numba import njit as _njit

    try:
        _dir = cache_dir()
        _dir.mkdir(parents=True, exist_ok=True)
        numba.config.CACHE_DIR = str(_dir)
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
