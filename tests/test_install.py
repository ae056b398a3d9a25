"""Installed like any package: the wheel carries the shipped configs, and pzctl works from any directory
after a wheel install into a fresh venv (no editable link, no repository on the path).

The venv is made with ``--system-site-packages`` and the wheel installed with ``--no-deps`` so nothing is
downloaded; the running interpreter's own site-packages (where numpy, piqp, h5py … are) are added after
the venv's, so dependencies come from there while pzctl itself comes from the wheel.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from pzctl import resources

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _build_wheel(out: Path) -> Path:
    src = out / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for d in ("pzctl", "hw", "sim", "config"):
        shutil.copytree(REPO / d, src / d, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    # offline when the build backend is installed (the dev extra has setuptools>=69 and wheel)
    offline = importlib.util.find_spec("wheel") is not None
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)]
    if offline:
        cmd.insert(4, "--no-build-isolation")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        pytest.fail(f"wheel build failed: {proc.stderr[-2000:]}")
    return next(out.glob("pzctl-*.whl"))


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return _build_wheel(tmp_path_factory.mktemp("wheel"))


@pytest.fixture(scope="module")
def installed(tmp_path_factory, wheel) -> Path:
    """A fresh venv with the wheel installed; returns its bin/ directory."""
    base = tmp_path_factory.mktemp("wheel-install")
    whl = wheel
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)],
                   check=True, timeout=120)
    vpy = venv / "bin" / "python"
    vsite = Path(subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                capture_output=True, text=True, check=True).stdout.strip())
    # dependencies from the running environment, appended after the venv's own site-packages
    (vsite / "_deps_from_test_env.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    proc = subprocess.run([str(vpy), "-m", "pip", "install", "--no-deps", "--ignore-installed", "-q", "--no-index",
                           str(whl)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (venv / "bin" / "pzctl").exists(), "the wheel install made no pzctl launcher"
    return venv / "bin"


def _env(tmp: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["PZCTL_RUNTIME_DIR"] = str(tmp / "run")
    return env


def test_wheel_carries_the_shipped_configs(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    for f in resources.names():
        assert f"pzctl/config/{f}" in names, f"{f} missing from the wheel"
    assert not any(n.startswith("config/") for n in names), "config/ must not land at the top of site-packages"


def test_wheel_install_imports_from_the_wheel_and_finds_configs(installed, tmp_path):
    code = ("import pzctl, pzctl.resources as r; print(pzctl.__file__); print(r.config_dir()); "
            "print(r.find('config/xyz200m-sim.yaml'))")
    out = subprocess.run([str(installed / "python"), "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env=_env(tmp_path), check=True).stdout.split("\n")
    venv = str(installed.parent)
    assert out[0].startswith(venv), f"pzctl imported from {out[0]}, not the wheel install"
    assert out[1].startswith(venv) and out[2].startswith(venv)
    assert Path(out[2]).is_file()


def test_demo_runs_from_another_directory_after_wheel_install(installed, tmp_path):
    """The demo from the wheel: its default config is the shipped one, inside the install; it runs from a
    config copied elsewhere, whose stage_config (a bare file name, not beside the copy) is the shipped one.

    The copy differs from the shipped config in one value: loop.max_missed_ms 50 → 2000. This 2-core test
    machine, shared with other jobs, stalls the loop for 80+ ms now and then, and the daemon's fault policy
    then stops the demo (the default demo on main fails that way 1–2 runs in 4 at load ~6.5: reported).
    What this test checks is the install, not the scheduler."""
    py = str(installed / "python")
    default = subprocess.run([py, "-c", "from pzctl.commands.demo import DEFAULT_CONFIG as c; print(c)"],
                             cwd=tmp_path, capture_output=True, text=True, env=_env(tmp_path), check=True)
    assert default.stdout.strip().startswith(str(installed.parent)) and Path(default.stdout.strip()).is_file()
    raw = yaml.safe_load(resources.shipped(resources.SIM_CONFIG).read_text())
    assert raw["driver"]["options"]["stage_config"] == resources.STAGE  # a bare name: found as shipped
    raw["loop"]["max_missed_ms"] = 2000
    cfg = tmp_path / "elsewhere" / "my-demo.yaml"
    cfg.parent.mkdir()
    cfg.write_text(yaml.safe_dump(raw))
    proc = subprocess.run([str(installed / "pzctl"), "demo", "-c", str(cfg), "--periods", "0.5",
                           "--rate", "1000", "--json"],
                          cwd=tmp_path, capture_output=True, text=True, env=_env(tmp_path), timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)
    assert res["samples"] > 500
    assert set(res["nrmse"]) >= {"x", "y"}
    # a figure computed from the recording; its size is not judged here (tracking quality is the daemon
    # e2e tests' and the demo's own)
    assert all(np.isfinite(v) and v > 0 for v in res["nrmse"].values()), res


@pytest.mark.parametrize("driver", ["sim", "ni", "serial", "modbus"])
def test_config_init_writes_a_config_that_check_accepts(installed, tmp_path, driver):
    out = tmp_path / f"{driver}.yaml"
    env = _env(tmp_path)
    subprocess.run([str(installed / "pzctl"), "config", "init", "--driver", driver, str(out)], cwd=tmp_path,
                   check=True, env=env, capture_output=True)
    text = out.read_text()
    assert text.startswith("# pzctl daemon configuration") and f"name: {driver}" in text
    assert text.count("#") > 30, "the starting config keeps its comments"
    chk = subprocess.run([str(installed / "pzctl"), "config", "check", str(out)], cwd=tmp_path,
                         capture_output=True, text=True, env=env)
    assert chk.returncode == 0, chk.stderr
    assert f"driver {driver}" in chk.stdout
    # no silent overwrite
    again = subprocess.run([str(installed / "pzctl"), "config", "init", str(out)], cwd=tmp_path,
                           capture_output=True, text=True, env=env)
    assert again.returncode != 0 and "exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1


def test_find_prefers_the_users_file(tmp_path):
    mine = tmp_path / "xyz200m-sim.yaml"
    mine.write_text("stage: {}\n")
    assert resources.find("xyz200m-sim.yaml", base=tmp_path) == mine
    assert resources.find("xyz200m-sim.yaml") == resources.config_dir() / "xyz200m-sim.yaml" or Path(
        "xyz200m-sim.yaml").exists()
    missing = resources.find("no-such.yaml", base=tmp_path)
    assert missing == tmp_path / "no-such.yaml" and not missing.exists()
    with pytest.raises(FileNotFoundError, match="shipped"):
        resources.shipped("no-such.yaml")
