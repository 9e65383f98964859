"""Find a vehicle, controller or scenario file by name or by path.

The package ships its configuration files (``pmrac_mav/data/{vehicles,
controllers,scenarios}``, read through :mod:`importlib.resources`, so they are
found in an installed wheel as well as in a checkout).  Wherever the command
line takes such a file, it takes either a path or a bare name::

    pmrac-mav sim hover                     # the bundled scenarios/hover.toml
    pmrac-mav sim ./my_scenario.toml        # a file
    pmrac-mav run --vehicle my_quad         # ~/.config/pmrac-mav/vehicles/my_quad.toml, if present

Search order for ``VALUE`` of kind ``K`` (``vehicles``, ``controllers`` or
``scenarios``):

1. ``VALUE`` as a path, if that file exists (relative to the current directory);
2. ``DIR/K/VALUE[.toml]`` for every ``DIR`` in ``$PMRAC_MAV_CONFIG``
   (``os.pathsep``-separated, first match wins);
3. ``$XDG_CONFIG_HOME/pmrac-mav/K/VALUE[.toml]`` (default ``~/.config/pmrac-mav``);
4. the bundled ``K/VALUE[.toml]``.

Steps 2–4 apply to bare names only (no directory part), with one exception
kept so the repository's documented commands work from any directory: a
relative path of the form ``configs/K/NAME.toml`` that does not exist falls
back to the bundled file of that name.  A file that is not found is a
:class:`~pmrac_mav.config.schema.ConfigError` listing where it was looked for.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

KINDS = ("vehicles", "controllers", "scenarios", "campaigns")
DEFAULT_VEHICLE = "px4_sih_quadx"
ENV_CONFIG = "PMRAC_MAV_CONFIG"


def data_dir() -> Path:
    """The bundled configuration directory (a real directory: the package is installed unzipped)."""
    return Path(str(resources.files("pmrac_mav") / "data"))


def user_dirs() -> list[Path]:
    """The user's configuration directories, in search order ($PMRAC_MAV_CONFIG, then XDG)."""
    dirs = [Path(d).expanduser() for d in os.environ.get(ENV_CONFIG, "").split(os.pathsep) if d]
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    dirs.append(Path(xdg) / "pmrac-mav")
    return dirs


def bundled(kind: str) -> list[str]:
    """Names (file stems) of the bundled files of ``kind``, sorted."""
    _check_kind(kind)
    d = data_dir() / kind
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def find(kind: str, value: str | os.PathLike) -> Path:
    """The file ``value`` names (module docstring for the search order), as an absolute path."""
    from .config.schema import ConfigError

    _check_kind(kind)
    text = os.fspath(value)
    if not text:
        raise ConfigError(None, kind[:-1], "empty file name")
    path = Path(text).expanduser()
    if path.is_file():
        return path.resolve()
    looked = [str(path)]
    name = None
    if len(path.parts) == 1 and text not in (".", ".."):
        name = path.name
    elif (not path.is_absolute() and len(path.parts) == 3 and path.parts[0] == "configs"
          and path.parts[1] == kind):
        name = path.name
    if name is not None:
        names = [name] if name.endswith(".toml") else [name, name + ".toml"]
        roots = [d / kind for d in user_dirs()] + [data_dir() / kind]
        if len(path.parts) == 3:  # configs/K/NAME.toml: the bundled file only
            roots = roots[-1:]
        for root in roots:
            for n in names:
                cand = root / n
                if cand.is_file():
                    return cand.resolve()
            looked.append(str(root / names[-1]))
    hint = ""
    if name is not None:
        avail = bundled(kind)
        if avail:
            hint = f"; bundled {kind}: {', '.join(avail)}"
    raise ConfigError(text, "<file>", f"no such file (looked for {', '.join(looked)}){hint}")


def find_vehicle(value: str | os.PathLike | None = None) -> Path:
    """A vehicle file by name or path; ``None`` is the default vehicle (PX4 SIH quad-X)."""
    return find("vehicles", DEFAULT_VEHICLE if value is None else value)


def find_controller(value: str | os.PathLike) -> Path:
    return find("controllers", value)


def find_scenario(value: str | os.PathLike) -> Path:
    return find("scenarios", value)


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown configuration kind {kind!r} (one of {', '.join(KINDS)})")


__all__ = ["KINDS", "DEFAULT_VEHICLE", "ENV_CONFIG", "data_dir", "user_dirs", "bundled", "find",
           "find_vehicle", "find_controller", "find_scenario"]
