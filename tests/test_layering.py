"""The three packages import in one direction only: cmlkernel <- features <- sensors; only
the command line (and the command modules it loads lazily) composes all three."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ALLOWED = {
    "cmlkernel": {"cmlkernel"},
    "features": {"cmlkernel", "features"},
    "sensors": {"cmlkernel", "features", "sensors"},
}
COMPOSERS = {REPO / "cmlkernel" / "cli.py"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_import_direction():
    bad = []
    for pkg, allowed in ALLOWED.items():
        for f in (REPO / pkg).rglob("*.py"):
            if f in COMPOSERS:
                continue
            forbidden = (_imports(f) & set(ALLOWED)) - allowed
            if forbidden:
                bad.append(f"{f.relative_to(REPO)} imports {sorted(forbidden)}")
    assert not bad, "\n".join(bad)


def test_kernel_never_names_a_concrete_feature_type():
    for f in (REPO / "cmlkernel").rglob("*.py"):
        if f in COMPOSERS:
            continue
        text = f.read_text()
        for name in ("PointFeature", "LineFeature", "RegionFeature"):
            assert name not in text, f"{f.relative_to(REPO)} names {name}"



def test_mypy_strict_is_clean_when_mypy_is_installed() -> None:
    """``mypy --strict`` on the three packages (the ``dev`` extra); skipped without mypy."""
    import subprocess
    import sys

    import pytest

    pytest.importorskip("mypy")
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-m", "mypy", "--strict", "-p", "cmlkernel",
                           "-p", "features", "-p", "sensors"], cwd=root, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:]
