import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("PZCTL_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_file(*parts: str) -> Path:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"measured data not found at {p} (set PZCTL_SHARED_DATA)")
    return p


def pytest_collection_modifyitems(config, items):
    if os.environ.get("PZCTL_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs real hardware (set PZCTL_HARDWARE=1 on a rig)")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
