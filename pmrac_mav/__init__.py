"""pmrac-mav: predictor-based MRAC with adaptive control allocation for PX4 multirotors.

``__version__`` is the installed distribution's version (``importlib.metadata``);
a source tree that is not installed reports ``0+unknown``.
"""

from __future__ import annotations


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover - always present on Python >= 3.8
        return "0+unknown"
    try:
        return version("pmrac-mav")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()
