"""The opt-in real-data tier (``make test-real``): every test here is marked ``real``,
which the default ``pytest`` run deselects (pyproject.toml ``addopts``), and reads the
sequences from ``$MONOSLAM_DATA`` (default ``../shared/data``, relative to the repository
root), skipping with a message when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.real)


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The folder holding tum_fr3_teddy, kitti06_clip, handheld_desk."""
    root = Path(os.environ.get("MONOSLAM_DATA", "../shared/data"))
    if not root.is_absolute():
        root = ROOT / root
    if not root.is_dir():
        pytest.skip(f"real data not found at {root} (set MONOSLAM_DATA to the folder "
                    f"holding tum_fr3_teddy, kitti06_clip, handheld_desk)")
    return root
