"""The one switch between compiled and interpreted math.

Every kernel of the math core is written once, in the numba-compatible subset
of Python, and decorated with :func:`kernel`.  With numba available (the
default) the decorator compiles it with ``cache=True`` so later processes
start quickly; the original function stays reachable as ``.py_func`` and the
tests check that both agree.  Setting ``PMRAC_NO_JIT=1`` runs the same source
uninterpreted (useful with a debugger or a profiler).
"""

from __future__ import annotations

import os

JIT_ENABLED = os.environ.get("PMRAC_NO_JIT", "") not in ("1", "true", "yes")

if JIT_ENABLED:
    from numba import njit as _njit

    def kernel(fn):
        """Compile ``fn`` with numba (nopython, cached, no fastmath)."""
        return _njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)

else:

    def kernel(fn):
        """Interpreted fallback: keep the numba attribute ``py_func``."""
        fn.py_func = fn
        return fn
