"""The package's layering is a checked contract: lint-imports (import-linter) with the contracts
in pyproject.toml passes on the repository and fails when a lower layer imports an upper one.

systems/ and diagrams/ install as knows_drake.systems and knows_drake.diagrams, which the
import graph builder cannot follow from the folder layout; the check therefore runs on a copy
of the three source folders assembled as the installed package is.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(
    not LINT_IMPORTS.exists(), reason="import-linter is not installed (pip install -e '.[dev]')"
)


def assembled_package(destination: Path) -> Path:
    """knows_drake/ with systems/ and diagrams/ inside it, as installed (Python files only)."""
    ignore = shutil.ignore_patterns("__pycache__", "checkpoints", "data", "*.safetensors")
    shutil.copytree(ROOT / "knows_drake", destination / "knows_drake", ignore=ignore)
    for folder in ("systems", "diagrams"):
        shutil.copytree(ROOT / folder, destination / "knows_drake" / folder, ignore=ignore)
    return destination


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_package_keeps_its_layers(tmp_path):
    out = lint_imports(assembled_package(tmp_path))
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


def test_a_reversed_import_breaks_the_layers_contract(tmp_path):
    tree = assembled_package(tmp_path)
    geometry = tree / "knows_drake" / "geometry" / "ellipsoid.py"
    geometry.write_text(geometry.read_text() + "\nfrom knows_drake.cbf import CbfQp  # noqa\n")
    out = lint_imports(tree)
    assert out.returncode != 0
    assert "knows_drake.geometry.ellipsoid -> knows_drake.cbf" in out.stdout


def test_a_backend_that_imports_the_loader_breaks_its_contract(tmp_path):
    tree = assembled_package(tmp_path)
    remote = tree / "knows_drake" / "policies" / "remote.py"
    remote.write_text(remote.read_text() + "\nimport knows_drake.policies.loading  # noqa\n")
    out = lint_imports(tree)
    assert out.returncode != 0
    assert "Policy backends never import the loader" in out.stdout
