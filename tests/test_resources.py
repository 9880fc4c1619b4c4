"""The shipped data are found in a checkout and in an installed wheel's layout."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from gaitsam import resources
from gaitsam.gait import gdi, gps

REPO = Path(__file__).resolve().parents[1]


def test_checkout_data_are_found():
    assert resources.data_path("gdi/gdi_basis_fukuchi2018.json") == REPO / "data" / "gdi" / "gdi_basis_fukuchi2018.json"
    assert gdi.DEFAULT_BASIS_PATH.is_file() and gps.DEFAULT_NORMATIVE_PATH.is_file()


def test_wheel_layout_is_found_when_there_is_no_checkout(tmp_path, monkeypatch):
    package = tmp_path / "site-packages" / "gaitsam"
    (package / "data" / "gdi").mkdir(parents=True)
    (package / "data" / "gdi" / "Schwartz2008.json").write_text("{}")
    monkeypatch.setattr(resources, "PACKAGE_DIR", package)
    assert resources.data_path("gdi/Schwartz2008.json") == package / "data" / "gdi" / "Schwartz2008.json"
    with pytest.raises(FileNotFoundError, match=r"gdi/missing\.json.*searched .*site-packages"):
        resources.data_path("gdi/missing.json")
    # A module constant may name the file its reader will report missing.
    assert resources.data_path("gdi/missing.json", must_exist=False).name == "missing.json"


@pytest.mark.slow
def test_the_wheel_carries_the_shipped_data(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(REPO)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("gaitsam-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for shipped in (
        "gaitsam/data/gdi/gdi_basis_fukuchi2018.json",
        "gaitsam/data/gdi/Schwartz2008.json",
        "gaitsam/data/gdi/LICENSE-Fukuchi2018.md",
        "gaitsam/data/motion/fukuchi_treadmill/WBDS01walkT05ang.txt",
        "gaitsam/data/sample/walk/session.toml",
        "gaitsam/factors/marker.py",
        "gaitsam/presets/paper2021.toml",
    ):
        assert shipped in names, shipped
