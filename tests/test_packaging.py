"""The layering of the design card: algorithms in knows_drake, adapters in knows_drake.systems,
builders in knows_drake.diagrams, and no bare top-level `systems` or `diagrams` packages."""

import re
import subprocess
import sys
from pathlib import Path

import knows_drake

FRAMEWORK_IMPORT = re.compile(
    r"^\s*(from|import)\s+(pydrake\.systems|knows_drake\.(systems|diagrams))", re.MULTILINE
)


def test_systems_and_diagrams_are_subpackages_only(tmp_path):
    code = (
        "import importlib.util, knows_drake.systems, knows_drake.diagrams\n"
        "assert importlib.util.find_spec('systems') is None, 'bare systems importable'\n"
        "assert importlib.util.find_spec('diagrams') is None, 'bare diagrams importable'\n"
        "print(knows_drake.systems.__name__, knows_drake.diagrams.__name__)\n"
    )
    # Run from an unrelated directory so the repository root is not on sys.path.
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["knows_drake.systems", "knows_drake.diagrams"]


def test_algorithm_modules_do_not_import_the_systems_framework():
    root = Path(knows_drake.__file__).parent
    offenders = []
    # The commands and the evaluation layer above the diagrams wire them by design
    # (tests/test_layers.py checks the whole layering).
    above_diagrams = {Path("run.py"), Path("select_heads.py"), Path("evaluation")}
    for path in root.rglob("*.py"):
        relative = path.relative_to(root)
        if relative in above_diagrams or Path(relative.parts[0]) in above_diagrams:
            continue
        if FRAMEWORK_IMPORT.search(path.read_text()):
            offenders.append(str(path.relative_to(root)))
    assert offenders == []


def test_every_subpackage_is_listed_for_installation():
    """pyproject.toml lists packages explicitly (systems/ and diagrams/ are mapped): a new
    subpackage missing there installs editable but not from a wheel."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = set(
        tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(init.parent.relative_to(root).parts)
        for init in (root / "knows_drake").rglob("__init__.py")
    }
    found |= {"knows_drake.systems", "knows_drake.diagrams"}
    assert found <= listed, f"add to pyproject.toml [tool.setuptools] packages: {found - listed}"
