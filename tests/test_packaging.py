"""Packaging: every bundled file ships in the wheel, the metadata holds, no Python 3.11-only code.

The wheel itself is built and installed into a fresh virtual environment by
``.ci/run`` (it needs the network for the build backend); these checks are the
fast, offline part.
"""

from __future__ import annotations

import ast
import fnmatch
import sys

import pytest

from conftest import ROOT

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SOURCES = sorted(p for pkg in ("pmrac_mav", "sitl") for p in (ROOT / pkg).rglob("*.py")
                 if "__pycache__" not in p.parts)


def test_every_bundled_data_file_matches_the_package_data_globs():
    globs = PYPROJECT["tool"]["setuptools"]["package-data"]["pmrac_mav"]
    pkg = ROOT / "pmrac_mav"
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "data").rglob("*")
             if p.is_file() and p.name != "README.md" and "__pycache__" not in p.parts]
    assert any(f.startswith("data/scenarios/") for f in files) and "data/vehicles/px4_sih_quadx.toml" in files
    missing = [f for f in files if not any(fnmatch.fnmatchcase(f, g) and f.count("/") == g.count("/")
                                           for g in globs)]
    assert not missing, f"not shipped in the wheel (add a package-data glob): {missing}"


def test_metadata():
    proj = PYPROJECT["project"]
    assert proj["requires-python"] == ">=3.10"
    deps = proj["dependencies"]
    assert any(d.startswith("pyserial") for d in deps)
    assert any(d.startswith("tomli") and "python_version < '3.11'" in d for d in deps)
    pymavlink = next(d for d in deps if d.startswith("pymavlink"))
    assert "<" in pymavlink, "pymavlink needs an upper bound (its generated API changes between minors)"
    assert "pyulog" in " ".join(proj["optional-dependencies"]["ulog"])


def test_resources_find_every_bundled_file_by_name():
    from pmrac_mav import resources

    for kind in resources.KINDS:
        names = resources.bundled(kind)
        assert names, kind
        for n in names:
            assert resources.find(kind, n).is_file()
    assert resources.find_vehicle().name == "px4_sih_quadx.toml"


# names that exist only from Python 3.11 on (module -> attributes); plain builtins separately
PY311_ONLY = {
    "typing": {"Self", "LiteralString", "Never", "assert_never", "assert_type", "reveal_type",
               "dataclass_transform", "Required", "NotRequired", "TypeVarTuple", "Unpack",
               "get_overloads", "clear_overloads"},
    "datetime": {"UTC"},
    "enum": {"StrEnum", "ReprEnum", "verify", "member", "nonmember", "global_enum", "EnumCheck",
             "FlagBoundary", "property"},
    "asyncio": {"TaskGroup", "timeout", "timeout_at", "Runner", "Timeout"},
    "contextlib": {"chdir"},
    "hashlib": {"file_digest"},
    "operator": {"call"},
    "inspect": {"getmembers_static", "markcoroutinefunction"},
}
PY311_BUILTINS = {"ExceptionGroup", "BaseExceptionGroup"}
PY311_MODULES = {"tomllib", "wsgiref.types"}


def _guarded(node, parents) -> bool:
    """Inside ``if sys.version_info >= (3, 11):`` (or its else) or a try/except ImportError."""
    for p in parents:
        if isinstance(p, ast.If) and "version_info" in ast.unparse(p.test):
            return True
        if isinstance(p, ast.Try) and any("ImportError" in ast.unparse(h.type or ast.Name("x"))
                                          for h in p.handlers):
            return True
    return False


def _walk(tree):
    stack = [(tree, [])]
    while stack:
        node, parents = stack.pop()
        yield node, parents
        for child in ast.iter_child_nodes(node):
            stack.append((child, parents + [node]))


@pytest.mark.parametrize("path", SOURCES + sorted((ROOT / "tests").glob("*.py")),
                         ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_python311_only_syntax_or_stdlib(path):
    src = path.read_text(encoding="utf-8")
    tree = ast.parse(src, filename=str(path), feature_version=(3, 10))  # except* etc. fail here
    bad = []
    aliases = {}
    for node, parents in _walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                aliases[a.asname or a.name] = a.name
                if a.name in PY311_MODULES and not _guarded(node, parents):
                    bad.append(f"line {node.lineno}: import {a.name}")
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module in PY311_MODULES and not _guarded(node, parents):
                bad.append(f"line {node.lineno}: from {node.module} import")
            for a in node.names:
                if a.name in PY311_ONLY.get(node.module, ()) and not _guarded(node, parents):
                    bad.append(f"line {node.lineno}: from {node.module} import {a.name}")
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            mod = aliases.get(node.value.id)
            if mod and node.attr in PY311_ONLY.get(mod, ()) and not _guarded(node, parents):
                bad.append(f"line {node.lineno}: {mod}.{node.attr}")
        elif isinstance(node, ast.Name) and node.id in PY311_BUILTINS and not _guarded(node, parents):
            bad.append(f"line {node.lineno}: {node.id}")
    assert not bad, "Python 3.11-only (the package supports 3.10): " + "; ".join(bad)


def test_campaign_spec_finds_bundled_names(tmp_path):
    """A campaign spec may name the bundled scenario and vehicle, as the command line does."""
    pytest.importorskip("pmrac_mav.campaign.spec")
    from pmrac_mav.campaign.spec import spec_from_dict
    from pmrac_mav.resources import find_scenario, find_vehicle

    spec = spec_from_dict({"scenario": "thesis_rotor3_wind", "draws": 2, "seed": 1,
                           "params": {"vehicle": "px4_sih_quadx"}}, file=tmp_path / "c.toml")
    text = repr(spec)
    assert str(find_scenario("thesis_rotor3_wind")) in text and str(find_vehicle()) in text
