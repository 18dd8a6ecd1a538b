"""Project hygiene: licence, citation, changelog, the PEP 561 marker in the package data, and
every third-party package that tpd_taichi imports declared in pyproject.toml."""

import ast
import sys

import pytest

from conftest import ROOT, tomllib

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: import name -> distribution name, where they differ
DIST = {"PIL": "pillow", "yaml": "pyyaml", "tomli_w": "tomli-w", "imageio_ffmpeg": "imageio-ffmpeg",
        "distributed": "dask"}


def _declared() -> set[str]:
    import re

    reqs = list(PYPROJECT["project"]["dependencies"])
    for extra in PYPROJECT["project"].get("optional-dependencies", {}).values():
        reqs += extra
    return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower() for r in reqs}


def _imported() -> set[str]:
    names = set()
    for py in (ROOT / "tpd_taichi").glob("*.py"):
        for node in ast.walk(ast.parse(py.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n != "tpd_taichi"}


def test_every_imported_package_is_declared():
    declared = _declared()
    missing = {n for n in _imported() if DIST.get(n, n).lower() not in declared}
    assert not missing, f"imported but not in pyproject.toml dependencies: {sorted(missing)}"


def test_license_matches_pyproject():
    text = (ROOT / "LICENSE").read_text()
    assert PYPROJECT["project"]["license"] == "MIT"
    assert text.startswith("MIT License") and "the tpd_taichi authors" in text


def test_py_typed_is_shipped():
    assert (ROOT / "tpd_taichi" / "py.typed").is_file()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"]["tpd_taichi"]


def test_citation_names_the_project_and_the_paper():
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["version"] == PYPROJECT["project"]["version"]
    assert cff["license"] == "MIT" and cff["authors"]
    paper = cff["references"][0]
    assert paper["doi"] == "10.1002/aic.690470511" and paper["year"] == 2001
    assert [a["family-names"] for a in paper["authors"]] == ["Vargas", "McCarthy"]


def test_changelog_has_the_current_version():
    assert f"## {PYPROJECT['project']['version']}" in (ROOT / "CHANGELOG.md").read_text()
