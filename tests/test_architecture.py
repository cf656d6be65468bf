"""The house's rules (docs/architecture.md): layers checked by import-linter, argparse only in the
shell, and the core contract listing every core module."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT

PACKAGES = ("gtcapture", "calibration", "fusion", "eval")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def _contracts() -> list[dict]:
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_the_core_contract_lists_every_core_module():
    core = next(c for c in _contracts() if c["type"] == "forbidden")
    on_disk = {f"gtcapture.{p.stem}" for p in (REPO_ROOT / "gtcapture").glob("*.py")
               if p.stem not in ("__init__", "__main__")}  # __main__ is the shell's door: `python -m gtcapture`
    assert set(core["source_modules"]) == on_disk


def test_only_the_shell_parses_arguments():
    offenders = [str(p.relative_to(REPO_ROOT)) for pkg in PACKAGES for p in (REPO_ROOT / pkg).rglob("*.py")
                 if "argparse" in _imports(p) and (REPO_ROOT / "gtcapture" / "cli") not in p.parents]
    assert offenders == []


@pytest.mark.skipif(not LINT_IMPORTS.is_file(), reason=f"import-linter not installed ({LINT_IMPORTS})")
@pytest.mark.parametrize("module, planted", [
    ("gtcapture/frames.py", "import gtcapture.cli"),             # the core reaching up
    ("fusion/wire.py", "import calibration.planes"),           # two rooms of one floor
    ("gtcapture/fit/skeleton.py", "import gtcapture.sim.motion"),  # the fit peeking at the simulator
])
def test_lint_imports_fails_on_a_planted_import(tmp_path, module, planted):
    for name in (*PACKAGES, "pyproject.toml"):
        src = REPO_ROOT / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, tmp_path / name)
    ok = subprocess.run([str(LINT_IMPORTS)], cwd=tmp_path, capture_output=True, text=True,
                        env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert ok.returncode == 0, ok.stdout
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{planted}\n")
    broken = subprocess.run([str(LINT_IMPORTS)], cwd=tmp_path, capture_output=True, text=True,
                            env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert broken.returncode != 0
    assert "BROKEN" in broken.stdout and module.removesuffix(".py").replace("/", ".") in broken.stdout
