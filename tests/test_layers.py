"""The layer contracts (pyproject.toml [tool.importlinter], run by .ci/typecheck) hold, and they can fail:
a forbidden import hidden inside a function, in a copy of the package, is reported as a broken contract."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytest.importorskip("importlinter")

LINT = ("import sys; from importlinter.cli import lint_imports_command; sys.argv[0] = 'lint-imports'; "
        "lint_imports_command()")


def shadow(root: Path, extra: dict[str, str]) -> Path:
    """The installed layout (pzctl/, pzctl/hw, pzctl/sim) as symlinks, plus ``extra`` files written for real."""
    pkg = root / "pzctl"
    pkg.mkdir()
    for e in (REPO / "pzctl").iterdir():
        if e.name in {p.split("/")[0] for p in extra}:
            continue
        (pkg / e.name).symlink_to(e)
    (pkg / "hw").symlink_to(REPO / "hw")
    (pkg / "sim").symlink_to(REPO / "sim")
    for rel, text in extra.items():
        top = rel.split("/")[0]
        if not (pkg / top).exists():  # a real copy of that sub-package, so the extra file lands in it only
            (pkg / top).mkdir()
            for f in (REPO / "pzctl" / top).iterdir():
                (pkg / top / f.name).symlink_to(f)
        (pkg / rel).write_text(text)
    return root


def lint(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", LINT, str(REPO / "pyproject.toml")], cwd=root,
                          env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True,
                          timeout=300)


def test_the_tree_keeps_every_contract(tmp_path):
    r = lint(shadow(tmp_path, {}))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_a_function_local_import_of_the_daemon_from_mpi_breaks_a_contract(tmp_path):
    probe = ("def sneaky():\n"
             "    from pzctl.daemon import loop  # hidden from a reader, not from the linter\n"
             "    return loop\n")
    r = lint(shadow(tmp_path, {"mpi/_probe.py": probe}))
    assert r.returncode != 0
    assert "BROKEN" in r.stdout and "pzctl.mpi._probe -> pzctl.daemon.loop" in r.stdout, r.stdout[-3000:]
