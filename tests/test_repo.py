"""Repository hygiene that CI relies on."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_exactly_the_readme_setup_commands():
    """The README's install and test commands first, then the second stack's two commands,
    each exactly as the README writes it."""
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    ci_commands = [ln for ln in ci if ln.startswith((".venv", "python3 -m venv", "CAR1_OTHER_PYTHON="))]
    readme = (ROOT / "README.md").read_text()
    assert ci_commands[:2] == ['python3 -m venv .venv && .venv/bin/pip install -e ".[test]"', ".venv/bin/python -m pytest"]
    assert len(ci_commands) == 4 and ".venv-np2" in ci_commands[2] and ".venv-np2" in ci_commands[3]
    for command in ci_commands:
        assert f"\n{command}\n" in readme, f"README lacks the CI command: {command}"


def test_dependencies_are_what_car1_imports():
    """Every third-party module car1's packages import at their top level is a dependency,
    and every dependency is imported (tensorboard: the optional extra)."""
    import ast
    import re
    import sys
    try:
        import tomllib
    except ImportError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = {re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in project["dependencies"]}
    dist_of = {"cv2": "opencv-python-headless"}
    imported = set()
    for path in [p for pkg in ("car1_data", "car1_model", "cli") for p in (ROOT / pkg).rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in ("car1_data", "car1_model", "cli", "tensorboard", "torchvision"):
                    imported.add(dist_of.get(top, top).lower().replace("_", "-"))
    assert imported == declared, (sorted(imported - declared), sorted(declared - imported))


def test_no_real_nuscenes_files_are_tracked():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    real = [f for f in files if f.endswith((".pcd", ".jpg")) or "n008-" in f or "n015-" in f]
    assert not real, real


def test_stages_import_downwards_only():
    """car1_data never imports car1_model; car1_model.network never imports car1_model.training
    (one way through the house: data -> network -> training)."""
    import ast

    def imported_modules(path: Path) -> set[str]:
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module)
            elif isinstance(node, ast.ImportFrom) and node.level == 2 and node.module:
                found.add("car1_model." + node.module)  # from ..training.x inside car1_model/<stage>/
        return found

    checked = 0
    for package, forbidden in (("car1_data", "car1_model"), ("car1_model/network", "car1_model.training")):
        for path in (ROOT / package).rglob("*.py"):
            checked += 1
            wrong = sorted(m for m in imported_modules(path) if m == forbidden or m.startswith(forbidden + "."))
            assert not wrong, f"{path.relative_to(ROOT)} imports {wrong}: stages import downwards only"
    assert checked > 30
