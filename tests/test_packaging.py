"""The distribution says what it needs and what it is: every third-party module the packages import is
a declared dependency (and every dependency is used), and LICENSE and CITATION.cff agree with
pyproject.toml."""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
PACKAGES = ("server", "analysis", "study_protocol", "migrations")
# Declared but never imported by name, and why.
USED_WITHOUT_IMPORT = {"psycopg": "SQLAlchemy's PostgreSQL driver (postgresql+psycopg URLs)"}


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def _imported_distributions() -> dict[str, set[str]]:
    """{distribution: files importing it} for the packages' top-level imports outside the standard library."""
    owners = packages_distributions()
    found: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split(".")[0]
                    if top in sys.stdlib_module_names or top in PACKAGES:
                        continue
                    assert top in owners, f"{path.relative_to(REPO)} imports {top}, which no installed package provides"
                    for dist in owners[top]:
                        found.setdefault(dist.lower().replace("_", "-"), set()).add(str(path.relative_to(REPO)))
    return found


def test_every_imported_package_is_declared_and_every_dependency_is_used():
    declared = {_name(r) for r in PYPROJECT["project"]["dependencies"]}
    optional = {_name(r) for extra in PYPROJECT["project"]["optional-dependencies"].values() for r in extra}
    imported = _imported_distributions()
    undeclared = {d: sorted(files) for d, files in imported.items() if d not in declared | optional}
    assert undeclared == {}
    unused = declared - set(imported) - set(USED_WITHOUT_IMPORT)
    assert unused == set(), f"declared but never imported: {sorted(unused)}"
    assert "sumolib" not in declared
    assert "rich" in imported and "rich" in declared


def test_licence_and_citation_agree_with_pyproject():
    licence = PYPROJECT["project"]["license"]["text"]
    assert licence == "MIT"
    text = (REPO / "LICENSE").read_text(encoding="utf-8")
    assert text.startswith("MIT License\n") and "Permission is hereby granted, free of charge" in text
    cff = (REPO / "CITATION.cff").read_text(encoding="utf-8")
    assert re.search(r"^cff-version: 1\.2\.0$", cff, re.M)
    assert re.search(rf'^version: "{re.escape(PYPROJECT["project"]["version"])}"$', cff, re.M)
    assert re.search(rf"^license: {licence}$", cff, re.M)
    references = cff.split("\nreferences:\n", 1)[1]
    assert 'title: "Collaborative Planning for Mixed-Autonomy Lane Merging"' in references
    assert re.findall(r"family-names: (\w+)", references) == ["Bansal", "Cosgun", "Nakhaei", "Fujimura"]
    assert "IROS" in references and "year: 2018" in references


def test_ray_is_an_optional_extra_only_the_ray_engine_imports():
    assert "ray" not in {_name(r) for r in PYPROJECT["project"]["dependencies"]}
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert [_name(r) for r in extras["ray"]] == ["ray"] and "ray" in {_name(r) for r in extras["test"]}
    assert _imported_distributions()["ray"] == {"server/bots/virtual_ray.py"}
