"""hw/ and sim/ install as pzctl.hw and pzctl.sim, in a normal (wheel) and an editable install."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(REPO)],
        capture_output=True, text=True, timeout=600,
    )
    if proc.returncode != 0:
        pytest.fail(f"wheel build failed: {proc.stderr[-2000:]}")
    return next(out.glob("pzctl-*.whl"))


def test_wheel_maps_hw_and_sim_under_pzctl(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "pzctl/hw/base.py" in names and "pzctl/sim/__init__.py" in names
    assert not any(n.startswith(("hw/", "sim/")) for n in names), "top-level hw/ or sim/ would clash"
    eps = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(eps).decode()
    assert "[pzctl.drivers]" in text and "pzctl.hw.sim_driver:SimDriver" in text
    assert "pzctl = pzctl.cli:main" in text


def test_normal_install_imports_pzctl_hw_and_sim(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                    str(wheel)], check=True, timeout=300)
    code = ("import pzctl.hw.base, pzctl.sim, importlib.util; "
            "print(pzctl.hw.base.__file__); print(pzctl.sim.__file__); "
            "print(importlib.util.find_spec('hw'), importlib.util.find_spec('sim'))")
    proc = subprocess.run([sys.executable, "-S", "-c", f"import sys; sys.path.insert(0, {str(target)!r}); "
                           "import site; site.main(); " + code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    hw_file, sim_file, specs = proc.stdout.splitlines()
    assert hw_file.startswith(str(target)) and sim_file.startswith(str(target))
    assert specs == "None None"


def test_editable_install_maps_the_repository_folders():
    import pzctl.hw
    import pzctl.sim

    # in the development (editable) install the package modules are the repository's own folders
    if not Path(pzctl.hw.__file__).resolve().is_relative_to(REPO):
        pytest.skip("pzctl is not installed editable from this checkout")
    assert Path(pzctl.hw.__file__).resolve().parent == REPO / "hw"
    assert Path(pzctl.sim.__file__).resolve().parent == REPO / "sim"
    proc = subprocess.run([sys.executable, "-c", "import hw"], capture_output=True, text=True, cwd="/")
    assert proc.returncode != 0
