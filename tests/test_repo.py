"""Repository hygiene that CI relies on."""
from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_exactly_the_readme_setup_commands():
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    ci_commands = [ln for ln in ci if ln.startswith((".venv/", "python3 -m venv"))]
    readme = (ROOT / "README.md").read_text()
    assert len(ci_commands) == 2
    for command in ci_commands:
        assert f"\n{command}\n" in readme, f"README lacks the CI command: {command}"


def test_no_real_nuscenes_files_are_tracked():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    real = [f for f in files if f.endswith((".pcd", ".jpg")) or "n008-" in f or "n015-" in f]
    assert not real, real
